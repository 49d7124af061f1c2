// The closed-form solver and FA on known tensors (the numerics issue adds the extreme cases).
#include "raycast/tensor_math.hpp"
#include "raycast/tensor_solvers.hpp"

#include <gtest/gtest.h>

#include <limits>
#include <random>

#include <glm/gtc/quaternion.hpp>

namespace tc {
namespace {

Tensor6<double> rotate(const glm::dmat3& r, const glm::dvec3& l) {
    const glm::dmat3 d = r * glm::dmat3(l.x, 0, 0, 0, l.y, 0, 0, 0, l.z) * glm::transpose(r);
    return {d[0][0], d[1][0], d[2][0], d[1][1], d[2][1], d[2][2]};
}

TEST(TensorMath, FaOfKnownTensors) {
    EXPECT_EQ(fractional_anisotropy(isotropic_tensor(1e-3)), 0.0);
    EXPECT_EQ(fractional_anisotropy(Tensor6<double>{}), 0.0);
    EXPECT_NEAR(fractional_anisotropy(Tensor6<double>{1, 0, 0, 0, 0, 0}), 1.0, 1e-12);
    // (1.7, 0.3, 0.3): FA = sqrt(1/2) * sqrt(2 * 1.4^2) / sqrt(1.7^2 + 2 * 0.3^2) = 0.8
    EXPECT_NEAR(fractional_anisotropy(Tensor6<double>{1.7, 0, 0, 0.3, 0, 0.3}), 0.8, 1e-3);
}

TEST(TensorMath, FaHoldsAtEveryScaleAndForNonFiniteInput) {
    for (float s : {1e-30f, 1e-19f, 1e-3f, 1.0f, 1e19f, 1e30f}) {
        const Tensor6<float> t{1.7f * s, 0, 0, 0.3f * s, 0, 0.3f * s};
        // FA of (1.7, 0.3, 0.3) is 0.799022; the squares alone would under- or overflow.
        EXPECT_NEAR(fractional_anisotropy(t), 0.799022f, 2e-6f) << s;
    }
    const float nan = std::numeric_limits<float>::quiet_NaN();
    const float inf = std::numeric_limits<float>::infinity();
    EXPECT_EQ(fractional_anisotropy(Tensor6<float>{nan, 0, 0, 1, 0, 1}), 0.0f);
    EXPECT_EQ(fractional_anisotropy(Tensor6<float>{1, inf, 0, 1, 0, 1}), 0.0f);
}

TEST(TensorMath, ClosedFormMatchesRotatedDiagonalTensors) {
    std::mt19937 rng(7);
    std::normal_distribution<double> n(0.0, 1.0);
    for (int i = 0; i < 2000; ++i) {
        const glm::dquat q = glm::normalize(glm::dquat(n(rng), n(rng), n(rng), n(rng)));
        const glm::dmat3 r = glm::mat3_cast(q);
        const glm::dvec3 l{1.7e-3, 0.5e-3 + 0.4e-3 * (i % 3), 0.2e-3};
        const auto e = eigen_robust(rotate(r, l));
        EXPECT_NEAR(e.values.x, l.x, 1e-12);
        EXPECT_NEAR(e.values.y, l.y, 1e-12);
        EXPECT_NEAR(e.values.z, l.z, 1e-12);
        EXPECT_GT(std::abs(glm::dot(e.e1, r[0])), 1.0 - 1e-9);
        EXPECT_NEAR(glm::length(e.e1), 1.0, 1e-12);
    }
}

TEST(TensorMath, IsotropicAndZeroGiveFiniteResults) {
    for (const auto& t : {isotropic_tensor(2e-3), Tensor6<double>{}}) {
        const auto e = eigen_robust(t);
        EXPECT_TRUE(std::isfinite(e.values.x) && std::isfinite(e.e1.x));
        EXPECT_EQ(e.values.x, e.values.z);
        EXPECT_NEAR(glm::length(e.e1), 1.0, 1e-12);
    }
    const auto f = eigen_robust(Tensor6<float>{1.7e-3f, 0, 0, 0.3e-3f, 0, 0.3e-3f});
    EXPECT_GT(std::abs(f.e1.x), 0.9999f);
}

}  // namespace
}  // namespace tc
