// One client must not take the others' share: renders take turns between connections (fair
// queuing, with a head start for a connection that waits for each frame), a costly frame is
// rendered in tiles between other clients' frames (and is exactly the frame rendered whole), each
// role's frame cost is capped, a shutdown does not wait behind a long frame, and connections that
// never authenticate cannot lock others out. These tests assert orderings and counts, never
// durations: the figures (the other client's render time within 2x of its unloaded time) come from
// tests/bench/fairness_bench.cpp.
#include <gtest/gtest.h>

#include <algorithm>
#include <functional>
#include <future>
#include <mutex>

#include <boost/asio/io_context.hpp>
#include <boost/asio/ip/tcp.hpp>
#include <boost/asio/read.hpp>
#include <boost/asio/write.hpp>

#include "codec/encoder.hpp"
#include "net/auth.hpp"
#include "protocol_fixture.hpp"
#include "raycast/cpu_raycast.hpp"

namespace tc {
namespace {

namespace asio = boost::asio;
using tcp = asio::ip::tcp;

constexpr const char* kViewer = "fair-viewer-token-0123456789";
constexpr const char* kPresenter = "fair-presenter-token-0123456";

class Fairness : public LoopbackProtocol {
  protected:
    static ServerConfig token_config() {
        ServerConfig c = base_config();
        auto tokens = TokenStore::from_json(
            json{{"tokens",
                  {{{"name", "dr-view"}, {"role", "viewer"}, {"token", kViewer}},
                   {{"name", "dr-present"}, {"role", "presenter"}, {"token", kPresenter}}}}});
        EXPECT_TRUE(tokens) << tokens.error();
        c.tokens = std::make_shared<const TokenStore>(std::move(*tokens));
        return c;
    }
    static json hello_with(const char* token) {
        return {{"type", "hello"}, {"protocol", 1}, {"token", token}};
    }
    static json view(int width, int height, const char* preset = "balanced") {
        return {{"viewport", {{"width", width}, {"height", height}}},
                {"quality", {{"preset", preset}}}};
    }
    /// The small phantom's frame of `scene` (a patch of the default scene), rendered whole by the
    /// CPU reference renderer, as the server frames it.
    static Image reference_frame(const json& patch) {
        auto patched = protocol::apply_scene_patch(protocol::default_scene_json(), patch);
        EXPECT_TRUE(patched);
        const protocol::Scene& sc = patched->scene;
        auto ds = store_->get("small");
        EXPECT_TRUE(ds);
        const auto& d = *ds;
        const double aspect = static_cast<double>(sc.viewport.width) / sc.viewport.height;
        return render_reference(*d->dti, sc, frame_box(d->content_lo, d->content_hi, aspect));
    }
    /// The bytes of a (lossless) frame that differ from the frame of `patch` rendered whole;
    /// all of them when it cannot be decoded or has another size.
    static std::size_t pixels_unlike_whole(const Frame& f, const json& patch) {
        auto decoded = decode_image(f.payload);
        EXPECT_TRUE(decoded) << decoded.error();
        const Image whole = reference_frame(patch);
        if (!decoded || decoded->rgba.size() != whole.rgba.size())
            return std::max<std::size_t>(1, whole.rgba.size());
        std::size_t differing = 0;
        for (std::size_t i = 0; i < whole.rgba.size(); ++i)
            differing += decoded->rgba[i] != whole.rgba[i] ? 1 : 0;
        return differing;
    }
    /// Restores the service's tile budget after a test that changed it.
    struct TileBudget {
        explicit TileBudget(double samples) : before(service_->tile_samples()) {
            service_->set_tile_samples(samples);
        }
        ~TileBudget() { service_->set_tile_samples(before); }
        double before;
    };
};

TEST_F(Fairness, ACostlyFrameIsRenderedInTilesExactlyAsWholeAndOthersGoBetween) {
    ServerConfig config = base_config();
    // Tiles of about the small frame's cost: 40x40 at 2 samples/voxel on the small phantom
    // (diagonal 36 voxels) is 1.15e5 samples; the heavy frame below is 2.4e7, ~200 tiles.
    config.tile_samples = 2e5;
    auto& s = server(config);
    TileBudget budget(config.tile_samples);
    auto& heavy = connect(s);
    auto& light = connect(s);
    start(heavy);
    start(light);
    const json heavy_view = view(256, 192, "reference");
    send(heavy, {{"type", "update"}, {"seq", 2}, {"scene", heavy_view}});
    const std::uint64_t tiles_before = service_->tiles_rendered();
    const std::uint64_t tiled_before = service_->tiled_frames();
    send(heavy, {{"type", "render"}, {"seq", 3}, {"level", "lossless"}});
    // While the heavy frame renders, the light client's frames come back: five in a row.
    std::this_thread::sleep_for(50ms);
    int light_frames = 0;
    for (int i = 0; i < 5; ++i) {
        send(light, {{"type", "render"}, {"seq", 10 + i}});
        auto f = next_frame(light, 60s);
        ASSERT_TRUE(f);
        EXPECT_EQ(f->header.width, 40u);
        ++light_frames;
    }
    const std::uint64_t tiles_while_light = service_->tiles_rendered() - tiles_before;
    auto h = next_frame(heavy, 300s);
    ASSERT_TRUE(h) << "the heavy frame never came";
    EXPECT_EQ(service_->tiled_frames(), tiled_before + 1);
    const std::uint64_t tiles = service_->tiles_rendered() - tiles_before;
    EXPECT_GE(tiles, 50u);
    // The light frames did not wait for the whole heavy frame: they were served between its
    // tiles (fewer than all of its tiles had been rendered when the fifth came back).
    EXPECT_LT(tiles_while_light, tiles) << "the light client waited behind the whole frame";
    EXPECT_EQ(light_frames, 5);

    // The tiled frame is pixel for pixel the frame rendered whole (same rays, same samples).
    ASSERT_EQ(h->header.width, 256u);
    ASSERT_EQ(h->header.height, 192u);
    EXPECT_EQ(pixels_unlike_whole(*h, heavy_view), 0u)
        << "the tiled frame differs from the frame rendered whole";
}

TEST_F(Fairness, WhileOthersAskForFramesAFrameIsCutIntoSmallerBands) {
    // Under the budget a frame is rendered whole, but not while another connection is asking
    // for frames: then it is cut into bands of about half the other's frame (at least 1/16 of
    // the budget), and is still exactly the frame rendered whole.
    ServerConfig config = base_config();
    config.tile_samples = 5e7;  // over the heavy frame's 2.4e7 samples
    auto& s = server(config);
    TileBudget budget(config.tile_samples);
    auto& heavy = connect(s);
    auto& light = connect(s);
    start(heavy);
    start(light);
    const json heavy_view = view(256, 192, "reference");
    send(heavy, {{"type", "update"}, {"seq", 2}, {"scene", heavy_view}});
    // Alone (nobody else has asked for a frame for over a second): one whole frame.
    std::this_thread::sleep_for(1100ms);
    std::uint64_t tiled_before = service_->tiled_frames();
    send(heavy, {{"type", "render"}, {"seq", 3}});
    ASSERT_TRUE(next_frame(heavy, 300s));
    EXPECT_EQ(service_->tiled_frames(), tiled_before) << "a frame under the budget was cut alone";

    // With the light client rendering 40x40 frames (1.15e5 samples) one after another.
    std::atomic<bool> stop{false};
    std::atomic<int> light_frames{0};
    std::jthread loop([&] {
        for (int i = 0; !stop; ++i) {
            (void)light.send_json({{"type", "render"}, {"seq", 100 + i}}, 5s);
            for (;;) {
                auto m = light.read(60s);
                if (!m)
                    return;
                if (m->binary)
                    break;
            }
            ++light_frames;
        }
    });
    while (light_frames.load() < 2)
        std::this_thread::sleep_for(5ms);
    // Two renders at once: the first is sparse (nothing of its connection was queued), so it
    // goes whole, ahead of the light client's queue; the second is cut.
    tiled_before = service_->tiled_frames();
    const std::uint64_t tiles_before = service_->tiles_rendered();
    send(heavy, {{"type", "render"}, {"seq", 4}, {"level", "lossless"}});
    send(heavy, {{"type", "render"}, {"seq", 5}, {"level", "lossless"}});
    auto first = next_frame(heavy, 300s);
    ASSERT_TRUE(first) << "the first heavy frame never came";
    auto h = next_frame(heavy, 300s);
    stop = true;
    loop.join();
    ASSERT_TRUE(h) << "the second heavy frame never came";
    EXPECT_EQ(service_->tiled_frames(), tiled_before + 1);
    // Cut, into bands of at least 1/16 of the budget: 2.4e7 / 3.1e6 gives at most 8 (the first
    // frame is whole, and the light frames are far below a band, never cut). How many depends
    // on the measured times (half the light frame's time, which includes its fixed costs).
    const std::uint64_t tiles = service_->tiles_rendered() - tiles_before;
    EXPECT_GE(tiles, 2u);
    EXPECT_LE(tiles, 9u);
    EXPECT_EQ(pixels_unlike_whole(*h, heavy_view), 0u)
        << "the banded frame differs from the frame rendered whole";
}

TEST_F(Fairness, ConnectionsTakeTurnsOnTheRenderThread) {
    // Eight connections keep four renders each in flight; a ninth's occasional render is not
    // queued behind theirs.
    auto& s = server();
    std::vector<client::WsClient*> busy;
    for (int i = 0; i < 8; ++i) {
        auto& c = connect(s);
        start(c);
        send(c, {{"type", "update"}, {"seq", 2}, {"scene", view(96, 96)}});
        busy.push_back(&c);
    }
    auto& ninth = connect(s);
    start(ninth);
    std::atomic<bool> stop{false};
    std::atomic<int> frames_of_others{0};
    std::vector<std::jthread> loops;
    for (auto* c : busy) {
        loops.emplace_back([c, &stop, &frames_of_others] {
            for (int i = 0; i < 4; ++i)
                (void)c->send_json({{"type", "render"}}, 5s);
            while (!stop) {
                auto m = c->read(30s);
                if (!m)
                    return;
                if (m->binary) {
                    ++frames_of_others;
                    (void)c->send_json({{"type", "render"}}, 5s);  // keep four in flight
                }
            }
        });
    }
    std::this_thread::sleep_for(300ms);  // the queue is full of the others' renders
    int worst = 0;
    for (int round = 0; round < 3; ++round) {
        const int before = frames_of_others.load();
        send(ninth, {{"type", "render"}, {"seq", 100 + round}});
        auto f = next_frame(ninth, 60s);
        ASSERT_TRUE(f);
        worst = std::max(worst, frames_of_others.load() - before);
    }
    stop = true;
    loops.clear();  // each loop ends at its next frame
    // The ninth, which waits for each frame, is served right after the frame being rendered
    // (AConnectionThatWaitsForEachFrame... checks that order exactly, on the scheduler alone).
    // Counted here are the others' frames that arrive meanwhile, which include those already
    // being encoded or written when it asked: on a loaded machine (the suite beside a build)
    // that was up to 14, so the bound is half of the others' 32 (first come, first served).
    EXPECT_LE(worst, 16) << "the ninth client waited behind " << worst << " frames of the others";
}

/// A backend for the scheduler alone: its frames are blank images of the scene's viewport.
class BlankBackend : public RenderBackend {
  public:
    BackendInfo info() const override { return {"blank", "", "test", "none"}; }
    std::expected<std::uint64_t, std::string> prepare(const DatasetLease&) override { return 0; }

