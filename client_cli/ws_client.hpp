#pragma once
// A small synchronous WebSocket client with a timeout on every operation (Boost.Beast), over
// plain TCP (ws://) or TLS (wss://, OpenSSL), used by the `tensorcast` CLI and by the tests.

#include <chrono>
#include <cstdint>
#include <expected>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

namespace tc::client {

struct Url {
    Url() = default;
    Url(std::string host_, std::string port_, std::string path_ = "/v1", bool tls_ = false)
        : host(std::move(host_)), port(std::move(port_)), path(std::move(path_)), tls(tls_) {}
    std::string host;
    std::string port;
    std::string path = "/v1";
    bool tls = false;  // wss://
    /// ws[s]://HOST:PORT/PATH
    std::string to_string() const;
};
/// Parses ws://HOST:PORT[/PATH] or wss://HOST:PORT[/PATH] (port defaults to 8700, path to /v1;
/// an IPv6 host in brackets).
std::expected<Url, std::string> parse_url(const std::string& text);

/// How a wss:// connection checks the server's certificate.
struct TlsOptions {
    /// A PEM file of CA certificates to trust (a self-signed certificate is its own CA); empty:
    /// the system's trust store.
    std::string ca_file;
    /// Do not verify the certificate at all (development only: anyone on the path can pose as
    /// the server).
    bool insecure = false;
};

struct Message {
    bool binary = false;
    std::vector<std::uint8_t> data;
    std::string text() const { return std::string(data.begin(), data.end()); }
};

class WsClient {
  public:
    WsClient();
    explicit WsClient(TlsOptions tls);
    ~WsClient();
    WsClient(const WsClient&) = delete;
    WsClient& operator=(const WsClient&) = delete;

    /// Connects over TCP, then TLS when `url.tls`, then the WebSocket handshake.
    std::expected<void, std::string> connect(const Url& url, std::chrono::milliseconds timeout);
    std::expected<void, std::string> send_text(const std::string& text,
                                               std::chrono::milliseconds timeout);
    std::expected<void, std::string> send_json(const nlohmann::json& j,
                                               std::chrono::milliseconds timeout) {
        return send_text(j.dump(), timeout);
    }
    std::expected<void, std::string> send_binary(const std::vector<std::uint8_t>& bytes,
                                                 std::chrono::milliseconds timeout);
    /// Next message; an error on timeout (the connection is then closed) or when it closed.
    std::expected<Message, std::string> read(std::chrono::milliseconds timeout);
    /// Next message if one arrives within `wait`, else nothing (the connection stays open and
    /// the read goes on at the next call); an error when the connection closed or failed.
    std::expected<std::optional<Message>, std::string> poll(std::chrono::milliseconds wait);
    /// Next message, which must be a JSON text message.
    std::expected<nlohmann::json, std::string> read_json(std::chrono::milliseconds timeout);
    void close();
    /// The close code the server sent, once a read has failed because it closed (else 0).
    int close_code() const;
    /// Whether the connection is TLS.
    bool tls() const;

  private:
    std::expected<void, std::string> write(bool text, const void* data, std::size_t size,
                                           std::chrono::milliseconds timeout);
    struct Impl;
    std::unique_ptr<Impl> impl_;
};

}  // namespace tc::client
