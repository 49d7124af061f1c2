// A connection before its WebSocket (Beast's advanced_server_flex shape): the TLS handshake
// where there is one, one HTTP request, a plain answer (/healthz, /metrics, the hints) or the
// upgrade, which hands the stream and the connection's places to its WebSocket session.
#include <fmt/format.h>
#include <memory>
#include <optional>
#include <string>

#include <boost/asio/dispatch.hpp>
#include <boost/asio/post.hpp>
#include <boost/beast/core.hpp>
#include <boost/beast/http.hpp>

#include "core/log.hpp"
#include "net/connection.hpp"

namespace tc {

namespace beast = boost::beast;
namespace http = beast::http;
namespace asio = boost::asio;
namespace ssl = asio::ssl;
using tcp = asio::ip::tcp;

namespace {

class HttpSession : public Connection, public std::enable_shared_from_this<HttpSession> {
  public:
    HttpSession(tcp::socket&& socket, std::shared_ptr<ServerShared> shared)
        : shared_(std::move(shared)),
          config_(shared_->config),
          stream_(config_.tls ? transport::AnyStream::tls(std::move(socket), *config_.tls)
                              : transport::AnyStream::plain(std::move(socket))),
          executor_(stream_.get_executor()),
          slots_(std::in_place, shared_) {
        beast::error_code ec;
        // Frames are latency-bound: no Nagle (a frame's last segment would wait for the peer's
        // delayed ACK, ~40 ms on Linux).
        stream_.tcp().socket().set_option(tcp::no_delay(true), ec);
        auto ep = stream_.tcp().socket().remote_endpoint(ec);
        peer_ = ec ? std::string("?") : fmt::format("{}:{}", ep.address().to_string(), ep.port());
    }

    Slots& slots() { return *slots_; }

    void run() {
        asio::dispatch(executor_,
                       beast::bind_front_handler(&HttpSession::start, shared_from_this()));
    }

    /// Not a client yet: nothing to tell it. A request being answered is finished; one not
    /// yet read is cut. (After the upgrade the WebSocket session is in the registry itself.)
    void begin_shutdown(std::chrono::milliseconds) override {
        asio::post(executor_, [self = shared_from_this()] {
            if (!self->handed_off_ && !self->responding_)
                self->close();
        });
    }

    void evict() override {
        asio::post(executor_, [self = shared_from_this()] {
            if (self->handed_off_) {
                // Evicted as it upgraded: the WebSocket session goes instead, unless it has
                // said hello since.
                if (auto next = self->next_.lock())
                    next->evict();
                return;
            }
            log_info("{}: closed before authenticating, to make room for a new connection",
                     self->peer_);
            self->close();
        });
    }

  private:
    void start() {
        stream_.tcp().expires_after(config_.http_timeout);
        if (stream_.is_tls()) {
            stream_.async_handshake(
                ssl::stream_base::server,
                beast::bind_front_handler(&HttpSession::on_tls, shared_from_this()));
        } else {
            read();
        }
    }

    void on_tls(beast::error_code ec) {
        if (ec) {
            log_debug("{}: TLS handshake: {}", peer_, ec.message());
            return;
        }
        read();
    }

    void read() {
        parser_.emplace();
        parser_->body_limit(8 * 1024);
        parser_->header_limit(16 * 1024);
        http::async_read(stream_, buffer_, *parser_,
                         beast::bind_front_handler(&HttpSession::on_read, shared_from_this()));
    }

    void on_read(beast::error_code ec, std::size_t) {
        if (ec) {
            log_debug("{}: HTTP read: {}", peer_, ec.message());
            return;
        }
        const auto& req = parser_->get();
        if (auto answer = answer_plain(shared_->http, req)) {
            respond(std::move(*answer));
            return;
        }
        if (!slots_->take_websocket_place()) {
            log_warn("{}: refusing a WebSocket upgrade: {} connections open (the limit)", peer_,
                     config_.max_connections);
            respond({http::status::service_unavailable, "text/plain",
                     fmt::format("tensorcast: {} connections are open (the server's limit); "
                                 "try again later\n",
                                 config_.max_connections)});
            return;
        }
        handed_off_ = true;
        stream_.tcp().expires_never();
        Slots slots = std::move(*slots_);
        slots_.reset();
        next_ = start_websocket_session(std::move(stream_), shared_, peer_, std::move(slots), req);
    }

    void respond(HttpAnswer answer) {
        responding_ = true;
        auto res = std::make_shared<http::response<http::string_body>>(
            make_response(shared_->http, std::move(answer)));
        http::async_write(
            stream_, *res, [self = shared_from_this(), res](beast::error_code, std::size_t) {
                beast::error_code ignored;
                self->stream_.tcp().socket().shutdown(tcp::socket::shutdown_send, ignored);
            });
    }

    void close() {
        beast::error_code ignored;
        stream_.tcp().socket().shutdown(tcp::socket::shutdown_both, ignored);
        stream_.tcp().close();
        if (slots_)
            slots_->release();  // it no longer counts, whatever handler still holds it
    }

    std::shared_ptr<ServerShared> shared_;
    const ServerConfig& config_;
    transport::AnyStream stream_;                   // until handed to the WebSocket session
    transport::AnyStream::executor_type executor_;  // the connection's strand
    std::optional<Slots> slots_;                    // until handed to the WebSocket session
    std::weak_ptr<Connection> next_;                // the WebSocket session, once upgraded
    beast::flat_buffer buffer_;
    std::optional<http::request_parser<http::string_body>> parser_;
    std::string peer_;
    bool responding_ = false;
    bool handed_off_ = false;
};

}  // namespace

void start_http_session(tcp::socket&& socket, std::shared_ptr<ServerShared> shared,
                        const std::string& address) {
    auto c = std::make_shared<HttpSession>(std::move(socket), shared);
    c->slots().set_pending(shared->pending.add(address, c));
    shared->add(c);
    c->run();
}

}  // namespace tc
