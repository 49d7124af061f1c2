#pragma once
// What `drive` and `join` share over one connection's stream of frames: the control messages
// queued for the next flush, the scene patch not yet sent and its rate limit, the update seqs,
// acks of streamed frames, latency (from each update to the first frame that shows it), the
// frame rate, counts per ladder level, showing frames in a window and saving them, and the log
// lines (on standard output when it is not a terminal). Each command keeps what is its own: the
// scene, the keys, the session and the text of its lines.

#include <chrono>
#include <cstdint>
#include <expected>
#include <functional>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "cli_common.hpp"
#include "stats.hpp"
#include "tensorcast/protocol/frame.hpp"

namespace tc::cli {

class FrameWindow;
struct WindowEvents;
class DriveControl;

/// The window's events since the last call, applied to `control`: its key actions (only quit
/// when `view_only`), and, unless `view_only`, its orbit, pan and zoom drags (the wheel by
/// `zoom_step` a notch). The caller handles resizing and closing from what is returned.
WindowEvents apply_window_events(FrameWindow& window, DriveControl& control, double zoom_step,
                                 bool view_only);

/// Where a stream's frames go: a window `title` of width x height (unless `no_window`, or when
/// none can open), else numbered files in `out_dir` ("tensorcast-frames" when it is empty);
/// `out_dir`, when set, is created. Says which on stderr (`which`: the frames saved, "all",
/// "settled" or ""). No window: a null pointer; a folder that cannot be made: the failure.
std::expected<std::unique_ptr<FrameWindow>, Failure> open_frame_output(
    std::string_view command, const std::string& title, int width, int height, bool no_window,
    std::string& out_dir, const std::string& pattern, std::string_view which);

/// What a handler of drain_messages wants next.
enum class Next {
    go_on,  // the next message
    pause,  // stop draining for now (the caller's loop goes on)
    end,    // the caller's loop ends
};
struct DrainFailure {
    Failure failure;
    bool connection_lost = false;  // else a fatal error reply
};
/// The messages that have arrived on `ws`: the first poll waits up to `wait`, the rest take only
/// what is there. Frames go to `on_frame`; control messages, decoded, to `on_message`
/// (non-fatal errors and shutdown included); one this client cannot decode (a newer server's
/// event, say) is told to `on_unreadable` and skipped; a fatal error reply (by its code or its
/// "fatal" member) or a lost connection is the failure. Returns go_on once nothing is left, or
/// what a handler returned.
std::expected<Next, DrainFailure> drain_messages(
    client::WsClient& ws, std::chrono::milliseconds wait,
    const std::function<std::expected<Next, Failure>(const client::Message&)>& on_frame,
    const std::function<Next(const protocol::ServerMessage&)>& on_message,
    const std::function<void(const std::string& why)>& on_unreadable);

/// The loop of a command that shows a stream (drive, join, watch). Until the quit signal, or
/// until `before` returns an exit code, each turn: `before` (the inputs, the window's events,
/// the command's own ends), `flush` (what is due to be sent), the frames and messages that came
/// (drain_messages, waiting up to 5 ms; a handler's Next::end ends the loop), and on a terminal
/// the status line every 200 ms. The status line is written once more at the end. An error
/// reply, the server's shutdown and a message this client cannot read (skipped) are told
/// (`tell`); every other control message goes to `on_message`. Returns the exit code: `before`'s,
/// report()'s for a failed flush or drain (after a shutdown, a connection the server closes ends
/// the loop with kExitOk), else kExitOk.
struct StreamLoop {
    using Clock = std::chrono::steady_clock;
    std::function<std::optional<int>(Clock::time_point now)> before;
    std::function<std::expected<void, Failure>(Clock::time_point now)> flush;
    std::function<std::expected<Next, Failure>(const client::Message&)> on_frame;
    std::function<Next(const protocol::ServerMessage&)> on_message;
    std::function<void(const std::string& line)> tell;
    std::function<std::string(Clock::time_point now)> status;
};
int run_stream_loop(client::WsClient& ws, std::string_view command, bool tty_out,
                    const StreamLoop& loop);
/// `loop`'s flush, on_frame, on_message and status from a command's side of the stream (drive's
/// Driver, join's Joiner): `side.flush(now)`, `side.frame(message, window)` and
/// `side.session_message(message)` (each saying what comes next), `side.status(now)`.
template <class Side>
void bind_stream_side(StreamLoop& loop, Side& side, FrameWindow* window) {
    loop.flush = [&side](StreamLoop::Clock::time_point now) { return side.flush(now); };
    loop.on_frame = [&side, window](const client::Message& m) { return side.frame(m, window); };
    loop.on_message = [&side](const protocol::ServerMessage& m) { return side.session_message(m); };
    loop.status = [&side](StreamLoop::Clock::time_point now) { return side.status(now); };
}

class StreamView {
  public:
    using Clock = std::chrono::steady_clock;
    StreamView(Connection& c, std::uint64_t first_seq, double max_rate, bool log_lines)
        : conn_(c), seq_(first_seq), max_rate_(max_rate), log_lines_(log_lines) {}

