// Frame readback: the synchronous read and the read through pixel pack buffers give the same
// bytes, at odd sizes, across size changes and through the reduced-resolution blit; the
// backend's automatic choice measures both.
#include <gtest/gtest.h>

#include <cstdio>
#include <string>
#include <utility>
#include <vector>

#include "gl/gl_backend.hpp"
#include "gl/gl_world.hpp"
#include "gl/renderer.hpp"

namespace tc::gl {
namespace {

using testing::world;

/// Sets the shared renderer's readback mode for one scope (other tests expect sync).
class ModeScope {
  public:
    ModeScope() : saved_(world().renderer->readback()) {}
    ~ModeScope() { world().renderer->set_readback(saved_); }
    ModeScope(const ModeScope&) = delete;
    ModeScope& operator=(const ModeScope&) = delete;

  private:
    Readback saved_;
};

protocol::Camera oblique() {
    protocol::Camera c;
    c.eye = {220, 260, 180};
    c.target = {0, 0, 0};
    c.up = {0, 0, 1};
    c.fov_deg = 35.0f;
    return c;
}

Image render_with(Readback mode, const protocol::Scene& s, FrameTimings* t = nullptr) {
    world().renderer->set_readback(mode);
    auto img = world().renderer->render(*world().dataset, s, oblique(), t);
    EXPECT_TRUE(img) << to_string(mode) << ": " << (img ? "" : img.error());
    return img ? std::move(*img) : Image{};
}

/// Pixels that differ from the top-left one: the image is not a flat fill.
int varied_pixels(const Image& img) {
    int n = 0;
    for (int y = 0; y < img.height; ++y) {
        for (int x = 0; x < img.width; ++x) {
            const auto* p = img.pixel(x, y);
            const auto* q = img.pixel(0, 0);
            n += p[0] != q[0] || p[1] != q[1] || p[2] != q[2] || p[3] != q[3];
        }
    }
    return n;
}

TEST(GlReadback, SyncAndPboGiveByteIdenticalImagesAtEverySize) {
    REQUIRE_GL();
    ModeScope scope;
    // Odd sizes, a single pixel and row, and sizes that change from frame to frame (the pack
    // buffer is remade, then reused when a size repeats).
    const std::vector<std::pair<int, int>> sizes = {{317, 211}, {64, 48},   {1, 1},     {317, 1},
                                                    {1, 211},   {317, 211}, {256, 256}, {257, 255}};
    for (const auto& [w, h] : sizes) {
        SCOPED_TRACE(::testing::Message() << w << "x" << h);
        protocol::Scene s;
        s.viewport = {w, h};
        s.quality.jitter = false;  // the same frame twice
        FrameTimings ts, tp;
        const Image sync = render_with(Readback::sync, s, &ts);
        const Image pbo = render_with(Readback::pbo, s, &tp);
        ASSERT_EQ(sync.width, w);
        ASSERT_EQ(sync.height, h);
        ASSERT_EQ(pbo.width, w);
        ASSERT_EQ(pbo.height, h);
        ASSERT_EQ(sync.rgba.size(), static_cast<std::size_t>(w) * h * 4);
        EXPECT_TRUE(sync.rgba == pbo.rgba);
        EXPECT_GT(ts.readback_ms, 0.0);
        EXPECT_GT(tp.readback_ms, 0.0);
        if (w * h > 1000) {
            EXPECT_GT(varied_pixels(sync), w * h / 50);  // the phantom is in the picture
        }
    }
}

TEST(GlReadback, PboMatchesSyncThroughTheReducedResolutionBlit) {
    REQUIRE_GL();
    ModeScope scope;
    protocol::Scene s;
    s.viewport = {317, 211};
    s.quality.jitter = false;
    s.quality.resolution_scale = 0.5f;  // rendered at 158x105, blitted to 317x211, read there
    const Image sync = render_with(Readback::sync, s);
    const Image pbo = render_with(Readback::pbo, s);
    ASSERT_EQ(pbo.width, 317);
    ASSERT_EQ(pbo.height, 211);
    EXPECT_TRUE(sync.rgba == pbo.rgba);
    EXPECT_GT(varied_pixels(sync), 317 * 211 / 50);
}

TEST(GlReadback, PboFramesInARowStayCorrectAndLeaveNoPackBufferBound) {
    REQUIRE_GL();
    ModeScope scope;
    protocol::Scene s;
    s.viewport = {200, 150};
    s.quality.jitter = false;
    const Image reference = render_with(Readback::sync, s);
    for (int i = 0; i < 3; ++i) {
        const Image pbo = render_with(Readback::pbo, s);
        EXPECT_TRUE(pbo.rgba == reference.rgba) << "frame " << i;
    }
    GLint bound = -1;
    glGetIntegerv(GL_PIXEL_PACK_BUFFER_BINDING, &bound);
    EXPECT_EQ(bound, 0);
}

TEST(GlReadback, BothModesReadAKnownPatternExactly) {
    REQUIRE_GL();
    for (const auto& [w, h] : std::vector<std::pair<int, int>>{{317, 211}, {1024, 768}, {3, 1}}) {
        auto target = make_readback_target(w, h);
        ASSERT_TRUE(target) << target.error();
        for (Readback mode : {Readback::sync, Readback::pbo}) {
            SCOPED_TRACE(::testing::Message() << w << "x" << h << " " << to_string(mode));
            auto img = world().renderer->read_pixels(target->framebuffer.name(), w, h, mode);
            ASSERT_TRUE(img) << img.error();
            int wrong = 0;
            for (int y = 0; y < h; ++y) {
                for (int x = 0; x < w; ++x) {
                    for (int c = 0; c < 4; ++c)
                        wrong += img->pixel(x, y)[c] != readback_pattern(x, y, c);
                }
            }
            EXPECT_EQ(wrong, 0);
        }
    }
}

TEST(GlReadback, AutomaticMeasuresBothModesAndPicksTheFaster) {
    REQUIRE_GL();
    ModeScope scope;
    const ReadbackReport r = choose_readback(*world().renderer, ReadbackChoice::automatic);
    ASSERT_TRUE(r.measured) << r.failure;
    const ReadbackMeasurement& m = *r.measured;
    EXPECT_EQ(m.width, kReadbackProbeWidth);
    EXPECT_EQ(m.height, kReadbackProbeHeight);
    EXPECT_GT(m.repetitions, 0);
    EXPECT_GT(m.sync_ms, 0.0);
    EXPECT_GT(m.pbo_ms, 0.0);
    EXPECT_EQ(r.chosen, m.sync_ms <= m.pbo_ms ? Readback::sync : Readback::pbo);
    EXPECT_EQ(world().renderer->readback(), r.chosen);
    const std::string line = r.summary();
    EXPECT_NE(line.find("sync "), std::string::npos) << line;
    EXPECT_NE(line.find("pbo "), std::string::npos) << line;
    EXPECT_NE(line.find("at 1024x768 -> " + std::string(to_string(r.chosen))), std::string::npos)
        << line;
    std::printf("readback: %s\n", line.c_str());
}

TEST(GlReadback, AnExplicitChoiceIsTakenWithoutMeasuring) {
    REQUIRE_GL();
    ModeScope scope;
    for (auto [choice, mode] : {std::pair{ReadbackChoice::pbo, Readback::pbo},
                                std::pair{ReadbackChoice::sync, Readback::sync}}) {
        const ReadbackReport r = choose_readback(*world().renderer, choice);
        EXPECT_EQ(r.chosen, mode);
        EXPECT_FALSE(r.measured);
        EXPECT_EQ(world().renderer->readback(), mode);
        EXPECT_EQ(r.summary(), std::string(to_string(mode)) + " (requested)");
    }
}

TEST(GlReadback, OptionValuesParse) {
    EXPECT_EQ(readback_from_string("auto"), ReadbackChoice::automatic);
    EXPECT_EQ(readback_from_string("sync"), ReadbackChoice::sync);
    EXPECT_EQ(readback_from_string("pbo"), ReadbackChoice::pbo);
    for (const char* bad : {"", "PBO", "automatic", "async", "sync "})
        EXPECT_EQ(readback_from_string(bad), std::nullopt) << bad;
    for (auto c : {ReadbackChoice::automatic, ReadbackChoice::sync, ReadbackChoice::pbo})
        EXPECT_EQ(readback_from_string(to_string(c)), c);
}

}  // namespace
}  // namespace tc::gl
