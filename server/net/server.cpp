#include "net/server.hpp"

#include <fmt/format.h>
#include <atomic>
#include <charconv>
#include <chrono>
#include <deque>
#include <variant>

#include <boost/asio/dispatch.hpp>
#include <boost/asio/io_context.hpp>
#include <boost/asio/ip/tcp.hpp>
#include <boost/asio/post.hpp>
#include <boost/asio/steady_timer.hpp>
#include <boost/asio/strand.hpp>
#include <boost/beast/core.hpp>
#include <boost/beast/http.hpp>
#include <boost/beast/websocket.hpp>

#include "core/log.hpp"
#include "net/render_service.hpp"
#include "tensorcast/protocol/messages.hpp"
#include "tensorcast/protocol/scene.hpp"

namespace tc {

namespace beast = boost::beast;
namespace http = beast::http;
namespace websocket = beast::websocket;
namespace asio = boost::asio;
using tcp = asio::ip::tcp;
using nlohmann::json;

namespace {

class Session : public std::enable_shared_from_this<Session> {
  public:
    Session(tcp::socket&& socket, RenderService& renderer, const ServerConfig& config,
            std::shared_ptr<std::atomic<std::size_t>> connections)
        : connections_(std::move(connections)),
          ws_(std::move(socket)),
          renderer_(renderer),
          config_(config),
          doc_(protocol::default_scene_json()) {
        beast::error_code ec;
        auto ep = ws_.next_layer().socket().remote_endpoint(ec);
        peer_ = ec ? std::string("?") : fmt::format("{}:{}", ep.address().to_string(), ep.port());
    }

    void run() {
        asio::dispatch(ws_.get_executor(),
                       beast::bind_front_handler(&Session::read_http, shared_from_this()));
    }

  private:
    struct Outgoing {
        bool text;
        bool frame;  // counts against renders_in_flight_ until written
        std::shared_ptr<const std::vector<std::uint8_t>> bytes;
    };

    void read_http() {
        beast::get_lowest_layer(ws_).expires_after(std::chrono::seconds(30));
        request_.body_limit(8 * 1024);
        http::async_read(ws_.next_layer(), buffer_, request_,
                         beast::bind_front_handler(&Session::on_http, shared_from_this()));
    }

    void on_http(beast::error_code ec, std::size_t) {
        if (ec) {
            log_debug("{}: HTTP read: {}", peer_, ec.message());
            return;
        }
        const auto& req = request_.get();
        const std::string_view target(req.target().data(), req.target().size());
        if (!websocket::is_upgrade(req) || target != protocol::kWebSocketPath) {
            reject(target != protocol::kWebSocketPath ? http::status::not_found
                                                      : http::status::upgrade_required,
                   fmt::format("tensorcast speaks WebSocket at {}\n", protocol::kWebSocketPath));
            return;
        }
        beast::get_lowest_layer(ws_).expires_never();
        ws_.set_option(websocket::stream_base::timeout::suggested(beast::role_type::server));
        ws_.set_option(websocket::stream_base::decorator(
            [name = config_.server_name](websocket::response_type& res) {
                res.set(http::field::server, name);
            }));
        ws_.read_message_max(protocol::kMaxMessageBytes);
        ws_.async_accept(req, beast::bind_front_handler(&Session::on_accept, shared_from_this()));
    }

    void reject(http::status status, std::string body) {
        auto res = std::make_shared<http::response<http::string_body>>(status, 11);
        res->set(http::field::server, config_.server_name);
        res->set(http::field::content_type, "text/plain");
        res->body() = std::move(body);
        res->prepare_payload();
        res->keep_alive(false);
        http::async_write(ws_.next_layer(), *res,
                          [self = shared_from_this(), res](beast::error_code, std::size_t) {
                              beast::error_code ignored;
                              self->ws_.next_layer().socket().shutdown(tcp::socket::shutdown_send,
                                                                       ignored);
                          });
    }

    void on_accept(beast::error_code ec) {
        if (ec) {
            log_debug("{}: WebSocket handshake: {}", peer_, ec.message());
            return;
        }
        log_info("{}: connected", peer_);
        buffer_.consume(buffer_.size());
        do_read();
    }

    void do_read() {
        ws_.async_read(buffer_, beast::bind_front_handler(&Session::on_read, shared_from_this()));
    }

