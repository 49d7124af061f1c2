// The plain HTTP side of the port (server/net/http_front.hpp), request by request: /healthz,
// /metrics and its bearer token, the hints for other paths, and the WebSocket upgrade that is
// left to the connection. Over a real socket: server_protocol_test.cpp (healthz, metrics, 404).
#include <gtest/gtest.h>

#include <nlohmann/json.hpp>
#include <string>

#include <boost/beast/http/field.hpp>

#include "net/auth.hpp"
#include "net/http_front.hpp"
#include "net/metrics.hpp"

namespace tc {
namespace {

namespace http = boost::beast::http;
using nlohmann::json;

const std::string kAdminToken = "admin-token-0123456789";
const std::string kViewerToken = "viewer-token-0123456789";

http::request<http::string_body> get(const std::string& target,
                                     const std::string& authorization = {}) {
    http::request<http::string_body> req(http::verb::get, target, 11);
    req.set(http::field::host, "127.0.0.1");
    if (!authorization.empty())
        req.set(http::field::authorization, authorization);
    return req;
}

http::request<http::string_body> upgrade(const std::string& target) {
    auto req = get(target);
    req.set(http::field::connection, "Upgrade");
    req.set(http::field::upgrade, "websocket");
    req.set(http::field::sec_websocket_key, "dGhlIHNhbXBsZSBub25jZQ==");
    req.set(http::field::sec_websocket_version, "13");
    return req;
}

HttpFront open_front() {
    HttpFront f;
    f.server_name = "tensorcast-server/test";
    f.metrics = std::make_shared<ServerMetrics>();
    f.health = [] { return std::string(R"({"status":"ok"})"); };
    return f;
}

HttpFront front_with_tokens() {
    HttpFront f = open_front();
    json list = json::array({json{{"name", "ops"}, {"role", "admin"}, {"token", kAdminToken}},
                             json{{"name", "ann"}, {"role", "viewer"}, {"token", kViewerToken}}});
    auto tokens = TokenStore::from_json({{"tokens", list}});
    EXPECT_TRUE(tokens) << tokens.error();
    if (tokens)
        f.tokens = std::make_shared<const TokenStore>(std::move(*tokens));
    return f;
}

TEST(HttpFront, HealthzIsAnsweredWithItsJsonWhateverTheQuery) {
    const HttpFront f = open_front();
    for (const char* target : {"/healthz", "/healthz?probe=1"}) {
        auto a = answer_plain(f, get(target));
        ASSERT_TRUE(a) << target;
        EXPECT_EQ(a->status, http::status::ok);
        EXPECT_EQ(a->content_type, "application/json");
        EXPECT_EQ(a->body, R"({"status":"ok"})");
    }
}

TEST(HttpFront, TheWebSocketPathUpgradesAndOnlyThere) {
    const HttpFront f = open_front();
    EXPECT_FALSE(answer_plain(f, upgrade("/v1"))) << "left to the connection";
    EXPECT_FALSE(answer_plain(f, upgrade("/v1?x=y")));
    auto plain = answer_plain(f, get("/v1"));
    ASSERT_TRUE(plain);
    EXPECT_EQ(plain->status, http::status::upgrade_required);
    EXPECT_NE(plain->body.find("WebSocket at /v1"), std::string::npos) << plain->body;
    for (const char* target : {"/", "/v2", "/v1/", "/healthz/x", "/../v1"}) {
        auto a = answer_plain(f, upgrade(target));
        ASSERT_TRUE(a) << target;
        EXPECT_EQ(a->status, http::status::not_found) << target;
        EXPECT_NE(a->body.find("/healthz and /metrics"), std::string::npos) << a->body;
    }
    // An upgrade request for /healthz is not a health check, and not the protocol either.
    auto a = answer_plain(f, upgrade("/healthz"));
    ASSERT_TRUE(a);
    EXPECT_EQ(a->status, http::status::not_found);
}

TEST(HttpFront, MetricsAreOffWithoutCountersAndOpenOnAServerWithoutTokens) {
    HttpFront off = open_front();
    off.metrics = nullptr;
    auto a = answer_plain(off, get("/metrics"));
    ASSERT_TRUE(a);
    EXPECT_EQ(a->status, http::status::not_found);

    HttpFront on = open_front();
    int refreshed = 0;
    on.refresh_gauges = [&] { ++refreshed; };
    on.metrics->connections.set(3);
    auto m = answer_plain(on, get("/metrics"));
    ASSERT_TRUE(m);
    EXPECT_EQ(m->status, http::status::ok);
    EXPECT_EQ(m->content_type, "text/plain; version=0.0.4; charset=utf-8");
    EXPECT_NE(m->body.find("tensorcast_connections 3"), std::string::npos) << m->body;
    EXPECT_EQ(refreshed, 1) << "the gauges are brought up to date before rendering";
}

TEST(HttpFront, WithTokensMetricsNeedAnAdminBearerToken) {
    const HttpFront f = front_with_tokens();
    ASSERT_TRUE(f.tokens);
    struct Case {
        std::string authorization;
        http::status status;
    };
    const Case cases[] = {
        {"", http::status::unauthorized},
        {"Bearer ", http::status::unauthorized},
        {"Bearer not-a-token-of-this-server", http::status::unauthorized},
        {"Basic " + kAdminToken, http::status::unauthorized},
        {"Bearer " + kViewerToken + "x", http::status::unauthorized},
        {"bearer " + kAdminToken, http::status::ok},  // the scheme is case-insensitive
        {"Bearer " + kViewerToken, http::status::forbidden},
        {"Bearer " + kAdminToken, http::status::ok},
    };
    for (const auto& c : cases) {
        auto a = answer_plain(f, get("/metrics", c.authorization));
        ASSERT_TRUE(a) << c.authorization;
        EXPECT_EQ(a->status, c.status) << "Authorization: " << c.authorization;
        if (c.status == http::status::forbidden) {
            EXPECT_NE(a->body.find("ann is a viewer"), std::string::npos) << a->body;
        }
        if (c.status == http::status::unauthorized) {
            EXPECT_NE(a->body.find("Bearer <admin token>"), std::string::npos) << a->body;
            EXPECT_EQ(a->body.find(kAdminToken), std::string::npos) << "no token is echoed";
        }
    }
    // Health checks need no token.
    auto h = answer_plain(f, get("/healthz"));
    ASSERT_TRUE(h);
    EXPECT_EQ(h->status, http::status::ok);
}

TEST(HttpFront, TheResponseNamesTheServerClosesAndAsksForBearerOn401) {
    const HttpFront f = open_front();
    auto res = make_response(f, {http::status::unauthorized, "text/plain", "no\n"});
    EXPECT_EQ(res.result(), http::status::unauthorized);
    EXPECT_EQ(res[http::field::server], "tensorcast-server/test");
    EXPECT_EQ(res[http::field::content_type], "text/plain");
    EXPECT_EQ(res[http::field::www_authenticate], "Bearer");
    EXPECT_EQ(res[http::field::content_length], "3");
    EXPECT_FALSE(res.keep_alive());
    auto ok = make_response(f, {http::status::ok, "application/json", "{}"});
    EXPECT_EQ(ok[http::field::www_authenticate], "");
}

}  // namespace
}  // namespace tc
