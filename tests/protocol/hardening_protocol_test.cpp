// Hardening: clients that do not read, floods whose replies pile up, sockets closed or
// half-closed mid-frame, a stream whose reader stops. Each test checks that the server closes
// only the bad connection (and through the path it is meant to: `not_reading`), that another
// client still renders, and that the connection count goes back to where it was. The tests run
// under AddressSanitizer in deploy/test.sh, where a write that outlives its buffer (the crash of
// issue 15: Session::on_write after hard_close) is reported, not only when it happens to crash.
#include <gtest/gtest.h>

#include <boost/asio/connect.hpp>
#include <boost/asio/io_context.hpp>
#include <boost/asio/ip/tcp.hpp>
#include <boost/beast/core.hpp>
#include <boost/beast/websocket.hpp>

#include "protocol_fixture.hpp"

namespace tc {
namespace {

namespace asio = boost::asio;
namespace beast = boost::beast;
namespace websocket = beast::websocket;
using tcp = asio::ip::tcp;

/// A WebSocket client that reads only when told to. Every operation has a timeout. Its receive
/// buffer is the kernel's default unless given: a tiny one (a few KiB, once used here to make
/// the replies pile up sooner) stalls a loopback connection for seconds, since Linux drops
/// the 64 KiB loopback segments that cannot fit and both ends back off into retransmission
/// timeouts (seen under load: cwnd 1, RTO 3.6 s), so that a flood never reaches the server.
class RawClient {
  public:
    explicit RawClient(std::uint16_t port, std::optional<int> receive_buffer = std::nullopt) {
        auto& s = ws_.next_layer();
        s.open(tcp::v4());
        if (receive_buffer)
            s.set_option(asio::socket_base::receive_buffer_size(*receive_buffer));
        s.connect(tcp::endpoint(asio::ip::make_address("127.0.0.1"), port));
        ws_.handshake("127.0.0.1", "/v1");
        ws_.text(true);
    }
    beast::error_code send(const std::string& text, std::chrono::milliseconds timeout = 5s) {
        return run(timeout, [&](auto handler) { ws_.async_write(asio::buffer(text), handler); });
    }
    beast::error_code send(const json& j, std::chrono::milliseconds timeout = 5s) {
        return send(j.dump(), timeout);
    }
    /// The next message (text or binary); an error when it closed, failed or timed out.
    std::expected<std::pair<bool, std::string>, beast::error_code> read(
        std::chrono::milliseconds timeout = 20s) {
        buffer_.clear();
        auto ec = run(timeout, [&](auto handler) { ws_.async_read(buffer_, handler); });
        if (ec)
            return std::unexpected(ec);
        return std::pair{ws_.got_text(), beast::buffers_to_string(buffer_.data())};
    }
    json read_json(std::chrono::milliseconds timeout = 20s) {
        for (;;) {
            auto m = read(timeout);
            EXPECT_TRUE(m) << m.error().message();
            if (!m)
                return json();
            if (m->first)
                return json::parse(m->second);
        }
    }
    /// Reads what is queued until the server closes the connection: returns the close code
    /// (0 when it was cut without a close frame) or nullopt when it was still open after
    /// `timeout`.
    std::optional<int> drain_until_closed(std::chrono::milliseconds timeout = 20s) {
        const auto deadline = std::chrono::steady_clock::now() + timeout;
        while (std::chrono::steady_clock::now() < deadline) {
            auto m = read(std::chrono::duration_cast<std::chrono::milliseconds>(
                deadline - std::chrono::steady_clock::now()));
            if (!m) {
                if (m.error() == asio::error::timed_out)
                    return std::nullopt;
                return m.error() == websocket::error::closed ? ws_.reason().code : 0;
            }
        }
        return std::nullopt;
    }
    tcp::socket& socket() { return ws_.next_layer(); }