    void on_read(beast::error_code ec, std::size_t) {
        if (ec) {
            if (ec == websocket::error::message_too_big) {
                log_warn("{}: message over {} bytes, connection closed", peer_,
                         protocol::kMaxMessageBytes);
            } else if (ec != websocket::error::closed) {
                log_debug("{}: read: {}", peer_, ec.message());
            }
            log_info("{}: disconnected", peer_);
            return;
        }
        const bool text = ws_.got_text();
        const std::string message = beast::buffers_to_string(buffer_.data());
        buffer_.consume(buffer_.size());
        if (!text) {
            send_error({protocol::ErrorCode::bad_message,
                        "binary messages are not accepted from clients; send JSON text",
                        std::nullopt,
                        {}});
        } else {
            try {
                handle(message);
            } catch (const std::exception& e) {
                log_error("{}: while handling a message: {}", peer_, e.what());
                send_error({protocol::ErrorCode::internal, e.what(), std::nullopt, {}});
            }
        }
        if (!closing_)
            do_read();
    }

    void handle(const std::string& text) {
        // While a load is in flight, later messages wait for it, so replies keep the order of
        // the requests (a render after a load renders the new dataset, a second load wins).
        if (load_pending_) {
            if (held_.size() >= kMaxHeldMessages) {
                send_error({protocol::ErrorCode::busy,
                            fmt::format("a load is in progress and {} messages already wait for it",
                                        held_.size()),
                            std::nullopt,
                            {}});
                return;
            }
            held_.push_back(text);
            return;
        }
        dispatch(text);
    }

    void load_finished() {
        load_pending_ = false;
        while (!load_pending_ && !held_.empty() && !closing_) {
            const std::string text = std::move(held_.front());
            held_.pop_front();
            try {
                dispatch(text);
            } catch (const std::exception& e) {
                log_error("{}: while handling a message: {}", peer_, e.what());
                send_error({protocol::ErrorCode::internal, e.what(), std::nullopt, {}});
            }
        }
    }

    void dispatch(const std::string& text) {
        auto parsed = protocol::parse_client_message(text);
        if (!parsed) {
            send_error(parsed.error());
            return;
        }
        std::visit([this](auto& m) { on_message(m); }, *parsed);
    }

    void on_message(std::monostate&) {}

    void on_message(protocol::Hello& h) {
        if (h.protocol != protocol::kProtocolVersion) {
            send_error({protocol::ErrorCode::protocol_mismatch,
                        fmt::format("this server speaks protocol {}, the client asked for {}",
                                    protocol::kProtocolVersion, h.protocol),
                        std::nullopt, "protocol"});
            return;
        }
        hello_ = true;
        protocol::Welcome w;
        w.server = config_.server_name;
        w.renderer = renderer_.info().renderer;
        w.gl_version = renderer_.info().gl_version;
        w.datasets = renderer_.store().list();
        send_json(protocol::to_json(w));
        log_info("{}: hello from \"{}\"", peer_, h.client);
    }

    bool require_hello(std::optional<std::uint64_t> seq) {
        if (hello_)
            return true;
        send_error({protocol::ErrorCode::hello_required,
                    "send {\"type\":\"hello\",\"protocol\":1} first",
                    seq,
                    {}});
        return false;
    }

    void on_message(protocol::Load& l) {
        if (!require_hello(l.seq))
            return;
        if (!renderer_.store().contains(l.dataset)) {
            send_error({protocol::ErrorCode::unknown_dataset,
                        fmt::format("no dataset \"{}\"", l.dataset), l.seq, "dataset"});
            return;
        }
        RenderService::LoadProgress progress;
        if (l.progress) {
            progress = [weak = weak_from_this(), seq = l.seq, id = l.dataset](
                           std::string_view stage, double fraction) {
                auto self = weak.lock();
                if (!self)
                    return;
                protocol::Progress p{id, std::string(stage), fraction, seq};
                asio::post(self->ws_.get_executor(),
                           [self, p = std::move(p)] { self->send_json(protocol::to_json(p)); });
            };
        }
        load_pending_ = true;
        renderer_.load(l.dataset, std::move(progress),
                       [weak = weak_from_this(), seq = l.seq](auto result) {
                           auto self = weak.lock();
                           if (!self)
                               return;  // the connection is gone
                           asio::post(self->ws_.get_executor(),
                                      [self, seq, result = std::move(result)]() mutable {
                                          self->on_loaded(std::move(result), seq);
                                      });
                       });
    }

    void on_loaded(std::expected<RenderService::LoadResult, protocol::ProtocolError> result,
                   std::optional<std::uint64_t> seq) {
        if (!result) {
            result.error().seq = seq;
            send_error(result.error());
        } else {
            dataset_ = result->dataset;
            protocol::Loaded info = dataset_->describe();
            info.gpu_bytes = result->gpu_bytes;
            info.seq = seq;
            send_json(protocol::to_json(info));
        }
        load_finished();
    }

