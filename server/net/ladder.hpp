#pragma once
// The quality ladder of one stream: a connection's own stream, or a review session's shared one
// (docs/server.md, "The stream and the quality ladder"). While updates arrive the frames are
// interactive; once none has come for `settle`, one full frame follows; then, where the stream
// wants it, the same pixels lossless, once. The ladder keeps the version of the state (each
// change of what the stream shows), the version and level last shown, the time of the last
// motion and whether the lossless step is owed. It does no I/O and reads no clock: its owner
// passes the time to next() and arms its own timer for settle_deadline().

#include <chrono>
#include <cstdint>
#include <optional>

#include "tensorcast/protocol/messages.hpp"

namespace tc {

class Ladder {
  public:
    using Clock = std::chrono::steady_clock;
    explicit Ladder(std::chrono::milliseconds settle) : settle_(settle) {}

    /// What the stream shows changed (an update, a load, a stream start); `motion`: an update
    /// moved it, at that time (the settle time counts from the last motion).
    void changed(std::optional<Clock::time_point> motion) {
        ++version_;
        if (motion)
            last_motion_ = *motion;
    }
    /// The state's version: frames carry it back (RenderService::Snapshot::version).
    std::uint64_t version() const { return version_; }

    enum class Step {
        idle,      // nothing owed
        render,    // a state not shown yet, or the full frame of a settled one
        wait,      // an interactive frame is shown and the scene is not settled: ask again at
                   // settle_deadline()
        lossless,  // the full frame is shown and `lossless_wanted`: its pixels again, lossless
    };
    /// What the stream owes at `now`. `lossless_wanted`: the stream asked for the lossless step
    /// and its owner still has the full frame's pixels.
    Step next(Clock::time_point now, bool lossless_wanted) const {
        const bool settled = now - last_motion_ >= settle_;
        if (version_ != shown_version_ || (shown_level_ == protocol::Level::interactive && settled))
            return Step::render;
        if (shown_level_ == protocol::Level::interactive)
            return Step::wait;
        if (shown_level_ == protocol::Level::full && lossless_owed_ && lossless_wanted)
            return Step::lossless;
        return Step::idle;
    }
    Clock::time_point settle_deadline() const { return last_motion_ + settle_; }

    /// The lossless step of the full frame shown is under way (it is owed once per full frame).
    void lossless_started() { lossless_owed_ = false; }
    /// A frame of state `version` at `level` arrived. False for a lossless frame of a state that
    /// has changed since it was encoded: stale, not shown (ask next() again).
    bool arrived(std::uint64_t version, protocol::Level level) {
        if (level == protocol::Level::lossless && version != version_)
            return false;
        shown_version_ = version;
        shown_level_ = level;
        if (level == protocol::Level::full)
            lossless_owed_ = true;
        return true;
    }
    /// The frame failed (or may not be rendered): the state is not tried again until it changes.
    void failed() {
        shown_version_ = version_;
        shown_level_ = protocol::Level::lossless;
    }

    std::uint64_t shown_version() const { return shown_version_; }
    protocol::Level shown_level() const { return shown_level_; }

  private:
    std::chrono::milliseconds settle_;
    std::uint64_t version_ = 0;
    Clock::time_point last_motion_{};
    std::uint64_t shown_version_ = 0;
    protocol::Level shown_level_ = protocol::Level::lossless;
    bool lossless_owed_ = false;
};

}  // namespace tc
