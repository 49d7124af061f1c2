#include "raycast/occupancy.hpp"

#include <gtest/gtest.h>

#include <cmath>
#include <random>

#include "raycast/cpu_raycast.hpp"

namespace tc {
namespace {

using protocol::Measure;

// A small volume of random positive semi-definite tensors (R diag(l) R^T), with a zero region
// and an isotropic one, so blocks see every kind of voxel.
TensorVolume random_volume(std::uint32_t seed) {
    TensorVolume v;
    v.grid = centred_grid({19, 13, 11}, 2.0);
    v.components.resize(v.grid.voxel_count() * 6);
    std::mt19937 rng(seed);
    std::uniform_real_distribution<double> u(0.0, 1.0);
    for (std::size_t i = 0; i < v.grid.voxel_count(); ++i) {
        const double kind = u(rng);
        Tensor6<float> t{0, 0, 0, 0, 0, 0};
        if (kind < 0.15) {
            // zero
        } else if (kind < 0.3) {
            const float d = static_cast<float>(1e-3 * (0.5 + u(rng)));
            t = {d, 0, 0, d, 0, d};
        } else {
            const glm::dvec3 l(1e-3 * (0.2 + 2 * u(rng)), 1e-3 * (0.1 + u(rng)), 1e-3 * u(rng));
            // A random rotation from a random unit quaternion.
            glm::dvec4 q(u(rng) - 0.5, u(rng) - 0.5, u(rng) - 0.5, u(rng) - 0.5);
            q /= glm::length(q);
            const double w = q.w, x = q.x, y = q.y, z = q.z;
            const glm::dmat3 r(1 - 2 * (y * y + z * z), 2 * (x * y + z * w), 2 * (x * z - y * w),
                               2 * (x * y - z * w), 1 - 2 * (x * x + z * z), 2 * (y * z + x * w),
                               2 * (x * z + y * w), 2 * (y * z - x * w), 1 - 2 * (x * x + y * y));
            const glm::dmat3 m =
                r * glm::dmat3(l.x, 0, 0, 0, l.y, 0, 0, 0, l.z) * glm::transpose(r);
            t = {static_cast<float>(m[0][0]), static_cast<float>(m[1][0]),
                 static_cast<float>(m[2][0]), static_cast<float>(m[1][1]),
                 static_cast<float>(m[2][1]), static_cast<float>(m[2][2])};
        }
        v.set(i, t);
    }
    return v;
}

const float* block_of(const BlockBounds& b, const glm::ivec3& dims, const glm::dvec3& tex,
                      int block) {
    glm::ivec3 c(glm::floor(tex * glm::dvec3(dims) / static_cast<double>(block)));
    c = glm::clamp(c, glm::ivec3(0), b.blocks - 1);
    return &b.values[((static_cast<std::size_t>(c.z) * b.blocks.y + c.y) * b.blocks.x + c.x) * 4];
}

// Every trilinearly interpolated sample lies within its block's bounds: that is what makes
// skipping a block whose bounds map to zero opacity leave the image unchanged.
TEST(Occupancy, InterpolatedMeasuresStayWithinTheirBlocksBounds) {
    const TensorVolume v = random_volume(7);
    std::mt19937 rng(11);
    std::uniform_real_distribution<double> u(0.0, 1.0);
    for (Measure m :
         {Measure::fa, Measure::ra, Measure::cl, Measure::cp, Measure::cs, Measure::md}) {
        const BlockBounds b = dti_block_bounds(v, m, 4);
        ASSERT_EQ(b.blocks, glm::ivec3(5, 4, 3));
        int bounded = 0;
        for (int s = 0; s < 20000; ++s) {
            const glm::dvec3 tex(u(rng), u(rng), u(rng));
            const Tensor6<double> t = sample_tensor(v, tex);
            const double value = dti_measure(t, m);
            const double fa = dti_measure(t, Measure::fa);
            const float* bb = block_of(b, v.grid.dims, tex, 4);
            ASSERT_LE(bb[0], value) << to_string(m) << " at sample " << s;
            ASSERT_GE(bb[1], value) << to_string(m) << " at sample " << s;
            ASSERT_GE(bb[2], fa) << "FA upper bound at sample " << s;
            bounded += bb[1] < kUnbounded;
        }
        EXPECT_EQ(bounded, 20000) << "every voxel here is positive semi-definite";
    }
}

TEST(Occupancy, IsotropicAndZeroBlocksHaveTightFaBounds) {
    TensorVolume v;
    v.grid = centred_grid({16, 8, 8}, 1.0);
    v.components.assign(v.grid.voxel_count() * 6, 0.0f);
    for (int k = 0; k < 8; ++k)
        for (int j = 0; j < 8; ++j)
            for (int i = 8; i < 16; ++i)
                v.set(v.grid.index(i, j, k), {1e-3f, 0, 0, 1e-3f, 0, 1e-3f});
    const BlockBounds b = dti_block_bounds(v, Measure::fa, 8);
    ASSERT_EQ(b.blocks, glm::ivec3(2, 1, 1));
    // Zero block and isotropic block: FA is 0 everywhere; only the margin remains.
    for (int blk = 0; blk < 2; ++blk) {
        EXPECT_LE(b.values[blk * 4 + 1], 0.011f);
        EXPECT_LE(b.values[blk * 4 + 2], 0.011f);
    }
}

TEST(Occupancy, AnIndefiniteVoxelMakesItsBlocksUnbounded) {
    TensorVolume v;
    v.grid = centred_grid({8, 8, 8}, 1.0);
    v.components.assign(v.grid.voxel_count() * 6, 0.0f);
    for (std::size_t i = 0; i < v.grid.voxel_count(); ++i)
        v.set(i, {1e-3f, 0, 0, 1e-3f, 0, 1e-3f});
    v.set(v.grid.index(3, 3, 3), {1e-3f, 0, 0, 1e-3f, 0, -1e-5f});  // a negative eigenvalue
    for (Measure m : {Measure::ra, Measure::cl, Measure::cp, Measure::cs}) {
        const BlockBounds b = dti_block_bounds(v, m, 8);
        EXPECT_LE(b.values[0], -kUnbounded) << to_string(m);
        EXPECT_GE(b.values[1], kUnbounded) << to_string(m);
    }
    // FA from the invariants needs only a positive trace: still bounded.
    EXPECT_LT(dti_block_bounds(v, Measure::fa, 8).values[1], 1.0f);
}

TEST(Occupancy, MriIntensityAndGradientBoundsHoldForInterpolatedSamples) {
    ScalarVolume v;
    v.grid = centred_grid({17, 12, 10}, 1.5);
    v.values.resize(v.grid.voxel_count());
    std::mt19937 rng(5);
    std::uniform_real_distribution<float> u(0.0f, 1.0f);
    for (auto& x : v.values)
        x = 100.0f + 400.0f * u(rng);
    v.values[7] = std::numeric_limits<float>::quiet_NaN();  // counts as the minimum
    const BlockBounds b = mri_block_bounds(v, 4);
    const std::vector<float> g = mri_gradients(v);
    float lo = 0, range = 1;
    mri_value_range(v, lo, range);
    std::uniform_real_distribution<double> ud(0.0, 1.0);
    const glm::ivec3 n = v.grid.dims;
    for (int s = 0; s < 20000; ++s) {
        const glm::dvec3 tex(ud(rng), ud(rng), ud(rng));
        // Trilinear as GL_LINEAR with clamp-to-edge.
        const glm::dvec3 p = tex * glm::dvec3(n) - 0.5;
        const glm::dvec3 f = glm::floor(p), w = p - f;
        double value = 0.0, glen = 0.0;
        for (int c = 0; c < 8; ++c) {
            const glm::ivec3 o{c & 1, (c >> 1) & 1, (c >> 2) & 1};
            const glm::ivec3 ijk = glm::clamp(glm::ivec3(f) + o, glm::ivec3(0), n - 1);
            const double wt = (o.x ? w.x : 1 - w.x) * (o.y ? w.y : 1 - w.y) * (o.z ? w.z : 1 - w.z);
            const std::size_t i = v.grid.index(ijk.x, ijk.y, ijk.z);
            const float x = std::isfinite(v.values[i]) ? v.values[i] : lo;
            value += wt * (x - lo) / range;
            glen += wt * g[i * 4 + 3];
        }
        const float* bb = block_of(b, n, tex, 4);
        ASSERT_LE(bb[0], value);
        ASSERT_GE(bb[1], value);
        ASSERT_LE(bb[2], glen);
        ASSERT_GE(bb[3], glen);
    }
}

}  // namespace
}  // namespace tc
