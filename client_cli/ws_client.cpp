#include "ws_client.hpp"

#include <fmt/format.h>
#include <optional>

#include <boost/asio/connect.hpp>
#include <boost/asio/io_context.hpp>
#include <boost/asio/ip/tcp.hpp>
#include <boost/beast/core.hpp>
#include <boost/beast/websocket.hpp>

namespace tc::client {

namespace beast = boost::beast;
namespace websocket = beast::websocket;
namespace asio = boost::asio;
using tcp = asio::ip::tcp;

std::expected<Url, std::string> parse_url(const std::string& text) {
    const std::string scheme = "ws://";
    if (text.rfind("wss://", 0) == 0) {
        return std::unexpected("wss:// (TLS) is not supported yet; use ws://");
    }
    if (text.rfind(scheme, 0) != 0) {
        return std::unexpected(fmt::format("\"{}\": the server URL must start with ws://", text));
    }
    std::string rest = text.substr(scheme.size());
    Url u;
    if (auto slash = rest.find('/'); slash != std::string::npos) {
        u.path = rest.substr(slash);
        rest = rest.substr(0, slash);
    }
    if (!rest.empty() && rest.front() == '[') {
        const auto close = rest.find(']');
        if (close == std::string::npos)
            return std::unexpected("unterminated [IPv6] host");
        u.host = rest.substr(1, close - 1);
        rest = rest.substr(close + 1);
        if (!rest.empty() && rest.front() == ':')
            u.port = rest.substr(1);
    } else if (auto colon = rest.rfind(':'); colon != std::string::npos) {
        u.host = rest.substr(0, colon);
        u.port = rest.substr(colon + 1);
    } else {
        u.host = rest;
    }
    if (u.port.empty())
        u.port = "8700";
    if (u.host.empty())
        return std::unexpected(fmt::format("\"{}\": no host", text));
    if (u.port.find_first_not_of("0123456789") != std::string::npos) {
        return std::unexpected(fmt::format("\"{}\": bad port \"{}\"", text, u.port));
    }
    return u;
}

struct WsClient::Impl {
    asio::io_context io;
    std::optional<websocket::stream<beast::tcp_stream>> ws;
    beast::flat_buffer buffer;

    /// Runs the io_context until `done` or the timeout; on timeout closes the socket.
    bool run(const bool& done, std::chrono::milliseconds timeout) {
        io.restart();
        io.run_for(timeout);
        if (done)
            return true;
        if (ws)
            beast::get_lowest_layer(*ws).close();
        io.restart();
        io.run();  // let the cancelled operation complete
        return false;
    }
};

WsClient::WsClient() : impl_(std::make_unique<Impl>()) {}
WsClient::~WsClient() {
    close();
}

std::expected<void, std::string> WsClient::connect(const Url& url,
                                                   std::chrono::milliseconds timeout) {
    auto& m = *impl_;
    m.ws.emplace(m.io);
    tcp::resolver resolver(m.io);
    beast::error_code ec;
    auto endpoints = resolver.resolve(url.host, url.port, ec);
    if (ec) {
        return std::unexpected(fmt::format("cannot resolve {}: {}", url.host, ec.message()));
    }
    bool done = false;
    beast::get_lowest_layer(*m.ws).async_connect(endpoints,
                                                 [&](beast::error_code e, const tcp::endpoint&) {
                                                     ec = e;
                                                     done = true;
                                                 });
    if (!m.run(done, timeout)) {
        return std::unexpected(fmt::format("connecting to {}:{} timed out", url.host, url.port));
    }
    if (ec) {
        return std::unexpected(
            fmt::format("cannot connect to {}:{}: {}", url.host, url.port, ec.message()));
    }
    done = false;
    m.ws->read_message_max(256u << 20);
    m.ws->async_handshake(url.host + ":" + url.port, url.path, [&](beast::error_code e) {
        ec = e;
        done = true;
    });
    if (!m.run(done, timeout)) {
        return std::unexpected("WebSocket handshake timed out");
    }
    if (ec) {
        return std::unexpected(fmt::format("WebSocket handshake with {}:{}{} failed: {}", url.host,
                                           url.port, url.path, ec.message()));
    }
    return {};
}

std::expected<void, std::string> WsClient::write(bool text, const void* data, std::size_t size,
                                                 std::chrono::milliseconds timeout) {
    auto& m = *impl_;
    if (!m.ws)
        return std::unexpected("not connected");
    beast::error_code ec;
    bool done = false;
    m.ws->text(text);
    m.ws->async_write(asio::buffer(data, size), [&](beast::error_code e, std::size_t) {
        ec = e;
        done = true;
    });
    if (!m.run(done, timeout))
        return std::unexpected("sending timed out");
    if (ec)
        return std::unexpected(fmt::format("sending failed: {}", ec.message()));
    return {};
}

std::expected<void, std::string> WsClient::send_text(const std::string& text,
                                                     std::chrono::milliseconds timeout) {
    return write(true, text.data(), text.size(), timeout);
}

std::expected<void, std::string> WsClient::send_binary(const std::vector<std::uint8_t>& bytes,
                                                       std::chrono::milliseconds timeout) {
    return write(false, bytes.data(), bytes.size(), timeout);
}

std::expected<Message, std::string> WsClient::read(std::chrono::milliseconds timeout) {
    auto& m = *impl_;
    if (!m.ws)
        return std::unexpected("not connected");
    beast::error_code ec;
    bool done = false;
    m.buffer.consume(m.buffer.size());
    m.ws->async_read(m.buffer, [&](beast::error_code e, std::size_t) {
        ec = e;
        done = true;
    });
    if (!m.run(done, timeout))
        return std::unexpected("timed out waiting for the server");
    if (ec == websocket::error::closed) {
        const auto reason = m.ws->reason();
        return std::unexpected(fmt::format("the server closed the connection ({} {})",
                                           static_cast<int>(reason.code),
                                           std::string(reason.reason.c_str())));
    }
    if (ec)
        return std::unexpected(fmt::format("reading failed: {}", ec.message()));
    Message msg;
    msg.binary = m.ws->got_binary();
    const auto data = m.buffer.data();
    msg.data.resize(data.size());
    asio::buffer_copy(asio::buffer(msg.data), data);
    return msg;
}

std::expected<nlohmann::json, std::string> WsClient::read_json(std::chrono::milliseconds timeout) {
    auto msg = read(timeout);
    if (!msg)
        return std::unexpected(msg.error());
    if (msg->binary)
        return std::unexpected("expected a JSON message, got a binary frame");
    auto j = nlohmann::json::parse(msg->data.begin(), msg->data.end(), nullptr, false);
    if (j.is_discarded())
        return std::unexpected("the server sent invalid JSON");
    return j;
}

int WsClient::close_code() const {
    return impl_->ws ? static_cast<int>(impl_->ws->reason().code) : 0;
}

void WsClient::close() {
    auto& m = *impl_;
    if (!m.ws || !beast::get_lowest_layer(*m.ws).socket().is_open())
        return;
    bool done = false;
    m.ws->async_close(websocket::close_code::normal, [&](beast::error_code) { done = true; });
    m.run(done, std::chrono::milliseconds(1000));
    m.ws.reset();
}

}  // namespace tc::client
