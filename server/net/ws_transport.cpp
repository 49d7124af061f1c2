#include "net/ws_transport.hpp"

#include <algorithm>
#include <array>

#include <boost/asio/buffer.hpp>
#include <boost/beast/core/bind_handler.hpp>
#include <boost/beast/core/buffers_to_string.hpp>
#include <boost/beast/websocket.hpp>

#include "core/log.hpp"
#include "net/metrics.hpp"
#include "tensorcast/protocol/frame.hpp"
#include "tensorcast/protocol/messages.hpp"

namespace tc {

namespace beast = boost::beast;
namespace http = beast::http;
namespace websocket = beast::websocket;
namespace asio = boost::asio;
using tcp = asio::ip::tcp;

WsTransport::WsTransport(transport::AnyStream&& stream, Events& events, Settings settings)
    : events_(events),
      settings_(std::move(settings)),
      ws_(std::move(stream)),
      outbox_({.max_control_messages = settings_.max_queued_messages}),
      stall_timer_(ws_.get_executor()),
      close_timer_(ws_.get_executor()) {}

bool WsTransport::is_tls() const {
    return ws_.next_layer().is_tls();
}

void WsTransport::accept(const http::request<http::string_body>& req,
                         const std::string& server_name) {
    // Beast's server defaults, but with pings: a peer that vanished without a close (a review
    // participant that only watches sends nothing for minutes) is found by its missing pong, so
    // its place is kept and the floor released.
    auto timeouts = websocket::stream_base::timeout::suggested(beast::role_type::server);
    timeouts.keep_alive_pings = true;
    ws_.set_option(timeouts);
    ws_.set_option(
        websocket::stream_base::decorator([name = server_name](websocket::response_type& res) {
            res.set(http::field::server, name);
        }));
    ws_.read_message_max(protocol::kMaxMessageBytes);
    // One WebSocket frame per message: no 4 KiB fragments, fewer writes.
    ws_.auto_fragment(false);
    ws_.async_accept(req, [this, hold = events_.hold()](beast::error_code ec) { on_accept(ec); });
}

void WsTransport::on_accept(beast::error_code ec) {
    if (ec) {
        log_debug("{}: WebSocket handshake: {}", settings_.peer, ec.message());
        return;
    }
    events_.opened();
    do_read();
}

// ---- reading -----------------------------------------------------------------------------------

void WsTransport::do_read() {
    ws_.async_read(buffer_, [this, hold = events_.hold()](beast::error_code ec, std::size_t n) {
        on_read(ec, n);
    });
}

void WsTransport::on_read(beast::error_code ec, std::size_t) {
    if (ec) {
        if (ec == websocket::error::message_too_big) {
            log_warn("{}: message over {} bytes, connection closed (1009)", settings_.peer,
                     protocol::kMaxMessageBytes);
        } else if (ec != websocket::error::closed) {
            log_debug("{}: read: {}", settings_.peer, ec.message());
        }
        log_info("{}: disconnected", settings_.peer);
        mark_closed(Closed::by_peer);
        return;
    }
    const bool text = ws_.got_text();
    std::string message = beast::buffers_to_string(buffer_.data());
    buffer_.consume(buffer_.size());
    if (open())
        events_.received(std::move(message), text);
    // Once closing after a flush, no new read: the close (async_close) reads the peer's reply
    // itself. A read left waiting beside it deadlocks in Boost 1.74's Beast when the peer's next
    // frame is a protocol error (invalid UTF-8 after a fatal hello, finding 4 of
    // docs/fuzzing.md): the read suspends to send its own close frame while the close suspends
    // to read, and neither is resumed, not even when the socket is closed.
    if (open())
        do_read();
}

// ---- writing -----------------------------------------------------------------------------------

void WsTransport::send_text(const std::string& text, std::uint64_t replaces) {
    send(Kind::control, std::make_shared<const std::vector<std::uint8_t>>(text.begin(), text.end()),
         replaces);
}

void WsTransport::send_frame(Bytes bytes, Kind kind) {
    if (kind != Kind::stream_frame) {
        send(kind, std::move(bytes));
        return;
    }
    // Newest wins: a stream frame still waiting in the queue is replaced, in place.
    if (!open())
        return;
    if (outbox_.push_stream_frame(std::move(bytes), Clock::now()) == Outbox::Pushed::replaced) {
        if (settings_.metrics)
            settings_.metrics->frames_replaced_total.inc();
        return;
    }
    if (!outbox_.writing())
        do_write();
}

void WsTransport::send(Kind kind, Bytes bytes, std::uint64_t replaces) {
    if (!open())
        return;
    const std::size_t size = bytes->size();
    switch (outbox_.push(kind, std::move(bytes), Clock::now(), replaces)) {
        case Outbox::Pushed::not_reading:
            // A close frame would wait behind the queue too: the connection is cut.
            log_warn("{}: client is not reading ({} messages, {} KiB queued); closing",
                     settings_.peer, outbox_.size(), (outbox_.control_bytes() + size) / 1024);
            if (settings_.metrics)
                settings_.metrics->errors_total.with("not_reading").inc();
            cut();
            return;
        case Outbox::Pushed::replaced:
            return;
        case Outbox::Pushed::queued:
            if (!outbox_.writing())
                do_write();
            return;
    }
}

void WsTransport::do_write() {
    Outbox::Message& o = outbox_.begin_write();
    ws_.text(o.kind == Kind::control);
    auto done = [this, hold = events_.hold()](beast::error_code ec, std::size_t n) {
        on_write(ec, n);
    };
    if (o.kind == Kind::control || o.bytes->size() < protocol::kFrameHeaderSize) {
        ws_.async_write(asio::buffer(*o.bytes), std::move(done));
        return;
    }
    ++frames_sent_;
    std::copy_n(o.bytes->begin(), protocol::kFrameHeaderSize, o.head.begin());
    protocol::set_frame_number(o.head, frames_sent_);
    if (o.kind == Kind::stream_frame) {
        unacked_.push_back(frames_sent_);
        arm_stall();
    }
    const std::array<asio::const_buffer, 2> buffers{
        asio::buffer(o.head), asio::buffer(o.bytes->data() + protocol::kFrameHeaderSize,
                                           o.bytes->size() - protocol::kFrameHeaderSize)};
    ws_.async_write(buffers, std::move(done));
}

void WsTransport::on_write(beast::error_code ec, std::size_t bytes) {
    // The write that just completed used the queue's front: only now may it go.
    const Kind kind = outbox_.end_write();
    if (ec || closing_) {
        // Failed, or the connection was closed (a cut, a read error) while the write was in
        // flight: nothing more is written, and what is queued is released.
        if (ec)
            log_info("{}: write failed ({}); connection closed", settings_.peer, ec.message());
        outbox_.drop_unsent();
        mark_closed(Closed::write_failed);
        return;
    }
    if (settings_.metrics)
        settings_.metrics->bytes_out_total.inc(bytes);
    events_.written(kind);
    if (closing_)
        return;  // the owner closed in answer
    if (!outbox_.empty()) {
        if (!outbox_.writing())
            do_write();
        return;
    }
    if (closing_after_flush_) {
        do_close();
        return;
    }
    events_.drained();
}

// ---- acknowledgements --------------------------------------------------------------------------

bool WsTransport::ack(std::uint64_t frame) {
    if (frame > frames_sent_)
        return false;
    while (!unacked_.empty() && unacked_.front() <= frame)
        unacked_.pop_front();
    if (unacked_.empty())
        stall_timer_.cancel();
    arm_stall();
    return true;
}

/// A stream frame unacknowledged for stall_timeout: the client stopped reading (or acking). The
/// owner closes it so that it holds nothing (frames, a render slot) for long.
void WsTransport::arm_stall() {
    if (unacked_.empty() || stall_frame_ == unacked_.front() || closing_)
        return;
    stall_frame_ = unacked_.front();
    stall_timer_.expires_after(settings_.stall_timeout);
    stall_timer_.async_wait([this, hold = events_.hold()](beast::error_code ec) {
        if (ec || closing_ || unacked_.empty() || unacked_.front() != stall_frame_)
            return;
        events_.stalled(stall_frame_);
    });
}

// ---- closing -----------------------------------------------------------------------------------

void WsTransport::close_after_flush(std::uint16_t code, std::string reason) {
    if (!open())
        return;
    closing_after_flush_ = true;
    close_code_ = code;
    close_reason_ = std::move(reason);
    // A peer that never reads would keep the queue full: cut it after a while.
    close_timer_.expires_after(std::chrono::seconds(2));
    close_timer_.async_wait([this, hold = events_.hold()](beast::error_code ec) {
        if (!ec)
            cut();
    });
    if (!outbox_.writing())
        do_close();
}

void WsTransport::do_close() {
    if (closing_)
        return;
    mark_closed(Closed::handshake);
    ws_.async_close(
        websocket::close_reason(static_cast<websocket::close_code>(close_code_), close_reason_),
        [this, hold = events_.hold()](beast::error_code) { close_timer_.cancel(); });
}

void WsTransport::cut() {
    // The message being written stays in the queue until its write completes (on_write
    // releases it): its buffers are in use by the stream until then.
    outbox_.drop_unsent();
    close_timer_.cancel();
    mark_closed(Closed::cut);
    beast::error_code ignored;
    ws_.next_layer().tcp().socket().shutdown(tcp::socket::shutdown_both, ignored);
    ws_.next_layer().tcp().close();
}

void WsTransport::mark_closed(Closed how) {
    closing_ = true;
    stall_timer_.cancel();
    if (how != Closed::handshake)
        close_timer_.cancel();
    events_.closed(how);
}

}  // namespace tc
