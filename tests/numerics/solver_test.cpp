// The eigen-solvers at the extremes (CTest label `numerics`), judged by the double-precision
// Jacobi reference on the same (rounded) input. Prints the worst error per class and solver.
#include <gtest/gtest.h>

#include <cstdio>
#include <functional>
#include <map>
#include <random>
#include <string>
#include <vector>

#include <glm/gtc/quaternion.hpp>

#include "numerics/cases.hpp"
#include "raycast/tensor_solvers.hpp"

namespace tc {
namespace {

struct Worst {
    double eig = 0, angle = 0, fa = 0;
    double angle_in_eps_per_gap = 0;  // angle * gap / epsilon of the precision
    int nonfinite = 0, invalid = 0, n = 0;
};

/// Errors of one solver on one case against Jacobi on the identical input.
template <class T, class Solver>
void measure(const Tensor6<double>& exact, Solver solve, Worst& w, double separated_gap) {
    const Tensor6<T> in = cast_tensor<T>(exact);
    const Tensor6<double> as_given{in.xx, in.xy, in.xz, in.yy, in.yz, in.zz};
    const JacobiResult ref = eigen_jacobi(as_given);
    const EigenResult<T> got = solve(in);
    ++w.n;
    const bool finite = std::isfinite(got.values.x) && std::isfinite(got.values.y) &&
                        std::isfinite(got.values.z) && std::isfinite(got.e1.x) &&
                        std::isfinite(got.e1.y) && std::isfinite(got.e1.z);
    if (!finite) {
        ++w.nonfinite;
    } else if (!got.valid) {
        ++w.invalid;
    }
    if (!finite || !got.valid)
        return;
    const double big =
        std::max({std::abs(ref.values.x), std::abs(ref.values.y), std::abs(ref.values.z)});
    if (big > 0) {
        for (int i = 0; i < 3; ++i) {
            w.eig = std::max(w.eig, std::abs(double(got.values[i]) - ref.values[i]) / big);
        }
        const double gap = (ref.values.x - ref.values.y) / big;
        if (gap > separated_gap) {
            // atan2(|a x b|, |a.b|) is accurate for tiny angles, where acos(a.b) is not.
            const glm::dvec3 e(got.e1);
            const double ang = std::atan2(glm::length(glm::cross(e, ref.vectors[0])),
                                          std::abs(glm::dot(e, ref.vectors[0])));
            w.angle = std::max(w.angle, ang);
            w.angle_in_eps_per_gap =
                std::max(w.angle_in_eps_per_gap, ang * gap / std::numeric_limits<T>::epsilon());
        }
    }
    w.fa = std::max(
        w.fa, std::abs(double(anisotropy(glm::dvec3(got.values)).fa) - anisotropy(ref.values).fa));
}

TEST(Numerics, JacobiReproducesConstructedSpectra) {
    std::mt19937 rng(1);
    std::normal_distribution<double> n(0.0, 1.0);
    for (int i = 0; i < 500; ++i) {
        const glm::dmat3 r =
            glm::mat3_cast(glm::normalize(glm::dquat(n(rng), n(rng), n(rng), n(rng))));
        const glm::dvec3 l{1.7 + 0.1 * n(rng), 0.5, -0.2};
        const JacobiResult j = eigen_jacobi(compose(r, l));
        ASSERT_TRUE(j.valid);
        EXPECT_LT(j.sweeps, 12);
        for (int k = 0; k < 3; ++k)
            EXPECT_NEAR(j.values[k], l[k], 1e-14);
        EXPECT_GT(std::abs(glm::dot(j.vectors[0], r[0])), 1.0 - 1e-14);
        EXPECT_NEAR(glm::dot(j.vectors[0], j.vectors[1]), 0.0, 1e-14);
    }
}

TEST(Numerics, NonFiniteInputIsInvalidNeverNaN) {
    const double nan = std::numeric_limits<double>::quiet_NaN();
    const double inf = std::numeric_limits<double>::infinity();
    for (const Tensor6<double>& t :
         {Tensor6<double>{nan, 0, 0, 1, 0, 1}, Tensor6<double>{1, inf, 0, 1, 0, 1},
          Tensor6<double>{1, 0, 0, 1, 0, -inf}}) {
        const auto d = eigen_robust(t);
        EXPECT_FALSE(d.valid);
        EXPECT_TRUE(std::isfinite(d.values.x) && std::isfinite(d.e1.x));
        const auto f = eigen_robust(cast_tensor<float>(t));
        EXPECT_FALSE(f.valid);
        EXPECT_TRUE(std::isfinite(f.values.x) && std::isfinite(f.e1.x));
        EXPECT_FALSE(eigen_jacobi(t).valid);
    }
}

TEST(Numerics, DenormalComponentsStayFinite) {
    const float tiny = std::numeric_limits<float>::denorm_min() * 64.0f;  // ~9e-44
    const Tensor6<float> t{3 * tiny, tiny, 0, 2 * tiny, 0, tiny};
    const auto r = eigen_robust(t);
    ASSERT_TRUE(r.valid);
    EXPECT_TRUE(std::isfinite(r.values.x) && std::isfinite(r.e1.x));
    EXPECT_NEAR(glm::length(r.e1), 1.0f, 1e-6f);
    EXPECT_GT(r.values.x, 0.0f);
}

TEST(Numerics, SolversAtTheExtremes) {
    const auto cases = make_cases();
    using Table = std::map<std::string, Worst>;
    Table robust_f, robust_d, hasan_f, hasan_d;
    for (const auto& c : cases) {
        measure<float>(
            c.tensor, [](const auto& t) { return eigen_robust(t); }, robust_f[c.klass], 1e-3);
        measure<double>(
            c.tensor, [](const auto& t) { return eigen_robust(t); }, robust_d[c.klass], 1e-6);
        measure<float>(
            c.tensor, [](const auto& t) { return eigen_hasan(t); }, hasan_f[c.klass], 1e-3);
        measure<double>(
            c.tensor, [](const auto& t) { return eigen_hasan(t); }, hasan_d[c.klass], 1e-6);
    }
    std::printf("%-18s | %-44s | %-44s | %-26s | %-26s\n", "class",
                "robust float: eig, angle (rad, eps/gap), FA", "robust double: same",
                "hasan float: eig / failed", "hasan double: eig / failed");
    for (const auto& [k, rf] : robust_f) {
        const auto& rd = robust_d[k];
        const auto& hf = hasan_f[k];
        const auto& hd = hasan_d[k];
        std::printf(
            "%-18s | %8.1e %8.1e %5.2f %8.1e | %8.1e %8.1e %5.2f %8.1e | %9.2e %3d/%-4d     | "
            "%9.2e %3d/%-4d\n",
            k.c_str(), rf.eig, rf.angle, rf.angle_in_eps_per_gap, rf.fa, rd.eig, rd.angle,
            rd.angle_in_eps_per_gap, rd.fa, hf.eig, hf.invalid + hf.nonfinite, hf.n, hd.eig,
            hd.invalid + hd.nonfinite, hd.n);
        // The robust solver: never a non-finite number, never invalid for finite input, and
        // the bounds stated in docs/numerics.md (measured worst case, then a margin
        // of about 4x): eigenvalues within 5e-6 (float) / 5e-15 (double) of the largest
        // |eigenvalue|, FA within the same, and the major eigenvector within 16 eps / gap
        // radians wherever (l1 - l2) / |l|max = gap exceeds 1e-3 (float) / 1e-6 (double).
        EXPECT_EQ(rf.nonfinite + rf.invalid, 0) << k;
        EXPECT_EQ(rd.nonfinite + rd.invalid, 0) << k;
        EXPECT_LT(rf.eig, 5e-6) << k;
        EXPECT_LT(rd.eig, 5e-15) << k;
        EXPECT_LT(rf.angle_in_eps_per_gap, 16.0) << k;
        EXPECT_LT(rd.angle_in_eps_per_gap, 16.0) << k;
        EXPECT_LT(rf.fa, 5e-6) << k;
        EXPECT_LT(rd.fa, 5e-15) << k;
    }
}

TEST(Numerics, RenderersMajorEigenvectorAtTheExtremes) {
    // major_eigenvector (the ray caster's e1) against Jacobi: within 16 eps / gap where the
    // major root is separated, a unit vector orthogonal to the minor one where it is not, and
    // never NaN.
    for (const auto& c : make_cases()) {
        for (int precision = 0; precision < 2; ++precision) {
            const Tensor6<double> in = precision == 0 ? c.tensor : [&] {
                const auto f = cast_tensor<float>(c.tensor);
                return Tensor6<double>{f.xx, f.xy, f.xz, f.yy, f.yz, f.zz};
            }();
            const glm::dvec3 e = precision == 0
                                     ? major_eigenvector(in)
                                     : glm::dvec3(major_eigenvector(cast_tensor<float>(in)));
            ASSERT_TRUE(std::isfinite(e.x) && std::isfinite(e.y) && std::isfinite(e.z)) << c.klass;
            ASSERT_NEAR(glm::length(e), 1.0, 1e-6) << c.klass;
            const JacobiResult ref = eigen_jacobi(in);
            const double big =
                std::max({std::abs(ref.values.x), std::abs(ref.values.y), std::abs(ref.values.z)});
            if (!(big > 0))
                continue;
            const double eps = precision == 0 ? std::numeric_limits<double>::epsilon()
                                              : std::numeric_limits<float>::epsilon();
            const double gap = (ref.values.x - ref.values.y) / big;
            if (gap > (precision == 0 ? 1e-6 : 1e-3)) {
                const double ang = std::atan2(glm::length(glm::cross(e, ref.vectors[0])),
                                              std::abs(glm::dot(e, ref.vectors[0])));
                EXPECT_LT(ang * gap / eps, 16.0) << c.klass << " precision " << precision;
            } else if ((ref.values.y - ref.values.z) / big > 0.1) {
                EXPECT_LT(std::abs(glm::dot(e, ref.vectors[2])), 1e-3) << c.klass;
            }
        }
    }
}

TEST(Numerics, RepeatedRootsGiveADefinedStableVector) {
    // Oblate: e1 is any unit vector orthogonal to the minor eigenvector.
    std::mt19937 rng(5);
    std::normal_distribution<double> n(0.0, 1.0);
    for (int i = 0; i < 200; ++i) {
        const glm::dmat3 r =
            glm::mat3_cast(glm::normalize(glm::dquat(n(rng), n(rng), n(rng), n(rng))));
        const auto t = compose(r, {1.2, 1.2, 0.2});
        for (const auto& e1 :
             {glm::dvec3(eigen_robust(t).e1), glm::dvec3(eigen_robust(cast_tensor<float>(t)).e1)}) {
            EXPECT_NEAR(glm::length(e1), 1.0, 1e-6);
            EXPECT_LT(std::abs(glm::dot(e1, r[2])), 2e-3);
        }
        // Isotropic: +x, the documented choice.
        EXPECT_EQ(eigen_robust(compose(r, {0.7, 0.7, 0.7})).e1, glm::dvec3(1, 0, 0));
    }
}

TEST(Numerics, AnisotropyMeasures) {
    const auto a = anisotropy(glm::dvec3(1.7, 0.3, 0.3));
    EXPECT_NEAR(a.fa, 0.8, 1e-3);
    EXPECT_NEAR(a.md, 0.7665, 1e-3);
    EXPECT_NEAR(a.cl + a.cp + a.cs, 1.0, 1e-12);
    EXPECT_NEAR(a.cl, 1.4 / 2.3, 1e-12);
    EXPECT_NEAR(a.cp, 0.0, 1e-12);
    EXPECT_NEAR(anisotropy(glm::dvec3(1, 0, 0)).fa, 1.0, 1e-12);
    EXPECT_NEAR(anisotropy(glm::dvec3(1, 0, 0)).ra, std::sqrt(2.0), 1e-12);
    const auto planar = anisotropy(glm::dvec3(1, 1, 0));
    EXPECT_NEAR(planar.cp, 1.0, 1e-12);
    const auto iso = anisotropy(glm::dvec3(2, 2, 2));
    EXPECT_EQ(iso.fa, 0.0);
    EXPECT_NEAR(iso.cs, 1.0, 1e-12);
    const auto zero = anisotropy(glm::dvec3(0));
    EXPECT_EQ(zero.fa + zero.ra + zero.cl + zero.cp + zero.cs + zero.md, 0.0);
    // Negative eigenvalues (noise) are clamped: measures stay in range, MD is the plain mean.
    const auto neg = anisotropy(glm::dvec3(1.0, 0.2, -0.3));
    EXPECT_GE(neg.cs, 0.0);
    EXPECT_LE(neg.fa, 1.0);
    EXPECT_NEAR(neg.md, 0.3, 1e-12);
    const auto allneg = anisotropy(glm::dvec3(-1, -2, -3));
    EXPECT_EQ(allneg.fa, 0.0);
    // Scale invariance, 1e-30 to 1e30, in float too.
    for (float s : {1e-30f, 1e-3f, 1.0f, 1e30f}) {
        EXPECT_NEAR(anisotropy(glm::vec3(1.7f, 0.3f, 0.3f) * s).fa, 0.8f, 1e-3f) << s;
    }
}

TEST(Numerics, SmoothStepsAndDirectionalFilter) {
    for (double x : {0.0, 0.1, 0.5, 0.9, 1.0}) {
        EXPECT_NEAR(smoothstep_cubic(x), x * x * (3 - 2 * x), 1e-15);
        const double p9 = 70 * std::pow(x, 9) - 315 * std::pow(x, 8) + 540 * std::pow(x, 7) -
                          420 * std::pow(x, 6) + 126 * std::pow(x, 5);
        EXPECT_NEAR(smoothstep_9(x), p9, 1e-12);
    }
    EXPECT_EQ(smoothstep_9(-1.0), 0.0);
    EXPECT_EQ(smoothstep_9(2.0), 1.0);
    EXPECT_NEAR(smoothstep_9(0.5), 0.5, 1e-15);  // symmetric
    const glm::dvec3 v(0, 0, 1);
    for (auto kind : {SmoothStep::cubic, SmoothStep::degree9}) {
        EXPECT_DOUBLE_EQ(direction_weight(glm::dvec3(0, 0, 1), v, 30.0, 1.0, kind), 1.0);
        EXPECT_DOUBLE_EQ(direction_weight(glm::dvec3(0, 0, -1), v, 30.0, 1.0, kind),
                         1.0);  // sign-free
        EXPECT_DOUBLE_EQ(direction_weight(glm::dvec3(1, 0, 0), v, 30.0, 1.0, kind), 0.0);
        const double at40 = std::cos(40.0 * std::numbers::pi / 180.0);
        EXPECT_EQ(
            direction_weight(glm::dvec3(std::sqrt(1 - at40 * at40), 0, at40), v, 30.0, 1.0, kind),
            0.0);
        // Monotone in the angle inside the cone.
        double last = 1.0;
        for (double deg = 0; deg <= 30; deg += 1) {
            const double r = deg * std::numbers::pi / 180.0;
            const double w =
                direction_weight(glm::dvec3(std::sin(r), 0, std::cos(r)), v, 30.0, 0.5, kind);
            EXPECT_LE(w, last + 1e-15);
            last = w;
        }
    }
    EXPECT_EQ(mirror_sagittal(glm::dvec3(0.6, 0.8, 0.0)), glm::dvec3(-0.6, 0.8, 0.0));
}

}  // namespace
}  // namespace tc
