// The WebSocket server end to end over loopback, with the CPU reference backend so it runs
// without GL (and under the sanitizers): handshake, every error reply, recovery on the same
// connection, and frames identical to the reference image.
#include <gtest/gtest.h>

#include <unistd.h>

#include <filesystem>
#include <fstream>
#include <set>

#include <thread>

#include <fmt/format.h>

#include <boost/asio/executor_work_guard.hpp>
#include <boost/asio/io_context.hpp>

#include "codec/encoder.hpp"
#include "net/server.hpp"
#include "raycast/cpu_raycast.hpp"
#include "render/render_service.hpp"
#include "small_phantom.hpp"
#include "tensorcast/protocol/frame.hpp"
#include "ws_client.hpp"

namespace tc {
namespace {

using nlohmann::json;
using namespace std::chrono_literals;

class ServerProtocol : public ::testing::Test {
  protected:
    static void SetUpTestSuite() {
        broken_file_ = (std::filesystem::temp_directory_path() /
                        ("tensorcast_proto_broken_" + std::to_string(::getpid()) + ".nii.gz"))
                           .string();
        std::ofstream(broken_file_) << "this is not gzip";
        DatasetEntry fresh = small_phantom();
        fresh.id = "fresh";
        DatasetEntry broken;
        broken.id = "broken";
        broken.kind = DatasetEntry::Kind::files;
        broken.tensors.tensor = broken_file_;
        store_ = new DatasetStore({small_phantom(), fresh, broken});
        auto svc = RenderService::start(
            [] {
                return std::expected<std::unique_ptr<RenderBackend>, std::string>(
                    make_cpu_reference_backend());
            },
            *store_);
        ASSERT_TRUE(svc) << svc.error();
        service_ = svc->release();
        io_ = new boost::asio::io_context;
        server_ = new WsServer(*io_);
        auto port = server_->listen("127.0.0.1", 0);
        ASSERT_TRUE(port) << port.error();
        port_ = *port;
        server_->start(*service_, *store_);
        for (int i = 0; i < 2; ++i)
            threads_.emplace_back([] { io_->run(); });
    }
    static void TearDownTestSuite() {
        server_->stop();
        io_->stop();
        threads_.clear();
        store_->stop();
        delete server_;
        service_->stop();
        delete service_;
        delete io_;
        delete store_;
        std::filesystem::remove(broken_file_);
    }

    client::WsClient& connect() {
        auto c = std::make_unique<client::WsClient>();
        auto ok = c->connect({"127.0.0.1", std::to_string(port_), "/v1"}, 5s);
        EXPECT_TRUE(ok) << ok.error();
        clients_.push_back(std::move(c));
        return *clients_.back();
    }

    static json roundtrip(client::WsClient& c, const std::string& text) {
        auto sent = c.send_text(text, 5s);
        EXPECT_TRUE(sent) << sent.error();
        auto reply = c.read_json(20s);
        EXPECT_TRUE(reply) << reply.error();
        return reply ? *reply : json();
    }

    static void hello_and_load(client::WsClient& c) {
        ASSERT_EQ(roundtrip(c, R"({"type":"hello","protocol":1,"client":"test"})")["type"],
                  "welcome");
        ASSERT_EQ(roundtrip(c, R"({"type":"load","dataset":"small","seq":1})")["type"], "loaded");
    }