    void on_message(protocol::Update& u) {
        if (!require_hello(u.seq))
            return;
        if (u.seq <= state_seq_) {
            send_error({protocol::ErrorCode::stale_seq,
                        fmt::format("update seq {} is not greater than the last applied seq {}",
                                    u.seq, state_seq_),
                        u.seq, "seq"});
            return;
        }
        auto patched = protocol::apply_scene_patch(doc_, u.scene);
        if (!patched) {
            send_error({protocol::ErrorCode::bad_field,
                        fmt::format("scene.{}: {}", patched.error().field, patched.error().message),
                        u.seq, "scene." + patched.error().field});
            return;
        }
        doc_ = std::move(patched->doc);
        scene_ = patched->scene;
        state_seq_ = u.seq;
    }

    void on_message(protocol::Render& r) {
        if (!require_hello(r.seq))
            return;
        if (!dataset_) {
            send_error({protocol::ErrorCode::no_dataset,
                        "load a dataset (and wait for \"loaded\") before render",
                        r.seq,
                        {}});
            return;
        }
        if (renders_in_flight_ >= config_.max_renders_in_flight) {
            send_error(
                {protocol::ErrorCode::busy,
                 fmt::format("{} renders already in flight on this connection", renders_in_flight_),
                 r.seq,
                 {}});
            return;
        }
        ++renders_in_flight_;
        RenderService::FrameRequest req;
        req.dataset = dataset_;
        req.scene = scene_;
        req.state_seq = state_seq_;
        req.request_seq = r.seq.value_or(0);
        req.frame_number = ++frame_number_;
        req.encode.encoding = r.encoding;
        req.encode.jpeg_quality = r.quality;
        req.owner = weak_from_this();
        renderer_.render(std::move(req), [weak = weak_from_this(), seq = r.seq](auto result) {
            auto self = weak.lock();
            if (!self)
                return;  // the connection is gone
            asio::post(self->ws_.get_executor(), [self, seq, result = std::move(result)]() mutable {
                if (!result) {
                    --self->renders_in_flight_;
                    result.error().seq = seq;
                    self->send_error(result.error());
                    return;
                }
                // Still in flight until written: a client that does not read cannot make the
                // server hold more than max_renders_in_flight frames for it.
                self->send(false,
                           std::make_shared<const std::vector<std::uint8_t>>(std::move(*result)),
                           true);
            });
        });
    }

    void send_error(const protocol::ProtocolError& e) {
        log_debug("{}: error {}: {}", peer_, protocol::to_string(e.code), e.message);
        send_json(protocol::to_json(e));
    }

    void send_json(const json& j) {
        const std::string s = j.dump();
        send(true, std::make_shared<const std::vector<std::uint8_t>>(s.begin(), s.end()));
    }

    void send(bool text, std::shared_ptr<const std::vector<std::uint8_t>> bytes,
              bool frame = false) {
        if (closing_)
            return;
        if (queue_.size() >= config_.max_queued_messages) {
            log_warn("{}: client is not reading ({} messages queued); closing", peer_,
                     queue_.size());
            closing_ = true;
            beast::get_lowest_layer(ws_).close();
            return;
        }
        queue_.push_back({text, frame, std::move(bytes)});
        if (queue_.size() == 1)
            do_write();
    }

    void do_write() {
        const Outgoing& o = queue_.front();
        ws_.text(o.text);
        ws_.async_write(asio::buffer(*o.bytes),
                        beast::bind_front_handler(&Session::on_write, shared_from_this()));
    }

    void on_write(beast::error_code ec, std::size_t) {
        if (ec) {
            log_debug("{}: write: {}", peer_, ec.message());
            closing_ = true;
            queue_.clear();
            return;
        }
        if (queue_.front().frame)
            --renders_in_flight_;
        queue_.pop_front();
        if (!queue_.empty())
            do_write();
    }

    std::shared_ptr<std::atomic<std::size_t>> connections_;  // counts live sessions
    struct Counted {
        explicit Counted(std::atomic<std::size_t>& c) : count(c) { ++count; }
        ~Counted() { --count; }
        Counted(const Counted&) = delete;
        Counted& operator=(const Counted&) = delete;
        std::atomic<std::size_t>& count;
    } counted_{*connections_};
    websocket::stream<beast::tcp_stream> ws_;
    beast::flat_buffer buffer_;
    http::request_parser<http::string_body> request_;
    RenderService& renderer_;
    const ServerConfig config_;
    std::string peer_;
    std::deque<Outgoing> queue_;
    bool closing_ = false;

