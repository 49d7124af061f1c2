#pragma once
// The plain HTTP side of the port, before (or instead of) the WebSocket: which answer a request
// gets (/healthz, /metrics with its bearer token, 404 and 426 with a hint), or that it is the
// WebSocket upgrade. No I/O: the connection reads the request and writes the answer, so the
// routing and the checks are tested on their own (tests/net/http_front_test.cpp).

#include <functional>
#include <memory>
#include <optional>
#include <string>

#include <boost/beast/http/status.hpp>
#include <boost/beast/http/string_body.hpp>

namespace tc {

class TokenStore;
struct ServerMetrics;

struct HttpFront {
    std::string server_name;
    /// Null: no tokens (an open server): /metrics is answered to anyone.
    std::shared_ptr<const TokenStore> tokens;
    /// Null: metrics are off (/metrics answers 404).
    std::shared_ptr<ServerMetrics> metrics;
    /// The body of /healthz (JSON), made when asked.
    std::function<std::string()> health;
    /// Brings the gauges up to date before /metrics is rendered (may be empty).
    std::function<void()> refresh_gauges;
};

struct HttpAnswer {
    boost::beast::http::status status = boost::beast::http::status::ok;
    std::string content_type;
    std::string body;
};

/// The answer to `req`; nullopt when it is a WebSocket upgrade of the protocol's path (the
/// connection then upgrades, within its own limits).
std::optional<HttpAnswer> answer_plain(
    const HttpFront& front,
    const boost::beast::http::request<boost::beast::http::string_body>& req);

/// The response to send for `answer`: the server's name, no keep-alive, and for 401 the
/// WWW-Authenticate header.
boost::beast::http::response<boost::beast::http::string_body> make_response(const HttpFront& front,
                                                                            HttpAnswer answer);

}  // namespace tc
