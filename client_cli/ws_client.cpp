#include "ws_client.hpp"

#include <fmt/format.h>
#include <openssl/ssl.h>
#include <openssl/x509.h>
#include <cerrno>
#include <cstdio>
#include <cstring>
#include <optional>

#include <boost/asio/connect.hpp>
#include <boost/asio/io_context.hpp>
#include <boost/asio/ip/address.hpp>
#include <boost/asio/ip/tcp.hpp>
#include <boost/asio/ssl/context.hpp>
#include <boost/beast/core.hpp>
#include <boost/beast/websocket.hpp>

#include "tensorcast/transport/any_stream.hpp"

namespace tc::client {

namespace beast = boost::beast;
namespace websocket = beast::websocket;
namespace asio = boost::asio;
namespace ssl = asio::ssl;
using tcp = asio::ip::tcp;

std::string Url::to_string() const {
    const bool v6 = host.find(':') != std::string::npos;
    return fmt::format("{}://{}{}{}:{}{}", tls ? "wss" : "ws", v6 ? "[" : "", host, v6 ? "]" : "",
                       port, path);
}

std::expected<Url, std::string> parse_url(const std::string& text) {
    Url u;
    std::string rest;
    if (text.rfind("wss://", 0) == 0) {
        u.tls = true;
        rest = text.substr(6);
    } else if (text.rfind("ws://", 0) == 0) {
        rest = text.substr(5);
    } else {
        return std::unexpected(
            fmt::format("\"{}\": the server URL must start with ws:// (or wss:// for TLS)", text));
    }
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

namespace {

/// ws:// or wss:// (one type: see any_stream.hpp).
using Ws = websocket::stream<transport::AnyStream>;

bool is_ip_address(const std::string& host) {
    beast::error_code ec;
    (void)asio::ip::make_address(host, ec);
    return !ec;
}

}  // namespace

struct WsClient::Impl {
    TlsOptions tls_options;
    asio::io_context io;
    std::optional<ssl::context> ssl_ctx;
    std::optional<Ws> ws;
    beast::flat_buffer buffer;
    bool reading = false;                                    // an async_read is outstanding
    std::optional<std::expected<Message, std::string>> got;  // its result, not yet taken

    bool open() const { return ws.has_value(); }

    void close_socket() {
        if (ws) {
            beast::error_code ignored;
            ws->next_layer().tcp().socket().close(ignored);
        }
    }

    /// Runs the io_context until `done()` or the deadline. False on timeout.
    template <class Pred>
    bool run_until(Pred done, std::chrono::steady_clock::time_point deadline) {
        io.restart();
        while (!done()) {
            if (io.run_one_until(deadline) == 0)
                break;
        }
        return done();
    }

    /// Like run_until; on timeout closes the socket and lets the cancelled operations finish.
    template <class Pred>
    bool run_or_close(Pred done, std::chrono::milliseconds timeout) {
        if (run_until(done, std::chrono::steady_clock::now() + timeout))
            return true;
        close_socket();
        io.restart();
        io.run();
        return false;
    }

    void start_read() {
        if (reading || got)
            return;
        buffer.consume(buffer.size());
        reading = true;
        Ws& s = *ws;
        s.async_read(buffer, [this, &s](beast::error_code ec, std::size_t) {
            reading = false;
            if (ec == websocket::error::closed) {
                const auto reason = s.reason();
                got = std::unexpected(fmt::format("the server closed the connection ({} {})",
                                                  static_cast<int>(reason.code),
                                                  std::string(reason.reason.c_str())));
            } else if (ec) {
                got = std::unexpected(fmt::format("reading failed: {}", ec.message()));
            } else {
                Message msg;
                msg.binary = s.got_binary();
                const auto data = buffer.data();
                msg.data.resize(data.size());
                asio::buffer_copy(asio::buffer(msg.data), data);
                buffer.consume(buffer.size());
                got = std::move(msg);
            }
        });
    }

    std::expected<Message, std::string> take() {
        auto r = std::move(*got);
        got.reset();
        return r;
    }

    /// TCP connect, then (TLS) the TLS handshake, then the WebSocket handshake.
    std::expected<void, std::string> connect(Ws& s, const Url& url,
                                             const tcp::resolver::results_type& endpoints,
                                             std::chrono::milliseconds timeout) {
        beast::error_code ec;
        bool done = false;
        auto is_done = [&] { return done; };
        s.next_layer().tcp().async_connect(endpoints,
                                           [&](beast::error_code e, const tcp::endpoint&) {
                                               ec = e;
                                               done = true;
                                           });
        if (!run_or_close(is_done, timeout)) {
            return std::unexpected(
                fmt::format("connecting to {}:{} timed out", url.host, url.port));
        }
        if (ec) {
            return std::unexpected(
                fmt::format("cannot connect to {}:{}: {}", url.host, url.port, ec.message()));
        }
        s.next_layer().tcp().socket().set_option(tcp::no_delay(true), ec);
        if (url.tls) {
            auto& tls = s.next_layer();
            if (!is_ip_address(url.host))  // SNI takes host names only
                SSL_set_tlsext_host_name(tls.tls_handle(), url.host.c_str());
            if (!tls_options.insecure)
                tls.verify_host_name(url.host);
            done = false;
            tls.async_handshake(ssl::stream_base::client, [&](beast::error_code e) {
                ec = e;
                done = true;
            });
            if (!run_or_close(is_done, timeout)) {
                return std::unexpected(
                    fmt::format("TLS handshake with {}:{} timed out", url.host, url.port));
            }
            if (ec) {
                std::string why = ec.message();
                const long verify = SSL_get_verify_result(tls.tls_handle());
                if (verify != X509_V_OK) {
                    why = fmt::format("the server's certificate is not trusted: {}",
                                      X509_verify_cert_error_string(verify));
                }
                return std::unexpected(
                    fmt::format("TLS handshake with {}:{} failed: {}", url.host, url.port, why));
            }
        }
        done = false;
        s.read_message_max(256u << 20);
        s.async_handshake(url.host + ":" + url.port, url.path, [&](beast::error_code e) {
            ec = e;
            done = true;
        });
        if (!run_or_close(is_done, timeout))
            return std::unexpected("WebSocket handshake timed out");
        if (ec) {
            return std::unexpected(fmt::format("WebSocket handshake with {}:{}{} failed: {}",
                                               url.host, url.port, url.path, ec.message()));
        }
        return {};
    }
};

WsClient::WsClient() : impl_(std::make_unique<Impl>()) {}
WsClient::WsClient(TlsOptions tls) : impl_(std::make_unique<Impl>()) {
    impl_->tls_options = std::move(tls);
}
WsClient::~WsClient() {
    close();
}

std::expected<void, std::string> WsClient::connect(const Url& url,
                                                   std::chrono::milliseconds timeout) {
    auto& m = *impl_;
    close();
    m.ws.reset();
    m.got.reset();
    m.reading = false;
    tcp::resolver resolver(m.io);
    beast::error_code ec;
    auto endpoints = resolver.resolve(url.host, url.port, ec);
    if (ec) {
        return std::unexpected(fmt::format("cannot resolve {}: {}", url.host, ec.message()));
    }
    std::expected<void, std::string> ok;
    if (!url.tls) {
        ok = m.connect(m.ws.emplace(transport::AnyStream::plain(m.io.get_executor())), url,
                       endpoints, timeout);
    } else {
        m.ssl_ctx.emplace(ssl::context::tls_client);
        SSL_CTX_set_min_proto_version(m.ssl_ctx->native_handle(), TLS1_2_VERSION);
        if (m.tls_options.insecure) {
            m.ssl_ctx->set_verify_mode(ssl::verify_none);
        } else {
            m.ssl_ctx->set_verify_mode(ssl::verify_peer);
            if (!m.tls_options.ca_file.empty()) {
                if (FILE* f = std::fopen(m.tls_options.ca_file.c_str(), "rb"); !f) {
                    return std::unexpected(fmt::format("cannot read CA certificates from {}: {}",
                                                       m.tls_options.ca_file,
                                                       std::strerror(errno)));
                } else {
                    std::fclose(f);
                }
                m.ssl_ctx->load_verify_file(m.tls_options.ca_file, ec);
                if (ec) {
                    return std::unexpected(fmt::format(
                        "cannot read CA certificates from {}: it holds no PEM certificate ({})",
                        m.tls_options.ca_file, ec.message()));
                }
            } else {
                m.ssl_ctx->set_default_verify_paths(ec);
                if (ec) {
                    return std::unexpected(
                        fmt::format("cannot load the system's CA certificates: {}", ec.message()));
                }
            }
        }
        ok = m.connect(m.ws.emplace(transport::AnyStream::tls(m.io.get_executor(), *m.ssl_ctx)),
                       url, endpoints, timeout);
    }
    if (!ok)
        m.ws.reset();
    return ok;
}

std::expected<void, std::string> WsClient::write(bool text, const void* data, std::size_t size,
                                                 std::chrono::milliseconds timeout) {
    auto& m = *impl_;
    if (!m.open())
        return std::unexpected("not connected");
    beast::error_code ec;
    bool done = false;
    m.ws->text(text);
    m.ws->async_write(asio::buffer(data, size), [&](beast::error_code e, std::size_t) {
        ec = e;
        done = true;
    });
    if (!m.run_or_close([&] { return done; }, timeout))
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
    if (!m.open() && !m.got)
        return std::unexpected("not connected");
    m.start_read();
    if (!m.run_or_close([&] { return m.got.has_value(); }, timeout)) {
        m.got.reset();
        return std::unexpected("timed out waiting for the server");
    }
    return m.take();
}

std::expected<std::optional<Message>, std::string> WsClient::poll(std::chrono::milliseconds wait) {
    auto& m = *impl_;
    if (!m.open() && !m.got)
        return std::unexpected("not connected");
    m.start_read();
    if (!m.run_until([&] { return m.got.has_value(); }, std::chrono::steady_clock::now() + wait))
        return std::optional<Message>{};
    auto r = m.take();
    if (!r)
        return std::unexpected(r.error());
    return std::optional<Message>(std::move(*r));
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

bool WsClient::tls() const {
    return impl_->ws && impl_->ws->next_layer().is_tls();
}

void WsClient::close() {
    auto& m = *impl_;
    if (!m.ws || !m.ws->next_layer().tcp().socket().is_open())
        return;
    bool done = false;
    m.ws->async_close(websocket::close_code::normal, [&](beast::error_code) { done = true; });
    // A pending read finishes with the close; wait for both (or give up after a second).
    m.run_or_close([&] { return done && !m.reading; }, std::chrono::milliseconds(1000));
    m.got.reset();
    m.ws.reset();
}

}  // namespace tc::client