    Connection& connection() { return conn_; }
    /// A control message for the next flush (sent before the update).
    void queue(protocol::ClientMessage message) { outbox_.push_back(std::move(message)); }
    /// Merges `patch` into the update not yet sent.
    void change(const nlohmann::json& patch) { pending_.merge_patch(patch); }
    bool has_pending() const { return !pending_.is_null(); }
    /// Nothing unsent and every update sent shown by a frame.
    bool caught_up() const { return pending_.is_null() && tracker_.pending() == 0; }

    /// Sends the queued messages, then the pending patch as one update if 1/max_rate s has
    /// passed since the last one. Its seq goes above `above` (a session's newest state seq: a
    /// frame of another driver's update never counts as showing ours). The update is logged as
    /// "update seq N: its top-level members".
    std::expected<void, Failure> flush(Clock::time_point now, std::uint64_t above = 0);

    struct Shown {
        std::optional<double> latency;  // of the newest update this frame is the first to show
        std::string saved;              // ", saved PATH" or empty
    };
    /// A frame of the stream (or a render's reply): acknowledged when streamed, measured,
    /// shown in `window` (if any) and saved as `pattern` under `out_dir` (if not empty) unless
    /// `save` is false.
    std::expected<Shown, Failure> frame(const protocol::DecodedFrame& f, Clock::time_point now,
                                        FrameWindow* window, const std::string& out_dir,
                                        const std::string& pattern, bool save);

    /// An update the caller sent itself (the first one, with the scene's load).
    void sent(std::uint64_t seq, Clock::time_point t) { tracker_.sent(seq, t); }
    /// Forgets the latencies measured so far (a new session: its frames show its own seqs).
    void reset_latency() { tracker_ = LatencyTracker{}; }
    /// One line on standard output when it is not a terminal; `always`: on a terminal too (on
    /// standard error, over the status line).
    void log(const std::string& line, bool always = false) const;
    bool log_lines() const { return log_lines_; }

    const LatencyTracker& tracker() const { return tracker_; }
    double fps(Clock::time_point now) { return rate_.rate(now); }
    const std::optional<double>& last_latency() const { return last_latency_; }
    const std::optional<protocol::FrameHeader>& last() const { return last_; }
    std::uint64_t frames() const { return frames_; }
    std::uint64_t updates() const { return updates_; }
    std::uint64_t saved() const { return saved_; }
    /// Frames per level: interactive, full, lossless.
    std::uint64_t level_count(int k) const { return levels_[k]; }

  private:
    Connection& conn_;
    std::uint64_t seq_;
    double max_rate_;
    bool log_lines_;
    std::vector<protocol::ClientMessage> outbox_;
    nlohmann::json pending_;  // the patch not yet sent (null: none)
    std::optional<Clock::time_point> last_update_;
    LatencyTracker tracker_;
    RateMeter rate_;
    std::optional<double> last_latency_;
    std::optional<protocol::FrameHeader> last_;
    std::uint64_t frames_ = 0, updates_ = 0, saved_ = 0;
    std::uint64_t levels_[3] = {0, 0, 0};
};

}  // namespace tc::cli
