#pragma once
// The transport under one WebSocket connection: the stream, its reads, the write queue with one
// write in flight (net/outbox.hpp), frame numbering and the acknowledgements of stream frames
// with their stall timer, and the close (after a flush, or cut at once). It knows nothing of the
// protocol: the connection's protocol session (session.cpp) receives its messages and events
// through WsTransport::Events and decides what to send.
//
// Threading: every member runs on the connection's strand (the stream's executor). Handlers of
// asynchronous operations keep the owner alive through Events::hold(); the transport is a member
// of its owner.

#include <chrono>
#include <cstdint>
#include <deque>
#include <memory>
#include <string>
#include <vector>

#include <boost/asio/steady_timer.hpp>
#include <boost/beast/core/flat_buffer.hpp>
#include <boost/beast/http/message.hpp>
#include <boost/beast/http/string_body.hpp>
#include <boost/beast/websocket/stream.hpp>

#include "net/outbox.hpp"
#include "tensorcast/transport/any_stream.hpp"

namespace tc {

struct ServerMetrics;

class WsTransport {
  public:
    using Clock = std::chrono::steady_clock;
    using Kind = Outbox::Kind;
    using Bytes = Outbox::Bytes;

    /// How the transport closed (Events::closed).
    enum class Closed {
        by_peer,       // a read failed: the peer closed or vanished
        write_failed,  // a write failed
        cut,           // cut() (a client that does not read, a close that did not finish)
        handshake,     // the graceful close after a flush began
    };

    /// What the owner (the protocol session) is told. Called on the strand.
    class Events {
      public:
        virtual ~Events() = default;
        /// Keeps the owner (and so this transport) alive while an operation is pending.
        virtual std::shared_ptr<void> hold() = 0;
        /// The WebSocket handshake completed; reading starts after this returns.
        virtual void opened() = 0;
        /// A message arrived while open (not closing). `text`: a text message.
        virtual void received(std::string message, bool text) = 0;
        /// A write completed successfully; `kind` is what it carried.
        virtual void written(Kind kind) = 0;
        /// The queue is empty and nothing is being written (not while closing after a flush).
        virtual void drained() = 0;
        /// The oldest unacknowledged stream frame stayed so for the stall timeout.
        virtual void stalled(std::uint64_t frame) = 0;
        /// The transport closed, or began its closing handshake (`handshake`, which a cut may
        /// follow). May come more than once (a write in flight fails after a cut): idempotent.
        virtual void closed(Closed how) = 0;
    };

    struct Settings {
        std::string peer;  // for the log
        std::size_t max_queued_messages = 64;
        std::chrono::milliseconds stall_timeout{10000};
        ServerMetrics* metrics = nullptr;  // bytes out, frames replaced, not_reading
    };

    WsTransport(transport::AnyStream&& stream, Events& events, Settings settings);

    /// Answers the upgrade request with `server_name`; then reads until closed.
    void accept(const boost::beast::http::request<boost::beast::http::string_body>& req,
                const std::string& server_name);

    boost::asio::any_io_executor executor() { return ws_.get_executor(); }
    bool is_tls() const;
    /// Neither closed nor closing after a flush: messages are sent and read.
    bool open() const { return !closing_ && !closing_after_flush_; }
    /// Closed or in the closing handshake: nothing more is written.
    bool closed() const { return closing_; }

    /// Queues a control message (JSON text). `replaces` nonzero: an unsent message with the
    /// same tag is replaced. A client too far behind is cut (not_reading).
    void send_text(const std::string& text, std::uint64_t replaces = 0);
    void send(Kind kind, Bytes bytes, std::uint64_t replaces = 0);
    /// A frame; a stream frame replaces an unsent stream frame in place (newest wins).
    void send_frame(Bytes bytes, Kind kind);

    /// The frame number of the last frame whose write began.
    std::uint64_t frames_sent() const { return frames_sent_; }
    /// Releases the stream frames up to `frame`; false if `frame` has not been sent.
    bool ack(std::uint64_t frame);
    /// Stream frames queued and not yet acknowledged (the one being written among them).
    std::size_t stream_frames_in_flight() const {
        return outbox_.unsent_stream_frames() + unacked_.size();
    }

    /// Sends what is queued, then the close frame with `code` and `reason`; a peer that does not
    /// read it within 2 s is cut.
    void close_after_flush(std::uint16_t code, std::string reason);
    /// Closes the socket at once; what is queued is dropped.
    void cut();

  private:
    void on_accept(boost::beast::error_code ec);
    void do_read();
    void on_read(boost::beast::error_code ec, std::size_t bytes);
    void do_write();
    void on_write(boost::beast::error_code ec, std::size_t bytes);
    void arm_stall();
    void do_close();
    /// Marks the transport closed and tells the owner.
    void mark_closed(Closed how);

    Events& events_;
    Settings settings_;
    boost::beast::websocket::stream<transport::AnyStream> ws_;
    boost::beast::flat_buffer buffer_;
    Outbox outbox_;
    boost::asio::steady_timer stall_timer_;  // stream frames unacknowledged too long
    boost::asio::steady_timer close_timer_;  // the close after a flush's last resort
    std::uint64_t stall_frame_ = 0;          // the frame it watches
    std::uint64_t frames_sent_ = 0;
    std::deque<std::uint64_t> unacked_;
    bool closing_ = false;  // closed or closing: nothing more is sent
    bool closing_after_flush_ = false;
    std::uint16_t close_code_ = 1000;
    std::string close_reason_;
};

}  // namespace tc
