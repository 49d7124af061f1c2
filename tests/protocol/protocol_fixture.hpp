#pragma once
// The harness of the protocol tests: servers on loopback over one io_context, one store of the
// small phantom and one render service with the CPU reference backend (no GL; runs under the
// sanitizers), real WebSocket clients, and helpers to read frames and replies.

#include <gtest/gtest.h>

#include <cmath>
#include <thread>

#include <boost/asio/connect.hpp>
#include <boost/asio/executor_work_guard.hpp>
#include <boost/asio/io_context.hpp>
#include <boost/asio/ip/tcp.hpp>
#include <boost/beast/core.hpp>
#include <boost/beast/http.hpp>

#include "net/metrics.hpp"
#include "net/server.hpp"
#include "render/render_service.hpp"
#include "small_phantom.hpp"
#include "tensorcast/protocol/frame.hpp"
#include "ws_client.hpp"

namespace tc {

using nlohmann::json;
using namespace std::chrono_literals;

inline constexpr const char* kViewerToken = "viewer-token-0123456789";
inline constexpr const char* kAdminToken = "admin-token-0123456789ab";

/// One server with its own configuration, on the suite's io_context, store and render service.
/// (The io_context outlives the render service's threads: a frame callback may still hold a
/// connection when a test ends.)
struct TestServer {
    TestServer(boost::asio::io_context& io, RenderService& service, DatasetStore& store,
               ServerConfig config)
        : server(io, std::move(config)) {
        auto p = server.listen("127.0.0.1", 0);
        EXPECT_TRUE(p) << p.error();
        port = p ? *p : 0;
        server.start(service, store);
    }
    ~TestServer() { server.stop(); }
    WsServer server;
    std::uint16_t port = 0;
};

class LoopbackProtocol : public ::testing::Test {
  protected:
    static void SetUpTestSuite() {
        store_ = new DatasetStore({small_phantom()});
        auto svc = RenderService::start(
            [] {
                return std::expected<std::unique_ptr<RenderBackend>, std::string>(
                    make_cpu_reference_backend());
            },
            *store_, 2);
        ASSERT_TRUE(svc) << svc.error();
        service_ = svc->release();
        io_ = new boost::asio::io_context;
        work_ = new Work(boost::asio::make_work_guard(*io_));
        for (int i = 0; i < 2; ++i)
            threads_.emplace_back([] { io_->run(); });
    }
    static void TearDownTestSuite() {
        store_->stop();
        service_->stop();  // no callback runs after this
        delete work_;
        io_->stop();
        threads_.clear();
        delete io_;  // destroys what connections remain, while their io_context exists
        delete service_;
        delete store_;
    }
    void TearDown() override {
        clients_.clear();
        servers_.clear();
    }