    static constexpr std::size_t kMaxHeldMessages = 256;
    bool load_pending_ = false;
    std::deque<std::string> held_;  // messages that arrived during the pending load
    bool hello_ = false;
    std::shared_ptr<const Dataset> dataset_;
    json doc_;
    protocol::Scene scene_;
    std::uint64_t state_seq_ = 0;
    std::uint64_t frame_number_ = 0;
    std::size_t renders_in_flight_ = 0;
};

}  // namespace

struct WsServer::Impl : std::enable_shared_from_this<WsServer::Impl> {
    Impl(asio::io_context& io_, ServerConfig c)
        : io(io_),
          acceptor(asio::make_strand(io_)),
          retry(acceptor.get_executor()),
          config(std::move(c)) {}

    void accept() {
        acceptor.async_accept(asio::make_strand(io), [self = shared_from_this()](
                                                         beast::error_code ec, tcp::socket s) {
            if (ec == asio::error::operation_aborted)
                return;  // stopped
            if (ec) {
                // E.g. out of file descriptors: retry shortly instead of spinning.
                log_warn("accept: {}; retrying in 100 ms", ec.message());
                self->retry.expires_after(std::chrono::milliseconds(100));
                self->retry.async_wait([self](beast::error_code e) {
                    if (!e)
                        self->accept();
                });
                return;
            }
            if (self->connections->load() >= self->config.max_connections) {
                log_warn("refusing a connection: {} open (the limit)", self->connections->load());
                beast::error_code ignored;
                s.close(ignored);
            } else {
                std::make_shared<Session>(std::move(s), *self->renderer, self->config,
                                          self->connections)
                    ->run();
            }
            self->accept();
        });
    }

    asio::io_context& io;
    tcp::acceptor acceptor;
    asio::steady_timer retry;
    RenderService* renderer = nullptr;
    ServerConfig config;
    std::shared_ptr<std::atomic<std::size_t>> connections =
        std::make_shared<std::atomic<std::size_t>>(0);
};

WsServer::WsServer(asio::io_context& io, ServerConfig config)
    : impl_(std::make_shared<Impl>(io, std::move(config))) {}

WsServer::~WsServer() {
    stop();
}

std::expected<std::uint16_t, std::string> WsServer::listen(const std::string& host,
                                                           std::uint16_t port) {
    beast::error_code ec;
    const auto address = asio::ip::make_address(host, ec);
    if (ec) {
        return std::unexpected(fmt::format("\"{}\" is not an IP address: {}", host, ec.message()));
    }
    const tcp::endpoint ep(address, port);
    auto& a = impl_->acceptor;
    a.open(ep.protocol(), ec);
    if (!ec)
        a.set_option(asio::socket_base::reuse_address(true), ec);
    if (!ec)
        a.bind(ep, ec);
    if (!ec)
        a.listen(asio::socket_base::max_listen_connections, ec);
    if (ec) {
        return std::unexpected(fmt::format("cannot listen on {}:{}: {}", host, port, ec.message()));
    }
    return a.local_endpoint().port();
}

void WsServer::start(RenderService& renderer) {
    impl_->renderer = &renderer;
    asio::post(impl_->acceptor.get_executor(), [impl = impl_]() { impl->accept(); });
}

void WsServer::stop() {
    asio::post(impl_->acceptor.get_executor(), [impl = impl_]() {
        beast::error_code ec;
        impl->acceptor.close(ec);
    });
}

std::expected<std::pair<std::string, std::uint16_t>, std::string> parse_listen_address(
    const std::string& text) {
    std::string host;
    std::string port_text;
    if (!text.empty() && text.front() == '[') {
        const auto close = text.find(']');
        if (close == std::string::npos || close + 1 >= text.size() || text[close + 1] != ':') {
            return std::unexpected(fmt::format("\"{}\": expected [IPv6]:PORT", text));
        }
        host = text.substr(1, close - 1);
        port_text = text.substr(close + 2);
    } else {
        const auto colon = text.rfind(':');
        if (colon == std::string::npos) {
            return std::unexpected(fmt::format("\"{}\": expected HOST:PORT", text));
        }
        host = text.substr(0, colon);
        port_text = text.substr(colon + 1);
    }
    unsigned port = 0;
    auto [ptr, ec] = std::from_chars(port_text.data(), port_text.data() + port_text.size(), port);
    if (ec != std::errc() || ptr != port_text.data() + port_text.size() || port > 65535 ||
        host.empty()) {
        return std::unexpected(
            fmt::format("\"{}\": expected HOST:PORT with a port in 0..65535", text));
    }
    if (host == "localhost")
        host = "127.0.0.1";
    return std::pair{host, static_cast<std::uint16_t>(port)};
}

}  // namespace tc
