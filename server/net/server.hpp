#pragma once
// The WebSocket front (Boost.Beast): one strand per connection, one write in flight with a
// bounded queue, size limits before allocation, errors as error_code, never thrown into the
// io_context. Protocol: protocol/PROTOCOL.md.

#include <cstdint>
#include <expected>
#include <memory>
#include <string>

namespace boost::asio {
class io_context;
}

namespace tc {

class RenderService;

struct ServerConfig {
    std::string server_name = "tensorcast-server/" TENSORCAST_VERSION;
    std::size_t max_renders_in_flight = 4;  // per connection; more get `busy`
    std::size_t max_queued_messages = 64;   // per connection; beyond this it is closed
    std::size_t max_connections = 256;      // beyond this, new connections are closed at once
};

class WsServer {
  public:
    explicit WsServer(boost::asio::io_context& io, ServerConfig config = {});
    ~WsServer();
    WsServer(const WsServer&) = delete;
    WsServer& operator=(const WsServer&) = delete;

    /// Binds and listens; returns the bound port (useful with port 0).
    std::expected<std::uint16_t, std::string> listen(const std::string& host, std::uint16_t port);
    /// Starts accepting connections (call after listen); `renderer` must outlive the server.
    void start(RenderService& renderer);
    /// Stops accepting; existing connections end when the io_context stops.
    void stop();

  private:
    struct Impl;
    std::shared_ptr<Impl> impl_;
};

/// Parses "HOST:PORT" ("[::1]:8700" for IPv6).
std::expected<std::pair<std::string, std::uint16_t>, std::string> parse_listen_address(
    const std::string& text);

}  // namespace tc
