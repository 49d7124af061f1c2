// Protocol v1 over loopback with the CPU reference backend (no GL; runs under the sanitizers):
// the stream and its quality ladder, flow control, newest-state rendering, tokens and roles,
// GET /healthz and /metrics, rate limits, timeouts, graceful shutdown, encodings, and every kind
// of bad input answered by an error while the connection (and every other) goes on.
#include <gtest/gtest.h>

#include <unistd.h>

#include <cmath>
#include <thread>

#include <fmt/format.h>

#include <boost/asio/connect.hpp>
#include <boost/asio/executor_work_guard.hpp>
#include <boost/asio/io_context.hpp>
#include <boost/asio/ip/tcp.hpp>
#include <boost/beast/core.hpp>
#include <boost/beast/http.hpp>

#include "codec/encoder.hpp"
#include "net/auth.hpp"
#include "net/metrics.hpp"
#include "net/server.hpp"
#include "protocol_fixture.hpp"
#include "render/render_service.hpp"
#include "small_phantom.hpp"
#include "tensorcast/protocol/frame.hpp"
#include "ws_client.hpp"

namespace tc {
namespace {

using nlohmann::json;
using namespace std::chrono_literals;
using protocol::Level;

class StreamProtocol : public LoopbackProtocol {};

TEST_F(StreamProtocol, WelcomeNegotiatesCapabilities) {
    auto& s = server();
    auto& c = connect(s);
    const json w = roundtrip(c, {{"type", "hello"}, {"protocol", 1}, {"client", "t"}});
    ASSERT_EQ(w["type"], "welcome");
    EXPECT_EQ(w["user"], "anonymous");  // an open server
    EXPECT_EQ(w["role"], "admin");
    const json& caps = w["capabilities"];
    EXPECT_EQ(caps["encodings"], json::array({"jpeg", "png"}));
    EXPECT_EQ(caps["max_viewport"], json::array({4096, 4096}));
    EXPECT_EQ(caps["limits"]["max_frames_in_flight"], 2);
    EXPECT_EQ(caps["limits"]["max_message_bytes"], 65536);
    EXPECT_EQ(caps["ladder"]["settle_ms"], 120);
    EXPECT_EQ(caps["ladder"]["full_jpeg_quality"], 95);
    for (const char* f : {"stream", "ack", "render", "lossless", "merge_patch"}) {
        EXPECT_NE(std::ranges::find(caps["features"], f), caps["features"].end()) << f;
    }

    // A client that decodes only PNG gets PNG at every level, and no JPEG on request.
    auto& png_only = connect(s);
    start(png_only, {{"type", "hello"}, {"protocol", 1}, {"accept", {"png"}}});
    send(png_only, {{"type", "stream"}, {"enabled", true}});
    auto f = next_frame(png_only, 20s);
    ASSERT_TRUE(f);
    EXPECT_EQ(f->header.encoding, protocol::Encoding::png);
    EXPECT_EQ(f->header.level, Level::full);
    const json e = roundtrip(png_only, {{"type", "render"}, {"encoding", "jpeg"}, {"seq", 5}});
    EXPECT_EQ(e["code"], "bad_field");
    EXPECT_EQ(e["field"], "encoding");
}

TEST_F(StreamProtocol, LadderGoesInteractiveThenFullThenLossless) {
    auto& s = server();
    auto& c = connect(s);
    start(c);
    send(c, {{"type", "stream"}, {"enabled", true}, {"lossless", true}});
    // A still scene: one full frame (JPEG q95 4:4:4), then the same pixels lossless.
    auto full = next_frame(c, 20s);
    ASSERT_TRUE(full);
    EXPECT_EQ(full->header.level, Level::full);
    EXPECT_TRUE(full->header.streamed);
    EXPECT_EQ(full->header.encoding, protocol::Encoding::jpeg);
    EXPECT_FALSE(full->header.subsampled);
    EXPECT_FALSE(full->header.lossless);
    EXPECT_EQ(full->header.state_seq, 1u);
    EXPECT_EQ(full->header.frame_number, 1u);
    send(c, {{"type", "ack"}, {"frame", 1}});
    auto lossless = next_frame(c, 20s);
    ASSERT_TRUE(lossless);
    EXPECT_EQ(lossless->header.level, Level::lossless);
    EXPECT_TRUE(lossless->header.lossless);
    EXPECT_EQ(lossless->header.encoding, protocol::Encoding::png);
    EXPECT_EQ(lossless->header.state_seq, 1u);
    EXPECT_EQ(lossless->header.frame_number, 2u);
    EXPECT_EQ(lossless->header.render_ms, 0.0f);  // encoded again, not rendered again
    send(c, {{"type", "ack"}, {"frame", 2}});

    // The lossless frame is exactly the on-demand PNG of the same state.
    send(c, {{"type", "render"}, {"seq", 50}});
    auto demand = next_frame(c, 20s);
    ASSERT_TRUE(demand);
    EXPECT_FALSE(demand->header.streamed);
    EXPECT_EQ(demand->header.level, Level::lossless);
    EXPECT_EQ(demand->header.request_seq, 50u);
    auto a = decode_image(lossless->payload);
    auto b = decode_image(demand->payload);
    ASSERT_TRUE(a && b);
    EXPECT_EQ(a->rgba, b->rgba);
    // ... and the full-quality JPEG is close to it (q95 4:4:4: a few levels per channel).
    auto j = decode_image(full->payload);
    ASSERT_TRUE(j);
    double err = 0;
    for (std::size_t i = 0; i < a->rgba.size(); ++i)
        err += std::abs(int(a->rgba[i]) - int(j->rgba[i]));
    EXPECT_LT(err / static_cast<double>(a->rgba.size()), 3.0);

    // Moving: updates every 15 ms give interactive frames (JPEG, 4:2:0, labelled).
    std::uint64_t seq = 1;
    std::vector<Frame> moving;
    for (int k = 0; k < 20; ++k) {
        send(c, {{"type", "update"}, {"seq", ++seq}, {"scene", {{"camera", camera_at(k * 0.1)}}}});
        std::this_thread::sleep_for(15ms);
    }
    // Collect until the full frame of the last state arrives, acknowledging each frame.
    std::optional<Frame> settled;
    for (int i = 0; i < 60 && !settled; ++i) {
        auto f = next_frame(c, 20s);
        ASSERT_TRUE(f);
        send(c, {{"type", "ack"}, {"frame", f->header.frame_number}});
        if (f->header.level == Level::interactive) {
            moving.push_back(*f);
        } else if (f->header.state_seq == seq && f->header.level == Level::full) {
            settled = f;
        }
    }
    ASSERT_TRUE(settled) << "no full-quality frame after the updates stopped";
    ASSERT_FALSE(moving.empty()) << "no interactive frame while the updates arrived";
    for (const auto& f : moving) {
        EXPECT_EQ(f.header.encoding, protocol::Encoding::jpeg);
        EXPECT_TRUE(f.header.subsampled);
        EXPECT_FALSE(f.header.lossless);
        EXPECT_EQ(f.header.width, 40u);  // the viewport, whatever the resolution scale
    }
    EXPECT_LT(moving.size(), 20u) << "frames must not queue: the newest state wins";
    for (std::size_t i = 1; i < moving.size(); ++i)
        EXPECT_GT(moving[i].header.state_seq, moving[i - 1].header.state_seq);
    // The settled frame is full quality and came at least `settle` after the last update.
    EXPECT_FALSE(settled->header.subsampled);
    EXPECT_GE(settled->header.server_ms, 120.0f);
    auto last = next_frame(c, 20s);
    ASSERT_TRUE(last);
    EXPECT_EQ(last->header.level, Level::lossless);
    EXPECT_EQ(last->header.state_seq, seq);
}

TEST_F(StreamProtocol, FlowControlHoldsAtTwoUnacknowledgedFrames) {
    auto& s = server();
    auto& c = connect(s);
    start(c);
    send(c, {{"type", "stream"}, {"enabled", true}});
    std::uint64_t seq = 1;
    // Many changes, no acks: at most 2 frames may arrive.
    for (int k = 0; k < 30; ++k) {
        send(c, {{"type", "update"}, {"seq", ++seq}, {"scene", {{"camera", camera_at(k * 0.05)}}}});
        std::this_thread::sleep_for(5ms);
    }
    std::this_thread::sleep_for(1500ms);
    const auto got = frames_before_reply(c);
    ASSERT_EQ(got.size(), 2u) << "without acks the stream stops at 2 frames in flight";
    EXPECT_EQ(got[0].header.frame_number, 1u);
    EXPECT_EQ(got[1].header.frame_number, 2u);
    // An ack of the first lets exactly one more come: the newest state, and since the updates
    // stopped long ago, at full quality.
    send(c, {{"type", "ack"}, {"frame", 1}});
    auto third = next_frame(c, 20s);
    ASSERT_TRUE(third);
    EXPECT_EQ(third->header.frame_number, 3u);
    EXPECT_EQ(third->header.state_seq, seq);
    EXPECT_EQ(third->header.level, Level::full);
    // A cumulative ack releases both; the still scene has been shown in full, so nothing more.
    send(c, {{"type", "ack"}, {"frame", 3}});
    std::this_thread::sleep_for(400ms);
    EXPECT_TRUE(frames_before_reply(c).empty());
    // A new change gives a new frame at once.
    send(c, {{"type", "update"}, {"seq", ++seq}, {"scene", {{"camera", camera_at(2.0)}}}});
    auto fourth = next_frame(c, 20s);
    ASSERT_TRUE(fourth);
    EXPECT_EQ(fourth->header.frame_number, 4u);
    EXPECT_EQ(fourth->header.state_seq, seq);

    // Acks of frames never sent are errors; the stream goes on.
    const json e = roundtrip(c, {{"type", "ack"}, {"frame", 99}});
    EXPECT_EQ(e["code"], "bad_field");
    EXPECT_EQ(e["field"], "frame");
    // Turning the stream off stops the frames.
    send(c, {{"type", "ack"}, {"frame", 4}});
    send(c, {{"type", "stream"}, {"enabled", false}});
    send(c, {{"type", "update"}, {"seq", ++seq}, {"scene", {{"camera", camera_at(1.0)}}}});
    std::this_thread::sleep_for(600ms);
    EXPECT_TRUE(frames_before_reply(c).empty());
}

TEST_F(StreamProtocol, AStreamStartedWhileMovingSettlesWithoutAnAck) {
    // One unacknowledged frame leaves room for the settled one (the limit is 2).
    auto& s = server();
    auto& c = connect(s);
    ASSERT_EQ(roundtrip(c, {{"type", "hello"}, {"protocol", 1}})["type"], "welcome");
    ASSERT_EQ(roundtrip(c, {{"type", "load"}, {"dataset", "small"}})["type"], "loaded");
    send(c, {{"type", "update"},
             {"seq", 1},
             {"scene", {{"viewport", {{"width", 40}, {"height", 40}}}}}});
    send(c, {{"type", "stream"}, {"enabled", true}});
    auto first = next_frame(c, 20s);
    ASSERT_TRUE(first);
    EXPECT_EQ(first->header.level, Level::interactive);
    auto second = next_frame(c, 90s);
    ASSERT_TRUE(second);
    EXPECT_EQ(second->header.level, Level::full);
    EXPECT_EQ(second->header.state_seq, 1u);
}

TEST_F(StreamProtocol, TokensAreRequiredAndCarryRoles) {
    auto tokens = TokenStore::from_json(json{
        {"tokens",
         {{{"name", "dr-lee"}, {"role", "viewer"}, {"token", kViewerToken}},
          {{"name", "ops"}, {"role", "admin"}, {"sha256", TokenStore::sha256_hex(kAdminToken)}}}}});
    ASSERT_TRUE(tokens) << tokens.error();
    auto config = base_config();
    config.tokens = std::make_shared<const TokenStore>(std::move(*tokens));
    auto& s = server(config);

    for (const json& hello :
         {json{{"type", "hello"}, {"protocol", 1}},
          json{{"type", "hello"}, {"protocol", 1}, {"token", "not-a-valid-token-at-all"}}}) {
        auto& c = connect(s);
        const json e = roundtrip(c, hello);
        EXPECT_EQ(e["code"], "unauthorized") << e.dump();
        EXPECT_EQ(e["fatal"], true);
        EXPECT_FALSE(c.read(5s)) << "an unauthorized connection is closed";
        EXPECT_EQ(c.close_code(), 4001);
    }
    // Before a valid hello nothing works.
    auto& early = connect(s);
    EXPECT_EQ(roundtrip(early, {{"type", "load"}, {"dataset", "small"}})["code"], "hello_required");

    auto& viewer = connect(s);
    const json w = roundtrip(viewer, {{"type", "hello"}, {"protocol", 1}, {"token", kViewerToken}});
    ASSERT_EQ(w["type"], "welcome");
    EXPECT_EQ(w["user"], "dr-lee");
    EXPECT_EQ(w["role"], "viewer");
    EXPECT_EQ(roundtrip(viewer, {{"type", "load"}, {"dataset", "small"}})["type"], "loaded");

    // /metrics needs an admin token; /healthz needs none.
    EXPECT_EQ(http_get(s.port, "/metrics").first, 401);
    EXPECT_EQ(http_get(s.port, "/metrics", "wrong-token-0123456789").first, 401);
    EXPECT_EQ(http_get(s.port, "/metrics", kViewerToken).first, 403);
    const auto [status, body] = http_get(s.port, "/metrics", kAdminToken);
    EXPECT_EQ(status, 200);
    EXPECT_NE(body.find("# TYPE tensorcast_frames_total counter"), std::string::npos) << body;
    EXPECT_NE(body.find("tensorcast_sessions 1"), std::string::npos) << body;
    EXPECT_NE(body.find("tensorcast_loads_total{result=\"ok\"} 1"), std::string::npos) << body;
    const auto health = http_get(s.port, "/healthz");
    EXPECT_EQ(health.first, 200);
    EXPECT_EQ(json::parse(health.second)["status"], "ok");
    EXPECT_EQ(http_get(s.port, "/nothing-here").first, 404);
    EXPECT_EQ(http_get(s.port, "/v1").first, 426);
}

TEST_F(StreamProtocol, MetricsCountFramesStagesAndBytes) {
    auto& s = server();
    auto& c = connect(s);
    start(c);
    send(c, {{"type", "stream"}, {"enabled", true}, {"lossless", true}});
    ASSERT_TRUE(next_frame(c, 20s));
    send(c, {{"type", "ack"}, {"frame", 1}});
    ASSERT_TRUE(next_frame(c, 20s));
    send(c, {{"type", "render"}, {"level", "interactive"}});
    auto f = next_frame(c, 20s);
    ASSERT_TRUE(f);
    EXPECT_EQ(f->header.level, Level::interactive);
    EXPECT_FALSE(f->header.streamed);
    const auto [status, body] = http_get(s.port, "/metrics");  // open server: no token needed
    ASSERT_EQ(status, 200);
    EXPECT_NE(body.find("tensorcast_frames_total{level=\"full\"} 1"), std::string::npos) << body;
    EXPECT_NE(body.find("tensorcast_frames_total{level=\"lossless\"} 1"), std::string::npos);
    EXPECT_NE(body.find("tensorcast_frames_total{level=\"on_demand\"} 1"), std::string::npos);
    // Two renders (the lossless frame re-encodes the full frame's pixels), three encodes.
    EXPECT_NE(body.find("tensorcast_frame_stage_seconds_count{stage=\"render\"} 2"),
              std::string::npos)
        << body;
    EXPECT_NE(body.find("tensorcast_frame_stage_seconds_count{stage=\"encode\"} 3"),
              std::string::npos);
    EXPECT_NE(body.find("tensorcast_messages_in_total{type=\"update\"} 1"), std::string::npos);
    EXPECT_EQ(body.find("tensorcast_bytes_out_total 0\n"), std::string::npos);
}

TEST_F(StreamProtocol, BadInputGetsAnErrorAndTheSessionGoesOn) {
    auto& s = server();
    auto& c = connect(s);
    struct Case {
        std::string text;
        const char* code;
        const char* field;
    };
    // Before hello.
    const json before = roundtrip(c, json::parse(R"({"type":"update","seq":1,"scene":{}})"));
    EXPECT_EQ(before["code"], "hello_required");
    start(c);
    const std::vector<Case> cases = {
        {"{\"type\":\"update\",", "bad_json", nullptr},
        {R"({"type":"fly","seq":2})", "unknown_type", "type"},
        {R"({"type":"update","seq":"two","scene":{}})", "bad_field", "seq"},
        {R"({"type":"update","seq":2,"scene":[]})", "bad_field", "scene"},
        {R"({"type":"render","quality":"high"})", "bad_field", "quality"},
        {R"({"type":"update","seq":2,"scene":{"dti":{"wieght":1}}})", "bad_field",
         "scene.dti.wieght"},
        {R"({"type":"update","seq":2,"scene":{},"extra":1})", "bad_field", "extra"},
        // JSON has no NaN or infinity; a number too large for a double is not valid JSON.
        {R"({"type":"update","seq":2,"scene":{"camera":{"eye":[1e999,0,0],"target":[0,0,0],"up":[0,0,1]}}})",
         "bad_json", nullptr},
        {R"({"type":"update","seq":2,"scene":{"camera":{"eye":[0,0,-1e7],"target":[0,0,0],"up":[0,0,1]}}})",
         "bad_field", "scene.camera.eye[2]"},
        {R"({"type":"update","seq":2,"scene":{"camera":{"eye":[0,0,5],"target":[0,0,5],"up":[0,0,1]}}})",
         "bad_field", "scene.camera.target"},
        {R"({"type":"update","seq":2,"scene":{"camera":{"eye":[NaN,0,0],"target":[0,0,0],"up":[0,0,1]}}})",
         "bad_json", nullptr},
        {R"({"type":"update","seq":2,"scene":{"viewport":{"width":0}}})", "bad_field",
         "scene.viewport.width"},
        {R"({"type":"update","seq":2,"scene":{"viewport":{"width":100000,"height":100000}}})",
         "bad_field", "scene.viewport.width"},
        {R"({"type":"update","seq":2,"scene":{"quality":{"samples_per_voxel":0}}})", "bad_field",
         "scene.quality.samples_per_voxel"},
        {R"({"type":"update","seq":2,"scene":{"quality":{"samples_per_voxel":-1}}})", "bad_field",
         "scene.quality.samples_per_voxel"},
        {R"({"type":"update","seq":2,"scene":{"dti":{"filters":[{"direction":[0,0,0]}]}}})",
         "bad_field", "scene.dti.filters[0].direction"},
        {R"({"type":"stream","enabled":"yes"})", "bad_field", "enabled"},
        {R"({"type":"ack","frame":7})", "bad_field", "frame"},
        {R"({"type":"load","dataset":"/etc/passwd"})", "unknown_dataset", "dataset"},
    };
    for (const auto& k : cases) {
        auto sent = c.send_text(k.text, 5s);
        ASSERT_TRUE(sent);
        auto e = c.read_json(20s);
        ASSERT_TRUE(e) << k.text << ": " << e.error();
        EXPECT_EQ((*e)["type"], "error") << k.text;
        EXPECT_EQ((*e)["code"], k.code) << k.text << " -> " << e->dump();
        EXPECT_EQ((*e)["fatal"], false) << k.text;
        if (k.field) {
            EXPECT_EQ(e->value("field", ""), k.field) << k.text << " -> " << e->dump();
        }
    }
    ASSERT_TRUE(c.send_binary({0x54, 0x43, 0x46, 0x31}, 5s));
    auto bin = c.read_json(5s);
    ASSERT_TRUE(bin);
    EXPECT_EQ((*bin)["code"], "bad_message");
    // None of it changed the state: a render shows seq 1 at 40x40.
    send(c, {{"type", "render"}, {"seq", 3}});
    auto f = next_frame(c, 20s);
    ASSERT_TRUE(f);
    EXPECT_EQ(f->header.state_seq, 1u);
    EXPECT_EQ(f->header.width, 40u);
    // An explicit encoding overrides the level's; a JPEG is never labelled lossless.
    send(c, {{"type", "render"}, {"seq", 4}, {"level", "lossless"}, {"encoding", "jpeg"}});
    auto j = next_frame(c, 20s);
    ASSERT_TRUE(j);
    EXPECT_EQ(j->header.encoding, protocol::Encoding::jpeg);
    EXPECT_EQ(j->header.level, Level::full);
    EXPECT_FALSE(j->header.lossless);
    EXPECT_FALSE(j->header.subsampled);
}

TEST_F(StreamProtocol, FloodIsRateLimitedThenClosedAndOthersGoOn) {
    auto config = base_config();
    config.rate_per_s = 50;
    config.rate_burst = 20;
    config.flood_after = 600ms;
    auto& s = server(config);
    auto& other = connect(s);
    start(other);
    auto& flood = connect(s);
    ASSERT_EQ(roundtrip(flood, {{"type", "hello"}, {"protocol", 1}})["type"], "welcome");
    // Far over the rate: updates that are dropped get rate_limited; some get through.
    std::uint64_t seq = 0;
    const std::string patch = R"(,"scene":{"dti":{"weight":0.5}}})";
    for (int i = 0; i < 200; ++i)
        (void)flood.send_text(fmt::format(R"({{"type":"update","seq":{}{})", ++seq, patch), 5s);
    bool limited = false;
    for (;;) {
        auto m = flood.read_json(3s);
        if (!m)
            break;
        if ((*m)["code"] == "rate_limited") {
            limited = true;
            EXPECT_EQ((*m)["fatal"], false);
            break;
        }
    }
    EXPECT_TRUE(limited);
    // The other client is served meanwhile.
    EXPECT_EQ(roundtrip(other, {{"type", "update"}, {"seq", 1}, {"scene", json::object()}})["code"],
              "stale_seq");
    // Staying over the limit for longer than flood_after closes the connection with 1008.
    const auto until = std::chrono::steady_clock::now() + 2s;
    while (std::chrono::steady_clock::now() < until) {
        if (!flood.send_text(fmt::format(R"({{"type":"update","seq":{}{})", ++seq, patch), 1s))
            break;
        std::this_thread::sleep_for(2ms);
    }
    bool closed = false;
    json fatal;
    for (int i = 0; i < 1000; ++i) {
        auto m = flood.read_json(3s);
        if (!m) {
            closed = true;
            break;
        }
        if ((*m)["code"] == "flood")
            fatal = *m;
    }
    EXPECT_TRUE(closed);
    EXPECT_EQ(fatal["fatal"], true) << fatal.dump();
    EXPECT_EQ(flood.close_code(), 1008);
    send(other, {{"type", "render"}, {"seq", 9}});
    EXPECT_TRUE(next_frame(other, 20s));
}

TEST_F(StreamProtocol, HelloAndIdleTimeoutsClose) {
    auto config = base_config();
    config.hello_timeout = 300ms;
    config.idle_timeout = 500ms;
    auto& s = server(config);
    auto& silent = connect(s);
    const auto e = silent.read_json(5s);
    ASSERT_TRUE(e) << e.error();
    EXPECT_EQ((*e)["code"], "timeout");
    EXPECT_EQ((*e)["fatal"], true);
    EXPECT_FALSE(silent.read(5s));
    EXPECT_EQ(silent.close_code(), 4008);

    auto& idle = connect(s);
    ASSERT_EQ(roundtrip(idle, {{"type", "hello"}, {"protocol", 1}})["type"], "welcome");
    // Messages keep it open...
    for (int i = 0; i < 4; ++i) {
        std::this_thread::sleep_for(200ms);
        EXPECT_EQ(roundtrip(idle, {{"type", "hello"}, {"protocol", 1}})["type"], "welcome");
    }
    // ... silence closes it.
    const auto t = idle.read_json(5s);
    ASSERT_TRUE(t) << t.error();
    EXPECT_EQ((*t)["code"], "timeout");
    EXPECT_FALSE(idle.read(5s));
    EXPECT_EQ(idle.close_code(), 4008);
}

TEST_F(StreamProtocol, ShutdownTellsClientsAndFinishesFramesInFlight) {
    auto& s = server();
    auto& c = connect(s);
    start(c);
    // A bigger frame, so it is still being made when the shutdown starts; the pause lets the
    // server read the request first (one that arrives after the shutdown is not answered).
    send(c, {{"type", "update"},
             {"seq", 2},
             {"scene", {{"viewport", {{"width", 160}, {"height", 160}}}}}});
    send(c, {{"type", "render"}, {"seq", 7}, {"level", "full"}});
    std::this_thread::sleep_for(50ms);
    std::atomic<bool> done{false};
    s.server.shutdown(5s, [&] { done = true; });
    std::vector<json> texts;
    auto f = next_frame(c, 20s, &texts);
    ASSERT_TRUE(f) << "the frame in flight is still sent";
    EXPECT_EQ(f->header.request_seq, 7u);
    while (auto m = c.read(5s)) {
        ASSERT_FALSE(m->binary);
        texts.push_back(json::parse(m->text()));
    }
    EXPECT_EQ(c.close_code(), 1001);
    ASSERT_FALSE(texts.empty());
    EXPECT_EQ(texts.front()["type"], "shutdown");
    EXPECT_GT(texts.front()["close_in_ms"].get<int>(), 0);
    for (int i = 0; i < 200 && !done; ++i)
        std::this_thread::sleep_for(10ms);
    EXPECT_TRUE(done);
    // No new connections.
    client::WsClient late;
    EXPECT_FALSE(late.connect({"127.0.0.1", std::to_string(s.port), "/v1"}, 2s));
}

}  // namespace
}  // namespace tc
