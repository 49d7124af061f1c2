#pragma once
// The WebSocket front (Boost.Beast): one strand per connection, one write in flight with a
// bounded queue, size limits before allocation, errors as error_code, never thrown into the
// io_context. Plain ws:// or TLS (wss://), token authentication, per-connection rate limits,
// hello and idle timeouts, the stream with its quality ladder and flow control, GET /healthz
// and GET /metrics on the same port, and a graceful shutdown. Protocol: protocol/PROTOCOL.md.

#include <chrono>
#include <cstdint>
#include <expected>
#include <functional>
#include <memory>
#include <string>

#include "tensorcast/protocol/scene.hpp"

namespace boost::asio {
class io_context;
namespace ssl {
class context;
}
}  // namespace boost::asio

namespace tc {

class BookmarkStore;
class DatasetStore;
class RenderService;
class TokenStore;
struct ServerMetrics;

struct ServerConfig {
    std::string server_name = "tensorcast-server/" TENSORCAST_VERSION;
    std::size_t max_renders_in_flight = 4;  // on-demand renders per connection; more get `busy`
    std::size_t max_frames_in_flight = 2;   // unacknowledged stream frames per connection
    /// Replies and events (not frames) waiting to be sent on one connection: more than this
    /// for over a second, or over 1 MiB of them, and the client is not reading: it is cut.
    std::size_t max_queued_messages = 64;
    /// WebSocket connections (upgraded); an upgrade beyond this is answered HTTP 503.
    std::size_t max_connections = 256;
    /// Connections that have not yet authenticated (from accept to a valid hello): beyond
    /// `max_pending` in all, the oldest of them is closed to make room (so a new client and
    /// GET /healthz always get in); beyond `max_pending_per_address` from one address, a new one
    /// is closed at once.
    std::size_t max_pending = 64;
    std::size_t max_pending_per_address = 16;

    /// Tokens and their roles; null: the server is open (every client is admin), which the
    /// command line allows only on a loopback address.
    std::shared_ptr<const TokenStore> tokens;
    /// TLS (wss://) when set: every connection must speak TLS.
    std::shared_ptr<boost::asio::ssl::context> tls;
    /// Counters for GET /metrics; null: none kept (GET /metrics answers 404).
    std::shared_ptr<ServerMetrics> metrics;

    std::chrono::milliseconds http_timeout{5000};    // accept (TLS handshake, request) to upgrade
    std::chrono::milliseconds hello_timeout{5000};   // upgrade to hello
    std::chrono::milliseconds idle_timeout{300000};  // no message from the client
    double rate_per_s = 240.0;                       // messages per second, sustained
    double rate_burst = 480.0;
    std::chrono::milliseconds flood_after{5000};  // over the limit this long: closed (1008)

    // The quality ladder of the stream.
    std::chrono::milliseconds settle{150};  // no update for this long: full quality
    protocol::Preset interactive_preset = protocol::Preset::interactive;
    int interactive_jpeg_quality = 80;
    bool interactive_subsampled = true;  // 4:2:0 while moving (labelled in the frame flags)
    int full_jpeg_quality = 95;          // always 4:4:4

    /// The most one frame may cost, in ray samples (RenderService::frame_samples: pixels times
    /// samples along the tensor grid's diagonal), by the token's role; 0: no limit. A render,
    /// or an update that would make the view's full-quality frame cost more, is refused with
    /// `too_costly`. (2e9: 1920x1080 at the refined preset on a 112x112x32 scan, 1.3e9, passes;
    /// a 2048x2048 reference frame of the phantom, 4.8e9, does not.)
    double max_frame_samples_viewer = 2e9;
    double max_frame_samples_presenter = 8e9;
    double max_frame_samples_admin = 0;
    /// Frames over this many samples are rendered in bands of about this cost, interleaved with
    /// other connections' frames (RenderService::set_tile_samples; applied by the caller).
    double tile_samples = 32e6;

    /// A connection with stream frames unacknowledged this long (it stopped reading, or
    /// acking) is closed with `not_reading` (4009).
    std::chrono::milliseconds stall_timeout{15000};

    // Review sessions (PROTOCOL.md, "Review sessions").
    /// Where bookmarks are kept; null: bookmark_save and _restore are refused.
    std::shared_ptr<BookmarkStore> bookmarks;
    std::size_t max_sessions = 32;
    std::size_t max_participants = 64;  // per session
    std::size_t max_detached = 4;       // per server (one GPU): each renders on its own
    std::chrono::milliseconds rejoin_grace{30000};
    int low_tier_jpeg_quality = 50;
    int small_tier_jpeg_quality = 75;
};

class WsServer {
  public:
    explicit WsServer(boost::asio::io_context& io, ServerConfig config = {});
    ~WsServer();
    WsServer(const WsServer&) = delete;
    WsServer& operator=(const WsServer&) = delete;

    /// Binds and listens; returns the bound port (useful with port 0).
    std::expected<std::uint16_t, std::string> listen(const std::string& host, std::uint16_t port);
    /// Starts accepting connections (call after listen). Clients render through `renderer` and
    /// load from `store` (the one `renderer` makes datasets resident from); both must outlive
    /// the server.
    void start(RenderService& renderer, DatasetStore& store);
    /// Stops accepting; existing connections end when the io_context stops.
    void stop();
    /// Graceful shutdown: stops accepting, sends every client `shutdown`, lets the frames in
    /// flight finish and closes each connection with 1001, then calls `done` (on an io thread)
    /// once every connection has gone or `grace` has passed (the rest are then cut).
    void shutdown(std::chrono::milliseconds grace, std::function<void()> done);
    /// Connections that exist now (until every handler of a closed one has run; the limits
    /// stop counting a connection when it is closed).
    std::size_t connections() const;
    /// Review sessions open now.
    std::size_t review_sessions() const;

  private:
    struct Impl;
    std::shared_ptr<Impl> impl_;
};

/// Parses "HOST:PORT" ("[::1]:8700" for IPv6).
std::expected<std::pair<std::string, std::uint16_t>, std::string> parse_listen_address(
    const std::string& text);

/// Whether `host` (an IP address) is a loopback address.
bool is_loopback_address(const std::string& host);

}  // namespace tc
