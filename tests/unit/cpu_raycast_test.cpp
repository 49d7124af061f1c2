#include "core/cpu_raycast.hpp"

#include <gtest/gtest.h>

#include "core/phantom.hpp"

namespace tc {
namespace {

TEST(CpuRaycast, TrilinearSamplingHitsVoxelCentresAndInterpolatesLinearly) {
    TensorVolume v;
    v.grid = centred_grid({2, 2, 2}, 1.0);
    v.components.assign(8 * 6, 0.0f);
    for (std::size_t i = 0; i < 8; ++i)
        v.components[i * 6] = static_cast<float>(i);  // xx = index
    const glm::dvec3 centre000 = (glm::dvec3(0.0) + 0.5) / 2.0;
    EXPECT_DOUBLE_EQ(sample_tensor(v, centre000).xx, 0.0);
    EXPECT_DOUBLE_EQ(sample_tensor(v, glm::dvec3(0.75, 0.25, 0.25)).xx, 1.0);
    EXPECT_DOUBLE_EQ(sample_tensor(v, glm::dvec3(0.5, 0.25, 0.25)).xx, 0.5);
    EXPECT_DOUBLE_EQ(sample_tensor(v, glm::dvec3(0.5)).xx, 3.5);              // mean of 0..7
    EXPECT_DOUBLE_EQ(sample_tensor(v, glm::dvec3(0.0, 0.25, 0.25)).xx, 0.0);  // clamp to edge
}

TEST(CpuRaycast, ViewAwayFromTheVolumeIsBackground) {
    PhantomParams small;
    small.dims = {16, 20, 14};
    small.spacing_mm = 10.0;
    const Phantom p = make_phantom(small);
    protocol::Scene s;
    s.viewport = {24, 16};
    s.background = {0.2f, 0.4f, 0.6f, 1.0f};
    protocol::Camera away;
    away.eye = {0, 0, 500};
    away.target = {0, 0, 1000};
    away.up = {0, 1, 0};
    const Image img = render_reference(p.dti, s, away);
    for (int y = 0; y < img.height; ++y) {
        for (int x = 0; x < img.width; ++x) {
            const auto* px = img.pixel(x, y);
            ASSERT_EQ(px[0], 51);
            ASSERT_EQ(px[1], 102);
            ASSERT_EQ(px[2], 153);
            ASSERT_EQ(px[3], 255);
        }
    }
}

TEST(CpuRaycast, OpacityRampIsClampedLinear) {
    const protocol::FaRamp r{0.2f, 0.6f, 0.5f};
    EXPECT_DOUBLE_EQ(fa_ramp_opacity(0.1, r), 0.0);
    EXPECT_NEAR(fa_ramp_opacity(0.4, r), 0.25, 1e-7);
    EXPECT_DOUBLE_EQ(fa_ramp_opacity(0.9, r), 0.5);
}

}  // namespace
}  // namespace tc