  private:
    template <class Start>
    beast::error_code run(std::chrono::milliseconds timeout, Start start) {
        beast::error_code result = asio::error::timed_out;
        bool done = false;
        start([&](beast::error_code ec, std::size_t) {
            result = ec;
            done = true;
        });
        io_.restart();
        io_.run_for(timeout);
        if (!done) {
            beast::error_code ignored;
            ws_.next_layer().cancel(ignored);
            io_.restart();
            io_.run();
            return asio::error::timed_out;
        }
        return result;
    }
    asio::io_context io_;
    websocket::stream<tcp::socket> ws_{io_};
    beast::flat_buffer buffer_;
};

class Hardening : public LoopbackProtocol {
  protected:
    /// The default limits, but a rate limit that lets every flooded message through: each gets
    /// its reply, so the replies pile up as fast as the client sends.
    static ServerConfig flood_config() {
        ServerConfig c = base_config();
        c.rate_per_s = 1e6;
        c.rate_burst = 1e6;
        c.rejoin_grace = 0ms;  // a cut participant's place is not kept: its session can end
        c.stall_timeout = 2s;  // unacknowledged stream frames: not_reading after 2 s
        return c;
    }
    /// The number on the metrics line `name{label}` (0 when there is none).
    static double metric(std::uint16_t port, const std::string& line_start) {
        const auto [status, body] = http_get(port, "/metrics");
        EXPECT_EQ(status, 200);
        for (std::size_t at = body.find(line_start); at != std::string::npos;
             at = body.find(line_start, at + 1)) {
            if (at != 0 && body[at - 1] != '\n')
                continue;
            return std::stod(body.substr(at + line_start.size()));
        }
        return 0.0;
    }
    static double not_reading_closes(std::uint16_t port) {
        return metric(port, "tensorcast_errors_total{code=\"not_reading\"} ");
    }
    /// The metrics lines of the errors sent that are not zero (what a failed expectation shows).
    static std::string errors_sent(std::uint16_t port) {
        const auto [status, body] = http_get(port, "/metrics");
        std::string out;
        for (std::size_t at = 0; at < body.size();) {
            const std::size_t end = std::min(body.find('\n', at), body.size());
            const std::string line = body.substr(at, end - at);
            if (line.starts_with("tensorcast_errors_total{") && !line.ends_with(" 0"))
                out += line + "\n";
            at = end + 1;
        }
        return out.empty() ? "no errors sent\n" : out;
    }
    /// Sends `message(i)` without reading until the server cuts the connection or `max`
    /// messages have gone; returns how many were sent. A send that waits 5 s means that the
    /// server stopped reading without closing the connection: a failure.
    template <class Message>
    static int flood(RawClient& c, int max, Message message) {
        int i = 0;
        for (; i < max; ++i) {
            const auto ec = c.send(message(i), 5s);
            if (ec) {
                EXPECT_NE(ec, asio::error::timed_out)
                    << "message " << i << " waited 5 s: the server neither read nor cut";
                break;
            }
        }
        return i;
    }
};

TEST_F(Hardening, AnUpdateFloodWithoutReadingClosesOnlyThatClient) {
    // Issue 15's sequence: hello, then 2,000+ updates (each answered with an error: the first is
    // stale_seq, the rest bad_field, a camera without an eye) without reading a reply.
    auto& s = server(flood_config());
    const std::size_t before = s.server.connections();
    int sent = 0;
    {
        RawClient c(s.port);
        ASSERT_FALSE(c.send(json{{"type", "hello"}, {"protocol", 1}}));
        // Until the server cuts it: first the kernel's socket buffers take the replies (a few
        // MiB on loopback), then they pile up in the server's queue (over 64 for a second, or
        // over 1 MiB: cut).
        sent = flood(c, 400000, [](int i) {
            return json{{"type", "update"}, {"seq", i}, {"scene", {{"camera", {{"fov_deg", 30}}}}}};
        });
        EXPECT_GE(sent, 64);
        EXPECT_LT(sent, 400000) << "the server never cut the client that does not read";
        // The server cut it (a close frame would wait behind the unread queue).
        EXPECT_EQ(c.drain_until_closed(), 0);
    }
    EXPECT_GE(not_reading_closes(s.port), 1.0)
        << "the flood did not reach the queue's limit; sent " << sent << ", errors:\n"
        << errors_sent(s.port);
    another_client_renders(s);
    clients_.clear();
    connections_return_to(s, before);
}

TEST_F(Hardening, RenderAckPointerAndAnnotateFloodsWithoutReading) {
    auto& s = server(flood_config());
    const std::size_t before = s.server.connections();
    double closes = not_reading_closes(s.port);
    const auto hello_and_load = [](RawClient& c) {
        ASSERT_FALSE(c.send(json{{"type", "hello"}, {"protocol", 1}}));
        EXPECT_EQ(c.read_json()["type"], "welcome");
        ASSERT_FALSE(c.send(json{{"type", "load"}, {"dataset", "small"}}));
        EXPECT_EQ(c.read_json()["type"], "loaded");
        ASSERT_FALSE(c.send(json{{"type", "update"},
                                 {"seq", 1},
                                 {"scene", {{"viewport", {{"width", 96}, {"height", 96}}}}}}));
    };
    {
        // 600 renders: four in flight, the rest answered `busy`; the frames are not read.
        RawClient c(s.port);
        hello_and_load(c);
        flood(c, 400000, [](int i) { return json{{"type", "render"}, {"seq", i}}; });
        EXPECT_EQ(c.drain_until_closed(), 0);
        EXPECT_GT(not_reading_closes(s.port), closes) << "render flood";
        closes = not_reading_closes(s.port);
    }
    {
        // Acks of a frame never sent: each gets bad_field.
        RawClient c(s.port);
        hello_and_load(c);
        flood(c, 400000, [](int) { return json{{"type", "ack"}, {"frame", 1000000}}; });
        EXPECT_EQ(c.drain_until_closed(), 0);
        EXPECT_GT(not_reading_closes(s.port), closes) << "ack flood";
        closes = not_reading_closes(s.port);
    }
    for (const char* kind : {"pointer", "annotate"}) {
        // In a review session: a second participant joins and stops reading too. Annotations
        // are echoed to their author and sent to everyone; pointers only to the others.
        RawClient c(s.port);
        hello_and_load(c);
        ASSERT_FALSE(c.send(json{{"type", "session_create"}, {"dataset", "small"}, {"seq", 2}}));
        json created = json::object();
        while (created.value("type", "") != "session")
            created = c.read_json();
        RawClient other(s.port);
        ASSERT_FALSE(other.send(json{{"type", "hello"}, {"protocol", 1}}));
        ASSERT_FALSE(other.send(
            json{{"type", "session_join"}, {"id", created["id"]}, {"tier", "full"}, {"seq", 1}}));
        json joined = json::object();
        while (joined.value("type", "") != "session")
            joined = other.read_json();
        flood(c, 400000, [&](int i) {
            if (std::string_view(kind) == "pointer")
                return json{{"type", "pointer"}, {"screen", {0.5, 0.25}}, {"label", "here"}};
            return json{{"type", "annotate"},
                        {"world", {1.0 * (i % 7), -2, 3}},
                        {"label", "a label long enough to fill buffers quickly"},
                        {"seq", i + 3}};
        });
        // Both are closed: cut when replies piled up, or with not_reading (4009) once their
        // stream frames waited too long for an ack.
        for (RawClient* r : {&c, &other}) {
            const auto code = r->drain_until_closed();
            ASSERT_TRUE(code.has_value()) << kind << ": a non-reading participant stayed open";
            EXPECT_TRUE(*code == 0 || *code == 4009) << kind << " " << *code;
        }
        EXPECT_GE(not_reading_closes(s.port), closes + 2) << kind << " flood";
        closes = not_reading_closes(s.port);
    }
    another_client_renders(s);
    clients_.clear();
    connections_return_to(s, before);
    for (int i = 0; i < 100 && s.server.review_sessions() > 0; ++i)
        std::this_thread::sleep_for(50ms);
    EXPECT_EQ(s.server.review_sessions(), 0u) << "a session of a cut connection was left open";
}

TEST_F(Hardening, SocketsClosedOrResetMidFrameAndHalfClosed) {
    auto& s = server(flood_config());
    const std::size_t before = s.server.connections();
    for (int round = 0; round < 12; ++round) {
        RawClient c(s.port, 2048);
        ASSERT_FALSE(c.send(json{{"type", "hello"}, {"protocol", 1}}));
        ASSERT_FALSE(c.send(json{{"type", "load"}, {"dataset", "small"}}));
        ASSERT_FALSE(c.send(json{{"type", "update"},
                                 {"seq", 1},
                                 {"scene", {{"viewport", {{"width", 200}, {"height", 150}}}}}}));
        ASSERT_FALSE(c.send(json{{"type", "stream"}, {"enabled", true}, {"lossless", true}}));
        for (int i = 0; i < 4; ++i)
            ASSERT_FALSE(c.send(json{{"type", "render"}, {"seq", 10 + i}}));
        if (round % 3 == 2) {
            // Half-closed: the client says it will send nothing more but could still read.
            c.socket().shutdown(tcp::socket::shutdown_send);
            (void)c.drain_until_closed(10s);
            continue;
        }
        // Read part of what comes (some rounds into the middle of a frame), then go: with a
        // reset (linger 0) or an ordinary close.
        for (int i = 0; i < round % 3; ++i)
            (void)c.read(10s);
        if (round % 2 == 0)
            c.socket().set_option(asio::socket_base::linger(true, 0));
        c.socket().close();
    }
    another_client_renders(s);
    clients_.clear();
    connections_return_to(s, before);
}

TEST_F(Hardening, AStreamAt1024x768WhoseReaderStopsIsClosedNotReading) {
    ServerConfig config = flood_config();
    config.stall_timeout = 1500ms;
    auto& s = server(config);
    const std::size_t before = s.server.connections();
    {
        RawClient c(s.port);
        ASSERT_FALSE(c.send(json{{"type", "hello"}, {"protocol", 1}}));
        EXPECT_EQ(c.read_json()["type"], "welcome");
        ASSERT_FALSE(c.send(json{{"type", "load"}, {"dataset", "small"}}));
        EXPECT_EQ(c.read_json()["type"], "loaded");
        ASSERT_FALSE(c.send(json{{"type", "update"},
                                 {"seq", 1},
                                 {"scene", {{"viewport", {{"width", 1024}, {"height", 768}}}}}}));
        ASSERT_FALSE(c.send(json{{"type", "stream"}, {"enabled", true}}));
        // The client reads the first frame, then stops reading (and acking) but keeps moving
        // the camera for a while.
        for (;;) {
            auto m = c.read(60s);
            ASSERT_TRUE(m) << m.error().message();
            if (!m->first)
                break;
        }
        bool cut = false;
        const auto until = std::chrono::steady_clock::now() + 6s;
        for (int i = 2; std::chrono::steady_clock::now() < until; ++i) {
            if (c.send(json{{"type", "update"}, {"seq", i}, {"scene", {{"camera", camera_at(i)}}}},
                       2s)) {
                cut = true;
                break;
            }
            std::this_thread::sleep_for(20ms);
        }
        // Unacknowledged for the stall timeout: closed with not_reading (4009) behind the
        // frames in flight (at most two), or cut if even those are not read.
        const auto code = c.drain_until_closed(20s);
        ASSERT_TRUE(code.has_value()) << "the stalled stream was not closed";
        EXPECT_TRUE(*code == 4009 || (*code == 0 && cut)) << *code;
    }
    another_client_renders(s);
    clients_.clear();
    connections_return_to(s, before);
}

}  // namespace
}  // namespace tc