  protected:
    static Image blank(const protocol::Scene& scene) {
        Image img;
        img.width = scene.viewport.width;
        img.height = scene.viewport.height;
        img.rgba.assign(static_cast<std::size_t>(img.width) * img.height * 4, 0);
        return img;
    }
};

/// A backend that renders nothing: it records each frame's viewport width (the test's name for
/// who asked), holds its first frame until `release` (so the queue fills up behind it), and
/// takes 3 ms for each of the others.
class RecordingBackend final : public BlankBackend {
  public:
    struct Log {
        std::mutex mutex;
        std::vector<int> widths;
        std::promise<void> release;
        std::shared_future<void> released{release.get_future().share()};
    };
    explicit RecordingBackend(std::shared_ptr<Log> log) : log_(std::move(log)) {}
    std::expected<Image, std::string> render(const DatasetLease&, const protocol::Scene& scene,
                                             const protocol::Camera&, BackendTimings&) override {
        bool first = false;
        {
            std::lock_guard lock(log_->mutex);
            first = log_->widths.empty();
            log_->widths.push_back(scene.viewport.width);
        }
        if (first)
            log_->released.wait();
        else
            std::this_thread::sleep_for(3ms);
        return blank(scene);
    }

  private:
    std::shared_ptr<Log> log_;
};

TEST_F(Fairness, AConnectionThatWaitsForEachFrameGoesRightAfterTheFrameBeingRendered) {
    // The scheduler alone, with a backend that renders nothing: eight owners keep frames queued
    // (twelve each), and a ninth asks for its next frame only when its last one is done, six
    // times. Each of its frames is served right after the frame being rendered when it asked
    // (sparse: a head start of its own cost and one tile budget). Plain fair queuing would
    // put each behind one frame of every other owner (its last frame's cost is its debt).
    auto log = std::make_shared<RecordingBackend::Log>();
    auto svc = RenderService::start(
        [log] {
            return std::expected<std::unique_ptr<RenderBackend>, std::string>(
                std::make_unique<RecordingBackend>(log));
        },
        *store_, 1);
    ASSERT_TRUE(svc) << svc.error();
    auto ds = store_->get("small");
    ASSERT_TRUE(ds);
    std::vector<std::shared_ptr<int>> owners;
    for (int i = 0; i < 10; ++i)
        owners.push_back(std::make_shared<int>(i));
    {
        // The first encode loads the encoder (tens of ms): done before, not during, the test.
        auto img = std::make_shared<Image>();
        img->width = img->height = 4;
        img->rgba.assign(64, 0);
        std::promise<void> encoded;
        (*svc)->encode(img, {}, {}, RenderService::Clock::now(), 0, owners[0],
                       [&encoded](auto) { encoded.set_value(); });
        encoded.get_future().wait();
    }
    std::atomic<int> done{0}, ninth_left{6};
    std::function<void(int)> ask = [&](int who) {
        RenderService::FrameRequest req;
        req.state.dataset = *ds;
        req.state.scene.viewport = {100 + who, 10};
        req.state.arrival = RenderService::Clock::now();
        req.owner = owners[static_cast<std::size_t>(who)];
        (*svc)->render(std::move(req), [&, who](auto) {
            ++done;
            if (who == 9 && --ninth_left > 0)
                ask(9);  // the next one only now
        });
    };
    ask(0);  // held by the backend
    while (true) {
        std::lock_guard lock(log->mutex);
        if (!log->widths.empty())
            break;
    }
    for (int round = 0; round < 12; ++round)
        for (int who = 1; who <= 8; ++who)
            ask(who);
    ask(9);
    log->release.set_value();
    const int total = 1 + 12 * 8 + 6;
    for (int i = 0; i < 20000 && done.load() < total; ++i)
        std::this_thread::sleep_for(1ms);
    (*svc)->stop();
    std::vector<int> order;
    {
        std::lock_guard lock(log->mutex);
        order = log->widths;
    }
    ASSERT_EQ(order.size(), static_cast<std::size_t>(total));
    // Between two frames of the ninth: the frame being rendered when it asked, and at most one
    // more (its done callback runs on an encoder thread, racing the render thread's next pick).
    // Except after its first: the others' first frames were sparse too (nothing of theirs was
    // queued when each asked), and the held frame counts as sparse render time, so sparse jobs
    // are over their share (kSparseShare) for a while and some of the others' go first.
    std::vector<int> gaps;
    int since = -1;
    for (std::size_t i = 0; i < order.size(); ++i) {
        if (order[i] != 109) {
            if (since >= 0)
                ++since;
            continue;
        }
        if (since >= 0)
            gaps.push_back(since);
        since = 0;
    }
    ASSERT_EQ(gaps.size(), 5u);
    // Its first frame within the first 20 (behind the others' first frames, see above), not
    // after the others' 96.
    const auto first = std::find(order.begin(), order.end(), 109) - order.begin();
    EXPECT_LE(first, 20) << "the ninth's first frame came " << first << "th";
    for (std::size_t i = 1; i < gaps.size(); ++i)
        EXPECT_LE(gaps[i], 2) << "the ninth waited behind " << gaps[i]
                              << " frames of the others; gaps " << ::testing::PrintToString(gaps);
}

/// A backend that defers (BackendTimings::deferred, as the GL backend does while a shader variant
/// is prepared on its compile thread) every frame at least 500 pixels wide until `ready`, and
/// renders the others (blank) in 2 ms. It records each call's width.
class DeferringBackend final : public BlankBackend {
  public:
    struct Log {
        std::mutex mutex;
        std::vector<int> widths;
        std::atomic<bool> ready{false};
    };
    explicit DeferringBackend(std::shared_ptr<Log> log) : log_(std::move(log)) {}
    std::expected<Image, std::string> render(const DatasetLease&, const protocol::Scene& scene,
                                             const protocol::Camera&,
                                             BackendTimings& timings) override {
        {
            std::lock_guard lock(log_->mutex);
            log_->widths.push_back(scene.viewport.width);
        }
        if (scene.viewport.width >= 500 && !log_->ready) {
            timings.deferred = true;
            return Image{};
        }
        std::this_thread::sleep_for(2ms);
        return blank(scene);
    }

