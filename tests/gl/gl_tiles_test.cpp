// Frames in tiles (RenderService renders a costly frame in bands between other clients' frames)
// and faults in a frame. A region is a scissored draw of the same rays, so a frame assembled from
// bands must equal the frame rendered whole, bit for bit (tolerance 0: any difference is a bug,
// not rounding), with every feature that reads neighbouring state: jitter (per pixel), the lens
// (per pixel, from the whole viewport), importance compositing (two passes), MRI shading.
// A GL error left pending by someone else fails that frame with a message; the next frame is
// good again.
#include <gtest/gtest.h>

#include <algorithm>
#include <array>
#include <cstdint>
#include <vector>

#include "gl/gl.hpp"

#include "gl/gl_world.hpp"
#include "gl/renderer.hpp"
#include "raycast/camera.hpp"

namespace tc::gl {
namespace {

using protocol::Camera;
using protocol::Scene;
using testing::world;

Camera oblique() {
    Camera c;
    c.eye = {150, 200, 120};
    c.target = {0, 0, 0};
    c.up = {0, 0, 1};
    c.fov_deg = 35.0f;
    return c;
}

Scene rich_scene(int width, int height) {
    Scene s;
    s.viewport = {width, height};
    s.quality.jitter = true;
    s.mri.enabled = true;
    s.mri.transfer.opacity = protocol::Curve{{{0.3f, 0.0f}, {0.8f, 0.05f}, {1.0f, 0.12f}}};
    s.mri.shading.enabled = true;
    s.compositing = protocol::Compositing::importance;
    s.importance_strength = 0.8f;
    s.lens.enabled = true;
    s.lens.centre = {0.45f, 0.55f};
    s.lens.radius = 0.25f;
    s.lens.edge = 0.05f;
    return s;
}

/// The frame assembled from regions of `band` rows (and, for the second half, two columns).
Image in_bands(const Scene& s, const Camera& c, int band) {
    Image out;
    out.width = s.viewport.width;
    out.height = s.viewport.height;
    out.rgba.assign(static_cast<std::size_t>(out.width) * out.height * 4, 0);
    const int half = out.width / 2;
    for (int y = 0; y < out.height; y += band) {
        const int h = std::min(band, out.height - y);
        const std::array<std::array<int, 4>, 2> parts{
            std::array<int, 4>{0, y, half, h}, std::array<int, 4>{half, y, out.width - half, h}};
        for (const auto& r : parts) {
            auto img = world().renderer->render(*world().dataset, s, c, nullptr, r);
            EXPECT_TRUE(img) << img.error();
            if (!img)
                return out;
            EXPECT_EQ(img->width, r[2]);
            EXPECT_EQ(img->height, r[3]);
            for (int row = 0; row < r[3]; ++row) {
                std::copy_n(
                    &img->rgba[static_cast<std::size_t>(row) * r[2] * 4], r[2] * 4,
                    &out.rgba[(static_cast<std::size_t>(r[1] + row) * out.width + r[0]) * 4]);
            }
        }
    }
    return out;
}

TEST(GlTiles, AFrameInBandsIsTheFrameRenderedWhole) {
    REQUIRE_GL();
    for (const Scene& s : {rich_scene(150, 113), [] {
                               Scene d;  // DTI only, the default quality
                               d.viewport = {97, 64};
                               return d;
                           }()}) {
        auto whole = world().renderer->render(*world().dataset, s, oblique());
        ASSERT_TRUE(whole) << whole.error();
        for (int band : {5, 40}) {
            const Image parts = in_bands(s, oblique(), band);
            ASSERT_EQ(parts.rgba.size(), whole->rgba.size());
            std::size_t differing = 0;
            for (std::size_t i = 0; i < parts.rgba.size(); ++i)
                differing += parts.rgba[i] != whole->rgba[i] ? 1 : 0;
            EXPECT_EQ(differing, 0u)
                << "bands of " << band << " rows, " << s.viewport.width << "x" << s.viewport.height;
        }
    }
}

TEST(GlTiles, RegionsAreCheckedAndNeedFullResolution) {
    REQUIRE_GL();
    Scene s = rich_scene(64, 64);
    auto outside = world().renderer->render(*world().dataset, s, oblique(), nullptr,
                                            std::array<int, 4>{60, 0, 8, 8});
    ASSERT_FALSE(outside);
    EXPECT_NE(outside.error().find("not inside"), std::string::npos) << outside.error();
    s.quality.resolution_scale = 0.5f;
    auto scaled = world().renderer->render(*world().dataset, s, oblique(), nullptr,
                                           std::array<int, 4>{0, 0, 8, 8});
    ASSERT_FALSE(scaled);
    EXPECT_NE(scaled.error().find("resolution_scale"), std::string::npos) << scaled.error();
}

TEST(GlFaults, AGlErrorInAFrameFailsThatFrameOnly) {
    REQUIRE_GL();
    const Scene s = rich_scene(48, 48);
    auto good = world().renderer->render(*world().dataset, s, oblique());
    ASSERT_TRUE(good) << good.error();
    // An injected failure: a GL call that is an error (an invalid enum) just before the frame,
    // as a broken driver call or another component's bug would leave it.
    glEnable(0xFFFF);
    auto bad = world().renderer->render(*world().dataset, s, oblique());
    ASSERT_FALSE(bad) << "a frame with a GL error was delivered as good";
    EXPECT_NE(bad.error().find("GL error"), std::string::npos) << bad.error();
    auto again = world().renderer->render(*world().dataset, s, oblique());
    ASSERT_TRUE(again) << again.error();
    EXPECT_EQ(again->rgba, good->rgba);
}

}  // namespace
}  // namespace tc::gl