namespace tc {
namespace {

/// The CPU reference backend with injected failures: every frame while `fail` is set fails (as
/// a GL error or a lost context makes the GL backend's frame fail), or throws when `throws` is.
class FaultyBackend final : public RenderBackend {
  public:
    FaultyBackend(std::atomic<bool>& fail, std::atomic<bool>& throws)
        : inner_(make_cpu_reference_backend()), fail_(fail), throw_(throws) {}
    BackendInfo info() const override { return inner_->info(); }
    std::expected<std::uint64_t, std::string> prepare(const DatasetLease& d) override {
        return inner_->prepare(d);
    }
    std::expected<Image, std::string> render(const DatasetLease& d, const protocol::Scene& s,
                                             const protocol::Camera& c,
                                             BackendTimings& t) override {
        if (throw_)
            throw std::runtime_error("injected: the backend threw");
        if (fail_)
            return std::unexpected(std::string("injected: GL error after the ray-casting draw"));
        return inner_->render(d, s, c, t);
    }

  private:
    std::unique_ptr<RenderBackend> inner_;
    std::atomic<bool>& fail_;
    std::atomic<bool>& throw_;
};

TEST_F(Hardening, AFailingBackendFailsOnlyThatFrameWithAnErrorToItsRequester) {
    std::atomic<bool> fail{false}, throws{false};
    auto svc = RenderService::start(
        [&] {
            return std::expected<std::unique_ptr<RenderBackend>, std::string>(
                std::make_unique<FaultyBackend>(fail, throws));
        },
        *store_, 1);
    ASSERT_TRUE(svc) << svc.error();
    {
        TestServer s(*io_, **svc, *store_, base_config());
        auto& c = connect(s);
        start(c);
        send(c, {{"type", "render"}, {"seq", 2}});
        ASSERT_TRUE(next_frame(c, 60s));
        for (auto* flag : {&fail, &throws}) {
            *flag = true;
            send(c, {{"type", "render"}, {"seq", 3}});
            const json e = c.read_json(60s).value_or(json());
            EXPECT_EQ(e.value("code", ""), "render_failed") << e.dump();
            EXPECT_EQ(e.value("seq", 0), 3);
            EXPECT_NE(e.value("message", "").find("injected"), std::string::npos) << e.dump();
            // A stream frame fails the same way, and the stream goes on at the next change.
            send(c, {{"type", "stream"}, {"enabled", true}});
            const json se = c.read_json(60s).value_or(json());
            EXPECT_EQ(se.value("code", ""), "render_failed") << se.dump();
            *flag = false;
            send(c, {{"type", "update"},
                     {"seq", flag == &fail ? 10 : 20},
                     {"scene", {{"camera", camera_at(0.3)}}}});
            auto f = next_frame(c, 60s);
            ASSERT_TRUE(f) << "no frame after the backend recovered";
            send(c, {{"type", "stream"}, {"enabled", false}});
            (void)frames_before_reply(c);  // what the stream still sent
            send(c, {{"type", "render"}, {"seq", 4}});
            ASSERT_TRUE(next_frame(c, 60s));
        }
        clients_.clear();
        connections_return_to(s, 0);  // no connection outlives this test's render service
    }
    (*svc)->stop();
}

}  // namespace
}  // namespace tc
