#pragma once
// A connection's own stream of frames (docs/server.md, "The stream and the quality ladder"): a
// solo connection's, or a detached review participant's view of the shared scene. It keeps the
// ladder (net/ladder.hpp) and its settle timer, the newest state for the render service
// (RenderService::Latest), the one stream job in flight, and the last full frame's pixels for
// the lossless step; the flow control counts its job with the transport's unacknowledged
// frames. The protocol session (session.cpp) owns one, tells it what changed and calls pump().
//
// Threading: every member runs on the connection's strand; render results come back there.

#include <chrono>
#include <cstddef>
#include <cstdint>
#include <expected>
#include <memory>
#include <optional>

#include <boost/asio/steady_timer.hpp>

#include "net/ladder.hpp"
#include "net/session_port.hpp"
#include "render/render_service.hpp"

namespace tc {

class StreamController {
  public:
    using Clock = std::chrono::steady_clock;

    /// What the connection shows now (its own view).
    struct View {
        const DatasetLease& dataset;
        const protocol::Scene& scene;
        std::uint64_t state_seq = 0;
        Clock::time_point arrival{};
    };

    StreamController(SessionPort& port, RenderService& renderer, std::chrono::milliseconds settle,
                     std::size_t max_frames_in_flight);

    bool enabled() const { return enabled_; }
    bool lossless() const { return lossless_; }
    /// A stream frame is being rendered or encoded.
    bool busy() const { return job_; }
    /// Frames of the stream being made, queued or unacknowledged.
    std::size_t in_flight() const { return (job_ ? 1 : 0) + port_.transport_frames_in_flight(); }
    /// The ladder's version of the state (RenderService::Snapshot::version).
    std::uint64_t version() const { return ladder_.version(); }

    /// Starts the stream (`lossless`: the still scene's pixels again as PNG once settled).
    void start(bool lossless);
    void set_lossless(bool lossless) { lossless_ = lossless; }
    /// Stops it; `forget`: and drops the newest state and the last frame's pixels.
    void stop(bool forget);
    /// No step to full quality is taken by the timer (shutdown, a closed connection).
    void cancel_settle() { settle_timer_.cancel(); }

    /// What it shows changed (`motion`: by an update, at that time).
    void changed(const View& view, std::optional<Clock::time_point> motion);
    /// Starts the next frame when one is due and the flow control allows it (its frames and
    /// its settle timer call SessionPort::pump, which calls this again).
    void pump(const View& view);

  private:
    void start_frame();
    RenderService::FrameDone done_callback();
    void on_frame(std::expected<RenderService::FrameResult, protocol::ProtocolError> r);

    SessionPort& port_;
    RenderService& renderer_;
    const std::chrono::milliseconds settle_;
    const std::size_t max_frames_in_flight_;
    boost::asio::steady_timer settle_timer_;  // the ladder's step to full quality
    std::shared_ptr<RenderService::Latest> latest_ = std::make_shared<RenderService::Latest>();
    bool enabled_ = false;
    bool lossless_ = false;
    bool job_ = false;
    Ladder ladder_{settle_};                    // versions, levels, settling (net/ladder.hpp)
    std::shared_ptr<const Image> shown_image_;  // the last full frame's pixels
    protocol::FrameHeader shown_header_;
};

}  // namespace tc