  private:
    std::shared_ptr<Log> log_;
};

TEST_F(Fairness, AFrameWhoseShaderIsBeingPreparedWaitsAsideWhileOthersAreServed) {
    // The GL backend does not stall the render thread compiling a new shader variant: it defers
    // the frame, and the service parks it and tries it again every 20 ms. Meanwhile another
    // connection's frames go on; the parked frame is rendered once ready, exactly once; a
    // stream's parked frame shows its newest state when it is finally rendered; a parked frame
    // whose connection left is dropped.
    auto log = std::make_shared<DeferringBackend::Log>();
    auto svc = RenderService::start(
        [log] {
            return std::expected<std::unique_ptr<RenderBackend>, std::string>(
                std::make_unique<DeferringBackend>(log));
        },
        *store_, 1);
    ASSERT_TRUE(svc) << svc.error();
    auto ds = store_->get("small");
    ASSERT_TRUE(ds);
    auto a = std::make_shared<int>(1), b = std::make_shared<int>(2), c = std::make_shared<int>(3),
         gone = std::make_shared<int>(4);
    std::mutex m;
    std::vector<int> a_widths, stream_widths;
    std::atomic<int> a_calls{0}, b_done{0}, gone_calls{0};
    const auto request = [&](int width, std::shared_ptr<int> owner) {
        RenderService::FrameRequest req;
        req.state.dataset = *ds;
        req.state.scene.viewport = {width, 10};
        req.state.arrival = RenderService::Clock::now();
        req.owner = owner;
        return req;
    };
    (*svc)->render(request(500, a), [&](auto r) {
        ++a_calls;
        ASSERT_TRUE(r) << r.error().message;
        std::lock_guard lock(m);
        a_widths.push_back(static_cast<int>(r->header.width));
    });
    (*svc)->render(request(600, gone), [&](auto) { ++gone_calls; });
    // A stream whose newest state changes while its frame is parked.
    auto latest = std::make_shared<RenderService::Latest>();
    RenderService::Snapshot first;
    first.dataset = *ds;
    first.scene.viewport = {501, 10};
    latest->set(first, std::nullopt);
    RenderService::StreamLevels levels;
    (*svc)->render_stream(latest, levels, c, [&](auto r) {
        ASSERT_TRUE(r) << r.error().message;
        std::lock_guard lock(m);
        stream_widths.push_back(static_cast<int>(r->header.width));
    });
    // Another connection that waits for each frame: ten of them, one after the other.
    std::function<void()> ask_b = [&] {
        (*svc)->render(request(100, b), [&](auto r) {
            EXPECT_TRUE(r);
            if (++b_done < 10)
                ask_b();
        });
    };
    ask_b();
    for (int i = 0; i < 5000 && b_done.load() < 10; ++i)
        std::this_thread::sleep_for(1ms);
    EXPECT_EQ(b_done.load(), 10) << "the other connection's frames waited for the parked ones";
    EXPECT_EQ(a_calls.load(), 0) << "a deferred frame was delivered before it was ready";
    gone.reset();
    RenderService::Snapshot newer = first;
    newer.scene.viewport = {502, 10};
    latest->set(newer, std::nullopt);
    // Each parked frame is tried again (and deferred again) every 20 ms meanwhile.
    for (int i = 0; i < 5000 && (*svc)->deferred_frames() < 6; ++i)
        std::this_thread::sleep_for(1ms);
    EXPECT_GE((*svc)->deferred_frames(), 6u) << "the parked frames were not tried again";
    log->ready = true;
    for (int i = 0; i < 5000; ++i) {
        std::this_thread::sleep_for(1ms);
        std::lock_guard lock(m);
        if (!a_widths.empty() && !stream_widths.empty())
            break;
    }
    std::this_thread::sleep_for(50ms);  // nothing else arrives
    (*svc)->stop();
    std::lock_guard lock(m);
    EXPECT_EQ(a_widths, std::vector<int>{500}) << "rendered once, when ready";
    EXPECT_EQ(stream_widths, std::vector<int>{502}) << "the stream's newest state";
    EXPECT_EQ(gone_calls.load(), 0);
    std::lock_guard log_lock(log->mutex);
    const int gone_tries =
        static_cast<int>(std::count(log->widths.begin(), log->widths.end(), 600));
    const int b_renders = static_cast<int>(std::count(log->widths.begin(), log->widths.end(), 100));
    EXPECT_GE(gone_tries, 1);
    EXPECT_EQ(b_renders, 10);
    // After its connection left, the 600-wide frame was not tried again: its tries all came
    // before the 502-wide ones.
    const auto last_gone = std::find(log->widths.rbegin(), log->widths.rend(), 600);
    const auto first_502 = std::find(log->widths.begin(), log->widths.end(), 502);
    ASSERT_NE(first_502, log->widths.end());
    EXPECT_LT(log->widths.rend() - last_gone - 1, first_502 - log->widths.begin());
}

TEST_F(Fairness, EachRoleHasACostLimit) {
    // A 1024x1024 reference frame of the small phantom: 1.05e6 px x 36 voxels x 8 = 3.0e8
    // samples: over a viewer's limit of 1e8 here, within a presenter's 4e8.
    ServerConfig config = token_config();
    config.max_frame_samples_viewer = 1e8;
    config.max_frame_samples_presenter = 4e8;
    auto& t = server(config);
    auto& v = connect(t);
    start(v, hello_with(kViewer));
    send(v, {{"type", "update"}, {"seq", 2}, {"scene", view(1024, 1024, "reference")}});
    json e = v.read_json(20s).value_or(json());
    EXPECT_EQ(e["code"], "too_costly") << e.dump();
    EXPECT_EQ(e.value("seq", 0), 2);
    const std::string message = e.value("message", "");
    EXPECT_NE(message.find("viewer"), std::string::npos) << message;
    EXPECT_NE(message.find("--max-frame-gsamples-viewer"), std::string::npos) << message;
    // Nothing changed: the next frame is the 40x40 view.
    send(v, {{"type", "render"}, {"seq", 3}});
    auto f = next_frame(v, 60s);
    ASSERT_TRUE(f);
    EXPECT_EQ(f->header.width, 40u);
    // A view that is cheap at its own quality may still ask for a costly frame: a render at
    // the lossless level of a 512x512 view with 8 samples per voxel (7.6e7, within the limit)
    // is fine, a render of it at a finer preset than its own is costed at that preset.
    send(v, {{"type", "update"},
             {"seq", 4},
             {"scene",
              {{"viewport", {{"width", 1024}, {"height", 1024}}},
               {"quality", {{"preset", "interactive"}}}}}});
    std::vector<json> texts;
    send(v, {{"type", "render"}, {"seq", 5}, {"level", "interactive"}});
    auto g = next_frame(v, 120s, &texts);
    ASSERT_TRUE(g) << "a cheap frame of a large view was refused";
    for (const auto& m : texts)
        EXPECT_NE(m.value("code", ""), "too_costly") << m.dump();

    // A presenter may ask for more: the same update is taken (no error before the probe's).
    auto& p = connect(t);
    start(p, hello_with(kPresenter));
    send(p, {{"type", "update"}, {"seq", 2}, {"scene", view(1024, 1024, "reference")}});
    send(p, {{"type", "ack"}, {"frame", 1000000}});
    for (;;) {
        json m = p.read_json(20s).value_or(json());
        ASSERT_TRUE(m.is_object());
        if (m.value("field", "") == "frame")
            break;
        EXPECT_NE(m.value("code", ""), "too_costly") << m.dump();
    }
}

TEST_F(Fairness, ShutdownDoesNotWaitBehindALongFrame) {
    ServerConfig config = base_config();
    config.tile_samples = 2e5;
    auto& s = server(config);
    TileBudget budget(config.tile_samples);
    auto& c = connect(s);
    start(c);
    // About 3e8 samples in ~1,500 tiles: far longer than the grace period on the CPU renderer.
    send(c, {{"type", "update"}, {"seq", 2}, {"scene", view(1024, 1024, "reference")}});
    send(c, {{"type", "render"}, {"seq", 3}});
    std::this_thread::sleep_for(200ms);
    std::promise<void> done;
    const auto t0 = std::chrono::steady_clock::now();
    s.server.shutdown(1500ms, [&done] { done.set_value(); });
    std::vector<std::string> seen;
    int close_code = 0;
    for (;;) {
        auto m = c.read(20s);
        if (!m) {
            close_code = c.close_code();
            break;
        }
        if (!m->binary)
            seen.push_back(json::parse(m->text()).value("type", "") + ":" +
                           json::parse(m->text()).value("code", ""));
        else
            seen.push_back("frame");
    }
    ASSERT_EQ(done.get_future().wait_for(10s), std::future_status::ready);
    const double s_taken =
        std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    EXPECT_EQ(close_code, 1001) << "every client gets the close frame";
    ASSERT_GE(seen.size(), 2u);
    EXPECT_EQ(seen[0], "shutdown:");
    EXPECT_EQ(seen[1], "error:shutting_down") << "the abandoned frame's requester is told";
    EXPECT_LT(s_taken, 10.0);
    service_->resume_tiled_frames();  // the service is the suite's: later tests tile again
}

/// Connections that never authenticate.
class Lockout : public LoopbackProtocol {
  protected:
    /// A TCP connection from the loopback address `from` (127.0.0.X).
    static std::unique_ptr<tcp::socket> raw(asio::io_context& io, std::uint16_t port,
                                            const std::string& from) {
        auto s = std::make_unique<tcp::socket>(io);
        s->open(tcp::v4());
        s->bind(tcp::endpoint(asio::ip::make_address(from), 0));
        s->connect(tcp::endpoint(asio::ip::make_address("127.0.0.1"), port));
        return s;
    }
    /// Whether the server has closed `s` (a read gets EOF or a reset within `wait`).
    static bool closed_by_server(tcp::socket& s, std::chrono::milliseconds wait) {
        const auto deadline = std::chrono::steady_clock::now() + wait;
        s.non_blocking(true);
        char byte;
        while (std::chrono::steady_clock::now() < deadline) {
            boost::system::error_code ec;
            s.read_some(asio::buffer(&byte, 1), ec);
            if (ec == asio::error::would_block) {
                std::this_thread::sleep_for(20ms);
                continue;
            }
            if (!ec)
                continue;  // what the server sent (a 101 response): read on
            return ec == asio::error::eof || ec == asio::error::connection_reset;
        }
        return false;
    }
};

TEST_F(Lockout, IdleDrippingAndSilentUpgradedConnectionsDoNotLockOutANewClient) {
    ServerConfig config = base_config();
    config.max_connections = 40;  // fewer slots than the attack below, as 256 are to 255
    auto& s = server(config);
    asio::io_context io;
    std::vector<std::unique_ptr<tcp::socket>> attack;
    // 150 connections from 50 addresses, 3 each: a third send nothing, a third start an HTTP
    // request and stop, a third upgrade to WebSocket and never say hello.
    for (int i = 0; i < 150; ++i) {
        const std::string from = fmt::format("127.0.1.{}", 2 + (i % 50));
        auto sock = raw(io, s.port, from);
        boost::system::error_code ec;
        if (i % 3 == 1) {
            asio::write(*sock, asio::buffer(std::string("GET /v1 HTTP/1.1\r\nHost: x\r\n")), ec);
        } else if (i % 3 == 2) {
            const std::string upgrade =
                "GET /v1 HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\n"
                "Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
                "Sec-WebSocket-Version: 13\r\n\r\n";
            asio::write(*sock, asio::buffer(upgrade), ec);
        }
        attack.push_back(std::move(sock));
    }
    std::this_thread::sleep_for(200ms);
    // A new client gets in, authenticates and renders; /healthz answers.
    const auto [status, body] = http_get(s.port, "/healthz");
    EXPECT_EQ(status, 200) << body;
    auto& c = connect(s);
    start(c);
    send(c, {{"type", "render"}, {"seq", 2}});
    auto f = next_frame(c, 60s);
    ASSERT_TRUE(f) << "a new client was locked out";
    EXPECT_EQ(f->header.width, 40u);
    // At most max_pending of the attack's connections are still held.
    int open = 0;
    for (auto& a : attack)
        open += closed_by_server(*a, 10ms) ? 0 : 1;
    EXPECT_LE(open, static_cast<int>(config.max_pending));
}

TEST_F(Lockout, OneAddressMayHoldOnlyItsShareOfUnauthenticatedConnections) {
    ServerConfig config = base_config();
    config.max_pending_per_address = 4;
    config.http_timeout = 600ms;
    config.hello_timeout = 600ms;
    auto& s = server(config);
    asio::io_context io;
    std::vector<std::unique_ptr<tcp::socket>> same;
    for (int i = 0; i < 4; ++i)
        same.push_back(raw(io, s.port, "127.0.0.77"));
    std::this_thread::sleep_for(100ms);
    auto fifth = raw(io, s.port, "127.0.0.77");
    EXPECT_TRUE(closed_by_server(*fifth, 2s)) << "a fifth one from the same address was kept";
    // Another address is not affected.
    auto other = raw(io, s.port, "127.0.0.78");
    EXPECT_FALSE(closed_by_server(*other, 200ms));
    // Silent connections are closed after the (here shortened) time allowed before the upgrade.
    for (auto& c : same)
        EXPECT_TRUE(closed_by_server(*c, 5s));
    // Then the address may connect again.
    auto again = raw(io, s.port, "127.0.0.77");
    EXPECT_FALSE(closed_by_server(*again, 200ms));
}

}  // namespace
}  // namespace tc
