#pragma once
// A small synchronous WebSocket client with a timeout on every operation (Boost.Beast), used by
// the `tensorcast` CLI and by the tests.

#include <chrono>
#include <cstdint>
#include <expected>
#include <memory>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

namespace tc::client {

struct Url {
    std::string host;
    std::string port;
    std::string path = "/v1";
};
/// Parses ws://HOST:PORT[/PATH] (path defaults to /v1).
std::expected<Url, std::string> parse_url(const std::string& text);

struct Message {
    bool binary = false;
    std::vector<std::uint8_t> data;
    std::string text() const { return std::string(data.begin(), data.end()); }
};

class WsClient {
  public:
    WsClient();
    ~WsClient();
    WsClient(const WsClient&) = delete;
    WsClient& operator=(const WsClient&) = delete;

    std::expected<void, std::string> connect(const Url& url, std::chrono::milliseconds timeout);
    std::expected<void, std::string> send_text(const std::string& text,
                                               std::chrono::milliseconds timeout);
    std::expected<void, std::string> send_json(const nlohmann::json& j,
                                               std::chrono::milliseconds timeout) {
        return send_text(j.dump(), timeout);
    }
    std::expected<void, std::string> send_binary(const std::vector<std::uint8_t>& bytes,
                                                 std::chrono::milliseconds timeout);
    /// Next message; an error on timeout or when the connection closed.
    std::expected<Message, std::string> read(std::chrono::milliseconds timeout);
    /// Next message, which must be a JSON text message.
    std::expected<nlohmann::json, std::string> read_json(std::chrono::milliseconds timeout);
    void close();
    /// The close code the server sent, once a read has failed because it closed (else 0).
    int close_code() const;

  private:
    std::expected<void, std::string> write(bool text, const void* data, std::size_t size,
                                           std::chrono::milliseconds timeout);
    struct Impl;
    std::unique_ptr<Impl> impl_;
};

}  // namespace tc::client
