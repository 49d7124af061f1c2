#include "net/http_front.hpp"

#include <fmt/format.h>
#include <algorithm>
#include <string_view>

#include <boost/beast/core/string.hpp>
#include <boost/beast/http/field.hpp>
#include <boost/beast/websocket/rfc6455.hpp>

#include "net/auth.hpp"
#include "net/metrics.hpp"
#include "tensorcast/protocol/messages.hpp"

namespace tc {

namespace http = boost::beast::http;
namespace websocket = boost::beast::websocket;

namespace {

HttpAnswer text(http::status status, std::string body) {
    return {status, "text/plain", std::move(body)};
}

HttpAnswer metrics_answer(const HttpFront& front, const http::request<http::string_body>& req) {
    if (!front.metrics)
        return text(http::status::not_found, "metrics are off\n");
    if (front.tokens) {
        // Scrapers send "Authorization: Bearer <token>"; only an admin token may read.
        const auto field = req[http::field::authorization];
        const std::string_view auth(field.data(), field.size());
        constexpr std::string_view bearer = "Bearer ";
        std::optional<Identity> who;
        // The scheme is case-insensitive (RFC 9110, 11.1).
        const auto scheme = auth.substr(0, std::min(auth.size(), bearer.size()));
        if (auth.size() > bearer.size() &&
            boost::beast::iequals(boost::beast::string_view(scheme.data(), scheme.size()),
                                  boost::beast::string_view(bearer.data(), bearer.size())))
            who = front.tokens->authenticate(auth.substr(bearer.size()));
        if (!who) {
            return text(http::status::unauthorized,
                        "GET /metrics needs \"Authorization: Bearer <admin token>\"\n");
        }
        if (!role_allows(who->role, Role::admin)) {
            return text(http::status::forbidden,
                        fmt::format("{} is a {}; GET /metrics needs an admin token\n", who->name,
                                    to_string(who->role)));
        }
    }
    if (front.refresh_gauges)
        front.refresh_gauges();
    return {http::status::ok, "text/plain; version=0.0.4; charset=utf-8", front.metrics->render()};
}

}  // namespace

std::optional<HttpAnswer> answer_plain(const HttpFront& front,
                                       const http::request<http::string_body>& req) {
    std::string_view target(req.target().data(), req.target().size());
    if (auto q = target.find('?'); q != std::string_view::npos)
        target = target.substr(0, q);
    const bool upgrade = websocket::is_upgrade(req);
    if (target == "/healthz" && !upgrade)
        return HttpAnswer{http::status::ok, "application/json", front.health ? front.health() : ""};
    if (target == "/metrics" && !upgrade)
        return metrics_answer(front, req);
    if (target != protocol::kWebSocketPath) {
        return text(http::status::not_found,
                    fmt::format("tensorcast speaks WebSocket at {}, and serves /healthz and "
                                "/metrics\n",
                                protocol::kWebSocketPath));
    }
    if (!upgrade) {
        return text(http::status::upgrade_required,
                    fmt::format("tensorcast speaks WebSocket at {}\n", protocol::kWebSocketPath));
    }
    return std::nullopt;
}

http::response<http::string_body> make_response(const HttpFront& front, HttpAnswer answer) {
    http::response<http::string_body> res(answer.status, 11);
    res.set(http::field::server, front.server_name);
    res.set(http::field::content_type, answer.content_type);
    if (answer.status == http::status::unauthorized)
        res.set(http::field::www_authenticate, "Bearer");
    res.body() = std::move(answer.body);
    res.prepare_payload();
    res.keep_alive(false);
    return res;
}

}  // namespace tc
