#pragma once
// A connection's queue of outgoing WebSocket messages, with one write in flight: what may be
// replaced, what counts as a client that does not read, and which buffers a write in flight
// still uses. No I/O: the connection's transport (ws_transport.cpp) starts each write and reports
// its end, so these rules are tested on their own (tests/net/outbox_test.cpp).
//
// The rule that the hardening issue's crash broke: the message being written stays at the
// front, untouched, until end_write(); nothing (a replacement, a close, a clear) releases or
// changes its buffers before then.

#include <array>
#include <chrono>
#include <cstddef>
#include <cstdint>
#include <deque>
#include <memory>
#include <vector>

#include "tensorcast/protocol/frame.hpp"

namespace tc {

class Outbox {
  public:
    using Clock = std::chrono::steady_clock;
    using Bytes = std::shared_ptr<const std::vector<std::uint8_t>>;

    enum class Kind {
        control,       // JSON text: replies, errors, events
        reply_frame,   // a frame answering a render request
        stream_frame,  // a frame of a stream (solo or a review session's)
    };

    struct Message {
        Kind kind = Kind::control;
        /// A frame's header is copied into `head` and numbered when its write starts; its
        /// payload is sent from `bytes` as it is (shared by every follower of a review session).
        Bytes bytes;
        std::array<std::uint8_t, protocol::kFrameHeaderSize> head{};
        Clock::time_point queued_at{};
        std::uint64_t replaces = 0;  // nonzero: a newer message with this tag replaces it
    };

    struct Limits {
        /// A reader slower than the replies: more than this many control messages queued, the
        /// oldest unsent one for `backlog_time`, or more than `backlog_bytes` of them, and the
        /// client counts as not reading.
        std::size_t max_control_messages = 64;
        Clock::duration backlog_time = std::chrono::seconds(1);
        std::size_t backlog_bytes = std::size_t{1} << 20;
    };

    enum class Pushed {
        queued,       // at the back
        replaced,     // took the place of an unsent message of its kind or tag
        not_reading,  // refused: the client is not reading (the connection should close)
    };

    explicit Outbox(Limits limits) : limits_(limits) {}

    /// Queues a message. A control message that would make the backlog too long is refused.
    /// `replaces` nonzero: an unsent message with the same tag is replaced in place (the
    /// newest pointer position wins).
    Pushed push(Kind kind, Bytes bytes, Clock::time_point now, std::uint64_t replaces = 0);
    /// Queues a stream frame; an unsent stream frame is replaced in place (newest wins).
    Pushed push_stream_frame(Bytes bytes, Clock::time_point now);

    bool empty() const { return queue_.empty(); }
    bool writing() const { return writing_; }
    /// Messages queued, the one being written included.
    std::size_t size() const { return queue_.size(); }
    /// Control messages queued and their bytes (the one being written included).
    std::size_t control_messages() const { return control_count_; }
    std::size_t control_bytes() const { return control_bytes_; }
    /// Stream frames queued and not yet being written.
    std::size_t unsent_stream_frames() const;

    /// Marks the front as being written and returns it; its buffers stay valid and unchanged
    /// until end_write(). Precondition: !empty() && !writing().
    Message& begin_write();
    /// The write of the front completed (successfully or not): it is removed. Returns its kind.
    Kind end_write();
    /// Drops every message not being written (the connection is closing). The one in flight
    /// stays until end_write().
    void drop_unsent();

  private:
    std::size_t first_unsent() const { return writing_ ? 1 : 0; }
    void forget(const Message& m);

    Limits limits_;
    std::deque<Message> queue_;
    std::size_t control_count_ = 0;
    std::size_t control_bytes_ = 0;
    bool writing_ = false;
};

}  // namespace tc
