// The WebSocket server: the listener, admission within the connection limits, /healthz and the
// gauges of /metrics, and the graceful shutdown. Each connection is an HttpSession
// (http_session.cpp) and, after an upgrade, a Session (session.cpp).

#include "net/server.hpp"

#include <fmt/format.h>
#include <charconv>
#include <chrono>
#include <functional>
#include <string>

#include <boost/asio/io_context.hpp>
#include <boost/asio/ip/tcp.hpp>
#include <boost/asio/post.hpp>
#include <boost/asio/steady_timer.hpp>
#include <boost/asio/strand.hpp>
#include <boost/beast/core.hpp>

#include "core/log.hpp"
#include "net/connection.hpp"
#include "net/metrics.hpp"
#include "net/review.hpp"
#include "render/render_service.hpp"

namespace tc {

namespace beast = boost::beast;
namespace asio = boost::asio;
using tcp = asio::ip::tcp;
using nlohmann::json;
using Clock = std::chrono::steady_clock;

namespace {

double ms_between(Clock::time_point a, Clock::time_point b) {
    return std::chrono::duration<double, std::milli>(b - a).count();
}

/// The body of GET /healthz.
std::string health_json(ServerShared& shared) {
    json j{{"status", "ok"},
           {"uptime_s", ms_between(shared.started, Clock::now()) / 1000.0},
           {"connections", shared.connections.load()},
           {"sessions", shared.sessions.load()}};
    return j.dump() + "\n";
}

void refresh_gauges(ServerShared& shared) {
    auto& m = shared.config.metrics;
    if (!m || !shared.renderer)
        return;
    m->connections.set(static_cast<double>(shared.connections.load()));
    m->sessions.set(static_cast<double>(shared.sessions.load()));
    m->gpu_bytes.set(static_cast<double>(shared.renderer->gpu_bytes()));
    const auto usage = shared.store->usage();
    m->cpu_bytes.set(static_cast<double>(usage.cpu_bytes));
    m->datasets_resident.set(static_cast<double>(usage.resident));
    m->render_queue.set(static_cast<double>(shared.renderer->queued_renders()));
    m->encode_queue.set(static_cast<double>(shared.renderer->queued_encodes()));
}

}  // namespace

struct WsServer::Impl : std::enable_shared_from_this<WsServer::Impl> {
    Impl(asio::io_context& io_, ServerConfig c)
        : io(io_),
          acceptor(asio::make_strand(io_)),
          retry(acceptor.get_executor()),
          shared(std::make_shared<ServerShared>()) {
        shared->config = std::move(c);
    }

    void accept() {
        acceptor.async_accept(asio::make_strand(io),
                              [self = shared_from_this()](beast::error_code ec, tcp::socket s) {
                                  if (ec == asio::error::operation_aborted || self->stopped)
                                      return;  // stopped
                                  if (ec) {
                                      // E.g. out of file descriptors: retry shortly instead of
                                      // spinning.
                                      log_warn("accept: {}; retrying in 100 ms", ec.message());
                                      self->retry.expires_after(std::chrono::milliseconds(100));
                                      self->retry.async_wait([self](beast::error_code e) {
                                          if (!e)
                                              self->accept();
                                      });
                                      return;
                                  }
                                  self->admit(std::move(s));
                                  self->accept();
                              });
    }

    /// A new TCP connection: within the limits on connections that have not authenticated
    /// (per address: refused; in all: the oldest of them makes room) and on file descriptors.
    void admit(tcp::socket s) {
        const auto& config = shared->config;
        beast::error_code ec;
        const auto ep = s.remote_endpoint(ec);
        const std::string address = ec ? std::string("?") : ep.address().to_string();
        const std::size_t open = shared->connections.load();
        if (open >= config.max_connections + config.max_pending) {
            log_warn("refusing a connection from {}: {} open (the limit)", address, open);
            s.close(ec);
            return;
        }
        auto admission =
            shared->pending.admit(address, config.max_pending, config.max_pending_per_address);
        if (!admission.admitted) {
            log_warn_every(refused_log_,
                           "refusing a connection from {}: {} of its connections "
                           "have not authenticated yet (the limit per address)",
                           address, config.max_pending_per_address);
            s.close(ec);
            return;
        }
        if (admission.evicted)
            admission.evicted->evict();
        start_http_session(std::move(s), shared, address);
    }

    /// A warning at most once a second (a flood of refusals must not flood the log).
    template <class... Args>
    static void log_warn_every(Clock::time_point& last, fmt::format_string<Args...> f,
                               Args&&... args) {
        const auto now = Clock::now();
        if (now - last < std::chrono::seconds(1))
            return;
        last = now;
        log_warn(f, std::forward<Args>(args)...);
    }

    void wait_for_sessions(Clock::time_point deadline, std::function<void()> done) {
        if (shared->live().empty() || Clock::now() >= deadline) {
            done();
            return;
        }
        retry.expires_after(std::chrono::milliseconds(20));
        retry.async_wait([self = shared_from_this(), deadline,
                          done = std::move(done)](beast::error_code) mutable {
            self->wait_for_sessions(deadline, std::move(done));
        });
    }

    asio::io_context& io;
    tcp::acceptor acceptor;
    asio::steady_timer retry;
    std::shared_ptr<ServerShared> shared;
    bool stopped = false;
    Clock::time_point refused_log_{};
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

void WsServer::start(RenderService& renderer, DatasetStore& store) {
    ServerShared& shared = *impl_->shared;
    shared.renderer = &renderer;
    shared.store = &store;
    shared.http.server_name = shared.config.server_name;
    shared.http.tokens = shared.config.tokens;
    shared.http.metrics = shared.config.metrics;
    shared.http.health = [&shared] { return health_json(shared); };
    shared.http.refresh_gauges = [&shared] { refresh_gauges(shared); };
    renderer.set_tile_samples(impl_->shared->config.tile_samples);
    impl_->shared->io = &impl_->io;
    impl_->shared->detached->limit = impl_->shared->config.max_detached;
    asio::post(impl_->acceptor.get_executor(), [impl = impl_]() { impl->accept(); });
}

void WsServer::stop() {
    asio::post(impl_->acceptor.get_executor(), [impl = impl_]() {
        impl->stopped = true;
        beast::error_code ec;
        impl->acceptor.close(ec);
    });
}

void WsServer::shutdown(std::chrono::milliseconds grace, std::function<void()> done) {
    asio::post(impl_->acceptor.get_executor(), [impl = impl_, grace, done = std::move(done)]() {
        impl->stopped = true;
        beast::error_code ec;
        impl->acceptor.close(ec);
        const auto live = impl->shared->live();
        log_info("shutting down: {} connection(s), up to {} ms for the frames in flight",
                 live.size(), grace.count());
        for (const auto& c : live)
            c->begin_shutdown(grace);
        // A long frame (in tiles) stops at its next tile: the grace period is kept and every
        // connection gets its close frame. (After the posts above, so each connection has its
        // `shutdown` message before the error of its abandoned frame.)
        if (impl->shared->renderer)
            impl->shared->renderer->abandon_tiled_frames();
        impl->wait_for_sessions(Clock::now() + grace, [impl, done = std::move(done)] {
            for (const auto& r : impl->shared->reviews.all())
                r->close();
            done();
        });
    });
}

std::size_t WsServer::connections() const {
    return impl_->shared->alive.load();
}

std::size_t WsServer::review_sessions() const {
    return impl_->shared->reviews.size();
}

bool is_loopback_address(const std::string& host) {
    beast::error_code ec;
    const auto a = asio::ip::make_address(host, ec);
    return !ec && a.is_loopback();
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