    static ServerConfig base_config() {
        ServerConfig c;
        c.settle = 120ms;
        c.metrics = std::make_shared<ServerMetrics>();
        return c;
    }
    TestServer& server(ServerConfig config = base_config()) {
        servers_.push_back(
            std::make_unique<TestServer>(*io_, *service_, *store_, std::move(config)));
        return *servers_.back();
    }
    client::WsClient& connect(TestServer& s) {
        auto c = std::make_unique<client::WsClient>();
        auto ok = c->connect({"127.0.0.1", std::to_string(s.port), "/v1"}, 5s);
        EXPECT_TRUE(ok) << ok.error();
        clients_.push_back(std::move(c));
        return *clients_.back();
    }
    static void send(client::WsClient& c, const json& j) {
        auto sent = c.send_json(j, 5s);
        ASSERT_TRUE(sent) << sent.error();
    }
    static json roundtrip(client::WsClient& c, const json& j) {
        send(c, j);
        auto reply = c.read_json(20s);
        EXPECT_TRUE(reply) << reply.error();
        return reply ? *reply : json();
    }
    /// hello + load small + a 40x40 viewport at seq 1, then a pause past the settle time, so
    /// the state is still.
    static void start(client::WsClient& c, json hello = {{"type", "hello"}, {"protocol", 1}}) {
        ASSERT_EQ(roundtrip(c, hello)["type"], "welcome");
        ASSERT_EQ(roundtrip(c, {{"type", "load"}, {"dataset", "small"}})["type"], "loaded");
        send(c, {{"type", "update"},
                 {"seq", 1},
                 {"scene", {{"viewport", {{"width", 40}, {"height", 40}}}}}});
        std::this_thread::sleep_for(200ms);
    }
    struct Frame {
        protocol::FrameHeader header;
        std::vector<std::uint8_t> payload;
    };
    /// The next binary frame; JSON messages before it go to `texts`.
    static std::optional<Frame> next_frame(client::WsClient& c, std::chrono::milliseconds timeout,
                                           std::vector<json>* texts = nullptr) {
        const auto deadline = std::chrono::steady_clock::now() + timeout;
        while (std::chrono::steady_clock::now() < deadline) {
            auto left = std::chrono::duration_cast<std::chrono::milliseconds>(
                deadline - std::chrono::steady_clock::now());
            auto m = c.read(std::max(left, 1ms));
            if (!m)
                return std::nullopt;
            if (!m->binary) {
                if (texts)
                    texts->push_back(json::parse(m->text()));
                continue;
            }
            auto f = protocol::decode_frame(m->data);
            EXPECT_TRUE(f) << f.error();
            if (!f)
                return std::nullopt;
            return Frame{f->header,
                         std::vector<std::uint8_t>(f->payload.begin(), f->payload.end())};
        }
        return std::nullopt;
    }
    /// The frames the server has sent so far: asks for a known error reply (an ack of a frame
    /// never sent) and collects the frames that arrive before it. (A read that times out
    /// would end the client's connection, so "nothing came" is tested this way.)
    static std::vector<Frame> frames_before_reply(client::WsClient& c) {
        send(c, {{"type", "ack"}, {"frame", 1000000}});
        std::vector<Frame> frames;
        for (;;) {
            auto m = c.read(20s);
            EXPECT_TRUE(m) << m.error();
            if (!m)
                return frames;
            if (m->binary) {
                auto f = protocol::decode_frame(m->data);
                EXPECT_TRUE(f);
                if (f)
                    frames.push_back({f->header, {}});
                continue;
            }
            const json j = json::parse(m->text());
            if (j.value("field", "") == "frame")
                return frames;
        }
    }
    static json camera_at(double angle) {
        return {{"eye", {300.0 * std::sin(angle), -300.0 * std::cos(angle), 40.0}},
                {"target", {0, 0, 0}},
                {"up", {0, 0, 1}}};
    }

    /// A well-behaved client on the same server still gets a correct 40x40 frame.
    void another_client_renders(TestServer& s, json hello = {{"type", "hello"}, {"protocol", 1}}) {
        auto& c = connect(s);
        start(c, std::move(hello));
        send(c, {{"type", "render"}, {"seq", 2}});
        auto f = next_frame(c, 60s);
        ASSERT_TRUE(f) << "another client got no frame";
        EXPECT_EQ(f->header.width, 40u);
        EXPECT_EQ(f->header.height, 40u);
    }
    /// The server holds nothing more for the connections a test made (waits up to 10 s).
    static void connections_return_to(TestServer& s, std::size_t n) {
        for (int i = 0; i < 400 && s.server.connections() > n; ++i)
            std::this_thread::sleep_for(25ms);
        EXPECT_EQ(s.server.connections(), n);
    }

    /// A plain HTTP GET to the server's port: {status, body}.
    static std::pair<int, std::string> http_get(std::uint16_t port, const std::string& target,
                                                const std::string& bearer = {}) {
        namespace beast = boost::beast;
        namespace http = beast::http;
        boost::asio::io_context io;
        beast::tcp_stream stream(io);
        stream.connect(
            boost::asio::ip::tcp::endpoint(boost::asio::ip::make_address("127.0.0.1"), port));
        http::request<http::empty_body> req(http::verb::get, target, 11);
        req.set(http::field::host, "127.0.0.1");
        if (!bearer.empty())
            req.set(http::field::authorization, "Bearer " + bearer);
        http::write(stream, req);
        beast::flat_buffer buffer;
        http::response<http::string_body> res;
        beast::error_code ec;
        http::read(stream, buffer, res, ec);
        EXPECT_FALSE(ec) << ec.message();
        return {static_cast<int>(res.result_int()), res.body()};
    }

    using Work = boost::asio::executor_work_guard<boost::asio::io_context::executor_type>;
    static inline DatasetStore* store_ = nullptr;
    static inline RenderService* service_ = nullptr;
    static inline boost::asio::io_context* io_ = nullptr;
    static inline Work* work_ = nullptr;
    static inline std::vector<std::jthread> threads_;
    std::vector<std::unique_ptr<TestServer>> servers_;
    std::vector<std::unique_ptr<client::WsClient>> clients_;
};

}  // namespace tc
