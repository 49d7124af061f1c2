// The GLSL robust eigen-solver on the real driver (llvmpipe in CI), through the GPU probe,
// judged like the CPU solvers by Jacobi in double on the identical float input.
#include <gtest/gtest.h>

#include <cstdio>
#include <cstdlib>
#include <map>

#include "gl/egl_platform.hpp"
#include "gl/probe.hpp"
#include "numerics/cases.hpp"
#include "raycast/tensor_solvers.hpp"

namespace tc::gl {
namespace {

struct Gpu {
    std::optional<EglPlatform> platform;
    std::optional<EigenProbe> probe, hasan;
    std::string failure;        // no context: skip (fail under TENSORCAST_REQUIRE_GL)
    std::string probe_failure;  // the GLSL did not build: always a failure
};

Gpu& gpu() {
    static Gpu* g = [] {
        auto* x = new Gpu;
        auto p = EglPlatform::create(EglPlatform::options_from_environment());
        if (!p) {
            x->failure = p.error();
            return x;
        }
        x->platform.emplace(std::move(*p));
        // A context exists from here on: a probe that fails to build is a test failure, not a
        // reason to skip.
        auto probe = EigenProbe::create();
        if (!probe) {
            x->probe_failure = probe.error();
            return x;
        }
        x->probe.emplace(std::move(*probe));
        auto hasan = EigenProbe::create(ProbeSolver::hasan);
        if (!hasan) {
            x->probe_failure = hasan.error();
            return x;
        }
        x->hasan.emplace(std::move(*hasan));
        return x;
    }();
    return *g;
}

#define REQUIRE_GPU()                                                   \
    do {                                                                \
        if (!gpu().failure.empty()) {                                   \
            if (std::getenv("TENSORCAST_REQUIRE_GL"))                   \
                FAIL() << gpu().failure;                                \
            GTEST_SKIP() << "no OpenGL 4.3 context: " << gpu().failure; \
        }                                                               \
    } while (0)

TEST(GpuNumerics, RobustSolverAtTheExtremes) {
    REQUIRE_GPU();
    const auto cases = make_cases();
    const std::vector<Tensor6<float>> in = float_inputs(cases);
    double ms = 0.0;
    auto out = gpu().probe->run(in, &ms);
    ASSERT_TRUE(out) << out.error();
    ASSERT_EQ(out->size(), in.size());
    struct Worst {
        double eig = 0, angle_in_eps_per_gap = 0, fa = 0;
        int bad = 0;
    };
    std::map<std::string, Worst> table;
    const double eps = std::numeric_limits<float>::epsilon();
    for (std::size_t i = 0; i < in.size(); ++i) {
        const auto& t = in[i];
        const ProbeResult& g = (*out)[i];
        Worst& w = table[cases[i].klass];
        const bool finite = std::isfinite(g.values.x) && std::isfinite(g.values.y) &&
                            std::isfinite(g.values.z) && std::isfinite(g.e1.x) &&
                            std::isfinite(g.e1.y) && std::isfinite(g.e1.z) && std::isfinite(g.fa);
        if (!finite || !g.valid) {
            ++w.bad;
            continue;
        }
        const JacobiResult ref = eigen_jacobi({t.xx, t.xy, t.xz, t.yy, t.yz, t.zz});
        const double big =
            std::max({std::abs(ref.values.x), std::abs(ref.values.y), std::abs(ref.values.z)});
        if (!(big > 0))
            continue;
        for (int k = 0; k < 3; ++k) {
            w.eig = std::max(w.eig, std::abs(double(g.values[k]) - ref.values[k]) / big);
        }
        const double gap = (ref.values.x - ref.values.y) / big;
        if (gap > 1e-3) {
            const glm::dvec3 e(g.e1);
            const double ang = std::atan2(glm::length(glm::cross(e, ref.vectors[0])),
                                          std::abs(glm::dot(e, ref.vectors[0])));
            w.angle_in_eps_per_gap = std::max(w.angle_in_eps_per_gap, ang * gap / eps);
        }
        w.fa = std::max(w.fa, std::abs(double(g.fa) - anisotropy(ref.values).fa));
    }
    std::printf("GPU probe: %zu tensors in %.2f ms\n%-18s | %-10s %-10s %-10s %s\n", in.size(), ms,
                "class", "eig", "angle/eps*gap", "FA", "bad");
    for (const auto& [k, w] : table) {
        std::printf("%-18s | %9.2e %9.2f %9.2e %d\n", k.c_str(), w.eig, w.angle_in_eps_per_gap,
                    w.fa, w.bad);
        // Bounds (docs/numerics.md): as the CPU float solver, with a wider angle
        // margin because GPU division and inversesqrt are not correctly rounded (measured on
        // llvmpipe: eigenvalues 1.1e-6, e1 6.9 eps / gap, FA 1.0e-6).
        EXPECT_EQ(w.bad, 0) << k;
        EXPECT_LT(w.eig, 5e-6) << k;
        EXPECT_LT(w.angle_in_eps_per_gap, 32.0) << k;
        EXPECT_LT(w.fa, 5e-6) << k;
    }
}

TEST(GpuNumerics, NonFiniteAndDenormalInput) {
    REQUIRE_GPU();
    const float nan = std::numeric_limits<float>::quiet_NaN();
    const float inf = std::numeric_limits<float>::infinity();
    const float tiny = std::numeric_limits<float>::denorm_min() * 64.0f;
    const std::vector<Tensor6<float>> in{{nan, 0, 0, 1, 0, 1},
                                         {1, inf, 0, 1, 0, 1},
                                         {1, 0, 0, 1, 0, -inf},
                                         {3 * tiny, tiny, 0, 2 * tiny, 0, tiny},
                                         {}};
    auto out = gpu().probe->run(in);
    ASSERT_TRUE(out) << out.error();
    for (int i = 0; i < 3; ++i) {
        EXPECT_FALSE((*out)[i].valid) << i;
    }
    for (const auto& r : *out) {  // finite always: the renderer never sees NaN
        EXPECT_TRUE(std::isfinite(r.values.x) && std::isfinite(r.e1.x) && std::isfinite(r.fa));
        EXPECT_NEAR(glm::length(r.e1), 1.0f, 1e-5f);
    }
    // Denormals may be flushed to zero on a GPU: either way the result is valid and finite.
    EXPECT_TRUE((*out)[3].valid);
    EXPECT_TRUE((*out)[4].valid);
}

TEST(GpuNumerics, MeasuresAndDirectionalFilterMatchTheCpu) {
    REQUIRE_GPU();
    const auto cases = make_cases();
    const std::vector<Tensor6<float>> in = float_inputs(cases);
    auto out = gpu().probe->run(in);
    ASSERT_TRUE(out) << out.error();
    double worst_measure = 0, worst_weight = 0;
    for (std::size_t i = 0; i < in.size(); ++i) {
        const ProbeResult& g = (*out)[i];
        // The CPU measures of the GPU's own eigenvalues: this checks the GLSL measures alone.
        const auto a = anisotropy(glm::dvec3(g.values));
        const double big =
            std::max({std::abs(double(g.values.x)), std::abs(double(g.values.z)), 1e-300});
        for (double d : {a.fa - g.fa, a.ra - g.ra, a.cl - g.cl, a.cp - g.cp, a.cs - g.cs}) {
            worst_measure = std::max(worst_measure, std::abs(d));
        }
        worst_measure = std::max(worst_measure, std::abs(a.md - g.md) / big);
        const glm::dvec3 e(g.e1);
        const glm::dvec3 z(0, 0, 1);
        worst_weight = std::max(
            {worst_weight,
             std::abs(direction_weight(e, z, 30.0, 0.5, SmoothStep::cubic) - g.weight_cubic),
             std::abs(direction_weight(e, z, 30.0, 0.5, SmoothStep::degree9) - g.weight_degree9)});
    }
    std::printf("GLSL measures vs C++ on the same eigenvalues: worst %.2e; filter weights: %.2e\n",
                worst_measure, worst_weight);
    // fp32 with not-correctly-rounded sqrt/division: a few ulps of values of order 1. The
    // weights pass through a cosine and a division by (1 - cos 30 deg) = 0.134.
    EXPECT_LT(worst_measure, 2e-6);
    EXPECT_LT(worst_weight, 1e-4);
}

TEST(GpuNumerics, HasanOnTheGpuIsMeasuredToo) {
    REQUIRE_GPU();
    const auto cases = make_cases();
    const std::vector<Tensor6<float>> in = float_inputs(cases);
    auto out = gpu().hasan->run(in);
    ASSERT_TRUE(out) << out.error();
    std::map<std::string, std::pair<int, int>> failed;  // class -> (failed, total)
    std::map<std::string, double> worst;
    for (std::size_t i = 0; i < in.size(); ++i) {
        auto& f = failed[cases[i].klass];
        ++f.second;
        const ProbeResult& g = (*out)[i];
        const bool finite = std::isfinite(g.values.x) && std::isfinite(g.e1.x);
        if (!g.valid || !finite) {
            ++f.first;
            continue;
        }
        const auto& t = in[i];
        const JacobiResult ref = eigen_jacobi({t.xx, t.xy, t.xz, t.yy, t.yz, t.zz});
        const double big = std::max({std::abs(ref.values.x), std::abs(ref.values.z), 1e-300});
        for (int k = 0; k < 3; ++k) {
            worst[cases[i].klass] = std::max(worst[cases[i].klass],
                                             std::abs(double(g.values[k]) - ref.values[k]) / big);
        }
    }
    std::printf("Hasan on the GPU: class | worst eigenvalue error | failed/total\n");
    int total_failed = 0;
    for (const auto& [k, f] : failed) {
        std::printf("  %-18s | %9.2e | %d/%d\n", k.c_str(), worst[k], f.first, f.second);
        total_failed += f.first;
    }
    // Kept for comparison, not for rendering: it must at least fail where the CPU form does
    // (isotropic input has v = 0).
    EXPECT_EQ(failed["isotropic"].first, failed["isotropic"].second);
    EXPECT_GT(total_failed, 0);
}

}  // namespace
}  // namespace tc::gl