    static inline std::string broken_file_;
    static inline DatasetStore* store_ = nullptr;
    static inline RenderService* service_ = nullptr;
    static inline boost::asio::io_context* io_ = nullptr;
    static inline WsServer* server_ = nullptr;
    static inline std::uint16_t port_ = 0;
    static inline std::vector<std::jthread> threads_;
    std::vector<std::unique_ptr<client::WsClient>> clients_;
};

TEST_F(ServerProtocol, WelcomeNamesTheRendererAndDatasets) {
    auto& c = connect();
    const json w = roundtrip(c, R"({"type":"hello","protocol":1,"client":"test"})");
    EXPECT_EQ(w["type"], "welcome");
    EXPECT_EQ(w["protocol"], 1);
    EXPECT_NE(w["renderer"].get<std::string>().find("CPU reference"), std::string::npos);
    ASSERT_EQ(w["datasets"].size(), 4u);
    EXPECT_EQ(w["datasets"][0]["id"], "phantom");
    EXPECT_EQ(w["datasets"][1]["id"], "small");
}

TEST_F(ServerProtocol, ErrorsKeepTheConnectionUsable) {
    auto& c = connect();
    auto expect_error = [&](const std::string& text, const char* code, const char* field = nullptr,
                            std::optional<std::uint64_t> seq = std::nullopt) {
        const json e = roundtrip(c, text);
        EXPECT_EQ(e["type"], "error") << text;
        EXPECT_EQ(e["code"], code) << text << " -> " << e.dump();
        EXPECT_FALSE(e["message"].get<std::string>().empty());
        if (field) {
            EXPECT_EQ(e.value("field", ""), field) << e.dump();
        }
        if (seq) {
            EXPECT_EQ(e.value("seq", 0ull), *seq) << e.dump();
        }
    };
    expect_error(R"({"type":"load","dataset":"small","seq":3})", "hello_required", nullptr, 3);
    expect_error("this is not json", "bad_json");
    expect_error(R"({"type":"hello","protocol":99})", "protocol_mismatch", "protocol");
    ASSERT_EQ(roundtrip(c, R"({"type":"hello","protocol":1})")["type"], "welcome");
    expect_error(R"({"type":"warp","seq":4})", "unknown_type", "type", 4);
    expect_error(R"({"type":"render","seq":5})", "no_dataset", nullptr, 5);
    expect_error(R"({"type":"load","dataset":"../etc/passwd","seq":6})", "unknown_dataset",
                 "dataset", 6);
    ASSERT_EQ(roundtrip(c, R"({"type":"load","dataset":"small"})")["type"], "loaded");
    expect_error(R"({"type":"update","seq":7,"scene":{"viewport":{"width":100000}}})", "bad_field",
                 "scene.viewport.width", 7);
    expect_error(R"({"type":"update","seq":8,"scene":{"camera":{"eye":[1,2,3]}}})", "bad_field",
                 "scene.camera.target", 8);
    // Binary messages are refused.
    ASSERT_TRUE(c.send_binary({1, 2, 3}, 5s));
    auto bin = c.read_json(5s);
    ASSERT_TRUE(bin);
    EXPECT_EQ((*bin)["code"], "bad_message");
    // After all of that, the same connection still renders.
    ASSERT_TRUE(c.send_text(
        R"({"type":"update","seq":9,"scene":{"viewport":{"width":16,"height":8}}})", 5s));
    expect_error(R"({"type":"update","seq":9,"scene":{}})", "stale_seq", "seq", 9);
    ASSERT_TRUE(c.send_text(R"({"type":"render","seq":10})", 5s));
    auto frame = c.read(20s);
    ASSERT_TRUE(frame) << frame.error();
    ASSERT_TRUE(frame->binary);
    auto f = protocol::decode_frame(frame->data);
    ASSERT_TRUE(f) << f.error();
    EXPECT_EQ(f->header.width, 16u);
    EXPECT_EQ(f->header.state_seq, 9u);  // the rejected updates did not change the state
}

TEST_F(ServerProtocol, FrameIsTheReferenceImageWithAnHonestHeader) {
    auto& c = connect();
    hello_and_load(c);
    const json camera = {
        {"eye", {150, 200, 120}}, {"target", {0, 0, 0}}, {"up", {0, 0, 1}}, {"fov_deg", 30}};
    const json update = {
        {"type", "update"},
        {"seq", 41},
        {"scene", {{"viewport", {{"width", 40}, {"height", 30}}}, {"camera", camera}}}};
    ASSERT_TRUE(c.send_json(update, 5s));
    ASSERT_TRUE(c.send_text(R"({"type":"render","seq":42,"encoding":"png"})", 5s));
    auto msg = c.read(30s);
    ASSERT_TRUE(msg) << msg.error();
    ASSERT_TRUE(msg->binary);
    auto f = protocol::decode_frame(msg->data);
    ASSERT_TRUE(f) << f.error();
    EXPECT_EQ(f->header.frame_number, 1u);
    EXPECT_EQ(f->header.state_seq, 41u);
    EXPECT_EQ(f->header.request_seq, 42u);
    EXPECT_EQ(f->header.width, 40u);
    EXPECT_EQ(f->header.height, 30u);
    EXPECT_EQ(f->header.encoding, protocol::Encoding::png);
    EXPECT_TRUE(f->header.lossless);
    EXPECT_GT(f->header.render_ms, 0.0f);
    auto img = decode_image(f->payload);
    ASSERT_TRUE(img) << img.error();
    // PNG is lossless and the backend is the reference: the pixels must be identical.
    auto ds = store_->get("small");
    ASSERT_TRUE(ds);
    protocol::Scene scene;
    scene.viewport = {40, 30};
    protocol::Camera cam;
    cam.eye = {150, 200, 120};
    cam.target = {0, 0, 0};
    cam.up = {0, 0, 1};
    cam.fov_deg = 30;
    const Image ref = render_reference(*(*ds)->dti, scene, cam);
    EXPECT_EQ(img->rgba, ref.rgba);
    // The phantom is visible: some pixels differ from the black background.
    int lit = 0;
    for (std::size_t i = 0; i < ref.rgba.size(); i += 4)
        lit += ref.rgba[i] + ref.rgba[i + 1] + ref.rgba[i + 2] > 30;
    EXPECT_GT(lit, 10);

    // A JPEG of the same state: labelled lossy, frame numbers count up.
    ASSERT_TRUE(c.send_text(R"({"type":"render","seq":43,"encoding":"jpeg","quality":80})", 5s));
    auto msg2 = c.read(30s);
    ASSERT_TRUE(msg2 && msg2->binary);
    auto f2 = protocol::decode_frame(msg2->data);
    ASSERT_TRUE(f2);
    EXPECT_EQ(f2->header.frame_number, 2u);
    EXPECT_EQ(f2->header.encoding, protocol::Encoding::jpeg);
    EXPECT_FALSE(f2->header.lossless);
}

TEST_F(ServerProtocol, OversizedMessageClosesOnlyThatConnection) {
    auto& big = connect();
    auto& other = connect();
    ASSERT_EQ(roundtrip(other, R"({"type":"hello","protocol":1})")["type"], "welcome");
    const std::string huge = R"({"type":"hello","protocol":1,"client":")" +
                             std::string(protocol::kMaxMessageBytes + 10, 'x') + "\"}";
    (void)big.send_text(huge, 5s);
    auto r = big.read(5s);
    EXPECT_FALSE(r) << "the server must close a connection that sends an oversized message";
    // The server and its other connections carry on.
    ASSERT_EQ(roundtrip(other, R"({"type":"load","dataset":"small"})")["type"], "loaded");
    auto& fresh = connect();
    EXPECT_EQ(roundtrip(fresh, R"({"type":"hello","protocol":1})")["type"], "welcome");
}

TEST_F(ServerProtocol, WrongPathIsRefused) {
    client::WsClient c;
    auto ok = c.connect({"127.0.0.1", std::to_string(port_), "/v2"}, 5s);
    ASSERT_FALSE(ok);
    EXPECT_NE(ok.error().find("handshake"), std::string::npos) << ok.error();
}

TEST_F(ServerProtocol, ConnectionLimitRefusesTheExtraOnesOnly) {
    ServerConfig config;
    config.max_connections = 1;
    WsServer limited(*io_, config);
    auto port = limited.listen("127.0.0.1", 0);
    ASSERT_TRUE(port) << port.error();
    limited.start(*service_, *store_);
    const client::Url url{"127.0.0.1", std::to_string(*port), "/v1"};
    {
        client::WsClient first;
        ASSERT_TRUE(first.connect(url, 5s));
        ASSERT_EQ(roundtrip(first, R"({"type":"hello","protocol":1})")["type"], "welcome");
        client::WsClient second;
        EXPECT_FALSE(second.connect(url, 5s)) << "over the limit: closed at once";
        EXPECT_EQ(roundtrip(first, R"({"type":"hello","protocol":1})")["type"], "welcome");
    }
    // Once the first has gone, a new connection is accepted again.
    bool accepted = false;
    for (int attempt = 0; attempt < 50 && !accepted; ++attempt) {
        client::WsClient again;
        accepted = again.connect(url, 5s).has_value() &&
                   roundtrip(again, R"({"type":"hello","protocol":1})")["type"] == "welcome";
        if (!accepted)
            std::this_thread::sleep_for(20ms);
    }
    EXPECT_TRUE(accepted);
    limited.stop();
}

TEST_F(ServerProtocol, ManyClientsAtOnce) {
    std::vector<std::jthread> workers;
    std::atomic<int> frames{0};
    for (int i = 0; i < 6; ++i) {
        workers.emplace_back([&, i] {
            client::WsClient c;
            if (!c.connect({"127.0.0.1", std::to_string(port_), "/v1"}, 5s))
                return;
            (void)c.send_text(R"({"type":"hello","protocol":1})", 5s);
            (void)c.read(10s);
            (void)c.send_text(R"({"type":"load","dataset":"small"})", 5s);
            (void)c.read(20s);
            (void)c.send_text(
                fmt::format(
                    R"({{"type":"update","seq":1,"scene":{{"viewport":{{"width":{},"height":8}}}}}})",
                    8 + i),
                5s);
            (void)c.send_text(R"({"type":"render"})", 5s);
            auto m = c.read(30s);
            if (m && m->binary) {
                auto f = protocol::decode_frame(m->data);
                if (f && f->header.width == static_cast<unsigned>(8 + i))
                    ++frames;
            }
        });
    }
    workers.clear();
    EXPECT_EQ(frames.load(), 6);
}

TEST_F(ServerProtocol, LoadReportsProgressOnlyWhenAskedAndThenLoaded) {
    auto& c = connect();
    ASSERT_EQ(roundtrip(c, R"({"type":"hello","protocol":1,"client":"test"})")["type"], "welcome");
    ASSERT_TRUE(c.send_text(R"({"type":"load","dataset":"fresh","seq":3,"progress":true})", 5s));
    std::vector<json> progress;
    json loaded;
    for (int i = 0; i < 1000; ++i) {
        auto m = c.read_json(20s);
        ASSERT_TRUE(m) << m.error();
        if ((*m)["type"] == "progress") {
            progress.push_back(*m);
            continue;
        }
        loaded = *m;
        break;
    }
    ASSERT_EQ(loaded["type"], "loaded") << loaded.dump();
    EXPECT_EQ(loaded["seq"], 3);
    EXPECT_GT(loaded["memory"]["cpu_bytes"].get<std::uint64_t>(), 0u);
    EXPECT_EQ(loaded["non_finite_voxels"], 0);
    EXPECT_TRUE(loaded["warnings"].empty());
    ASSERT_GE(progress.size(), 3u);  // generate 0 and 1, upload 0 and 1
    std::set<std::string> stages;
    for (const auto& p : progress) {
        EXPECT_EQ(p["dataset"], "fresh");
        EXPECT_EQ(p["seq"], 3);
        const double f = p["fraction"].get<double>();
        EXPECT_GE(f, 0.0);
        EXPECT_LE(f, 1.0);
        stages.insert(p["stage"].get<std::string>());
    }
    EXPECT_TRUE(stages.contains("generate"));
    EXPECT_TRUE(stages.contains("upload"));
    EXPECT_EQ(progress.back()["stage"], "upload");
    EXPECT_EQ(progress.back()["fraction"], 1.0);
    // Without "progress", the reply to a load is the loaded message itself.
    EXPECT_EQ(roundtrip(c, R"({"type":"load","dataset":"fresh","seq":4})")["type"], "loaded");
}

TEST_F(ServerProtocol, ABrokenDatasetFileFailsItsLoadAndNothingElse) {
    auto& c = connect();
    ASSERT_EQ(roundtrip(c, R"({"type":"hello","protocol":1,"client":"test"})")["type"], "welcome");
    const json e = roundtrip(c, R"({"type":"load","dataset":"broken","seq":2})");
    EXPECT_EQ(e["type"], "error");
    EXPECT_EQ(e["code"], "load_failed");
    EXPECT_EQ(e["seq"], 2);
    EXPECT_NE(e["message"].get<std::string>().find(broken_file_), std::string::npos) << e.dump();
    // The same connection and another one carry on.
    EXPECT_EQ(roundtrip(c, R"({"type":"load","dataset":"small","seq":3})")["type"], "loaded");
    auto& other = connect();
    hello_and_load(other);
}

TEST_F(ServerProtocol, MessagesAfterALoadWaitForIt) {
    auto& c = connect();
    ASSERT_EQ(roundtrip(c, R"({"type":"hello","protocol":1,"client":"test"})")["type"], "welcome");
    // No wait between them: the render must see the loaded dataset, and its frame must come
    // after the "loaded" reply.
    ASSERT_TRUE(c.send_text(R"({"type":"load","dataset":"small","seq":1})", 5s));
    ASSERT_TRUE(c.send_text(
        R"({"type":"update","seq":2,"scene":{"viewport":{"width":16,"height":8}}})", 5s));
    ASSERT_TRUE(c.send_text(R"({"type":"render","seq":3})", 5s));
    auto first = c.read(20s);
    ASSERT_TRUE(first) << first.error();
    ASSERT_FALSE(first->binary);
    EXPECT_EQ(json::parse(first->text())["type"], "loaded");
    auto second = c.read(20s);
    ASSERT_TRUE(second) << second.error();
    EXPECT_TRUE(second->binary) << second->text();  // the frame, not a no_dataset error
    // Two loads back to back: replies in order, and the later one is the dataset rendered.
    ASSERT_TRUE(c.send_text(R"({"type":"load","dataset":"fresh","seq":4})", 5s));
    ASSERT_TRUE(c.send_text(R"({"type":"load","dataset":"small","seq":5})", 5s));
    auto ra = c.read_json(20s);
    auto rb = c.read_json(20s);
    ASSERT_TRUE(ra && rb);
    const json& a = *ra;
    const json& b = *rb;
    EXPECT_EQ(a["seq"], 4);
    EXPECT_EQ(a["dataset"], "fresh");
    EXPECT_EQ(b["seq"], 5);
    EXPECT_EQ(b["dataset"], "small");
}

}  // namespace
}  // namespace tc
