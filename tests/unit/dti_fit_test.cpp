// Tensor fitting on synthetic DWI generated from known tensors.
#include "volume/dti_fit.hpp"

#include <gtest/gtest.h>

#include <cmath>
#include <cstdio>
#include <random>

#include <glm/gtc/quaternion.hpp>

namespace tc {
namespace {

/// 30 directions on a spiral at b = 1000, plus b0 volumes at b = 0 and b = 5 (a scanner's
/// "b0" with a tiny b and a direction).
GradientTable table() {
    GradientTable t;
    t.bvals = {0.0, 5.0};
    t.bvecs = {glm::dvec3(0), glm::dvec3(1, 0, 0)};
    const int n = 30;
    for (int i = 0; i < n; ++i) {
        const double z = 1.0 - 2.0 * (i + 0.5) / n;
        const double r = std::sqrt(1.0 - z * z);
        const double phi = i * 2.399963229728653;  // golden angle
        t.bvals.push_back(1000.0);
        t.bvecs.push_back({r * std::cos(phi), r * std::sin(phi), z});
    }
    return t;
}

std::vector<float> synthesise(const GradientTable& t, const Tensor6<double>& d, double s0) {
    std::vector<float> s;
    for (std::size_t i = 0; i < t.bvals.size(); ++i) {
        const double b = t.bvals[i] < 50.0 ? 0.0 : t.bvals[i];
        const glm::dvec3 g = t.bvecs[i];
        s.push_back(static_cast<float>(s0 * std::exp(-b * glm::dot(g, d.apply(g)))));
    }
    return s;
}

Tensor6<double> rotated(const glm::dvec3& l, int seed) {
    std::mt19937 rng(static_cast<unsigned>(seed));
    std::normal_distribution<double> n(0.0, 1.0);
    const glm::dmat3 r = glm::mat3_cast(glm::normalize(glm::dquat(n(rng), n(rng), n(rng), n(rng))));
    const glm::dmat3 m = r * glm::dmat3(l.x, 0, 0, 0, l.y, 0, 0, 0, l.z) * glm::transpose(r);
    return {m[0][0], m[1][0], m[2][0], m[1][1], m[2][1], m[2][2]};
}

double max_diff(const Tensor6<double>& a, const Tensor6<double>& b) {
    return std::max({std::abs(a.xx - b.xx), std::abs(a.xy - b.xy), std::abs(a.xz - b.xz),
                     std::abs(a.yy - b.yy), std::abs(a.yz - b.yz), std::abs(a.zz - b.zz)});
}

TEST(DtiFit, ParsesFslGradientFiles) {
    auto t = parse_fsl_gradients("0 1000 1000\n", "0 1 0\n0 0 1\n0 0 0\n");
    ASSERT_TRUE(t) << t.error();
    ASSERT_EQ(t->bvals.size(), 3u);
    EXPECT_EQ(t->bvecs[1], glm::dvec3(1, 0, 0));
    EXPECT_EQ(t->bvecs[2], glm::dvec3(0, 1, 0));
    EXPECT_FALSE(parse_fsl_gradients("0 1000\n", "0 1\n0 0\n"));         // two bvec rows
    EXPECT_FALSE(parse_fsl_gradients("0 1000\n", "0 1 0\n0 0\n0 0\n"));  // ragged
    EXPECT_FALSE(parse_fsl_gradients("0 abc\n", "0 1\n0 0\n0 0\n"));     // not a number
    EXPECT_FALSE(parse_fsl_gradients("0 -5\n", "0 1\n0 0\n0 0\n"));      // negative b
    auto real = parse_fsl_gradients("0 0.004\n", "0 0.5\n0 0.5\n1 0.7071\n");
    ASSERT_TRUE(real);  // tiny b with a direction is a legal line; it is a b0 when fitting
}

TEST(DtiFit, RecoversKnownTensorsWithOlsAndWls) {
    const GradientTable t = table();
    for (FitMethod method : {FitMethod::ols, FitMethod::wls}) {
        FitOptions o;
        o.method = method;
        auto f = TensorFitter::create(t, o);
        ASSERT_TRUE(f) << f.error();
        EXPECT_EQ(f->b0_count(), 2u);  // b = 5 counts as b0
        for (int seed = 0; seed < 20; ++seed) {
            const Tensor6<double> d = rotated({1.7e-3, 0.4e-3 + 1e-5 * seed, 0.2e-3}, seed);
            const auto s = synthesise(t, d, 900.0 + seed);
            const Tensor6<double> got = f->fit(s.data());
            // Noiseless float signal: the fit is exact to float rounding of the signal
            // (relative 6e-8 of S, over b = 1000: about 1e-10 mm^2/s).
            EXPECT_LT(max_diff(got, d), 2e-9) << "seed " << seed;
        }
    }
}

TEST(DtiFit, WeightedFitIsMoreAccurateThanOrdinaryUnderNoise) {
    // Gaussian noise at SNR 15 on the b0 signal, 2000 voxels, fixed seed: the log transform
    // inflates the variance of weak (high-b) samples, which WLS down-weights.
    const GradientTable t = table();
    auto ols = TensorFitter::create(t, {FitMethod::ols, 50.0, 1, {}});
    auto wls = TensorFitter::create(t, {FitMethod::wls, 50.0, 1, {}});
    ASSERT_TRUE(ols && wls);
    std::mt19937 rng(11);
    std::normal_distribution<double> noise(0.0, 1000.0 / 15.0);
    double err_ols = 0, err_wls = 0;
    for (int v = 0; v < 2000; ++v) {
        const Tensor6<double> d = rotated({1.7e-3, 0.3e-3, 0.3e-3}, v);
        auto s = synthesise(t, d, 1000.0);
        for (auto& x : s)
            x = static_cast<float>(x + noise(rng));
        err_ols += max_diff(ols->fit(s.data()), d);
        err_wls += max_diff(wls->fit(s.data()), d);
    }
    std::printf("mean max-component error: OLS %.3e, WLS %.3e mm^2/s\n", err_ols / 2000,
                err_wls / 2000);
    EXPECT_LT(err_wls, 0.95 * err_ols);
}

TEST(DtiFit, ZeroNegativeAndBrokenSignalsNeverGiveNaN) {
    const GradientTable t = table();
    auto f = TensorFitter::create(t, {});
    ASSERT_TRUE(f);
    const std::vector<float> zero(t.bvals.size(), 0.0f);
    const auto z = f->fit(zero.data());
    EXPECT_EQ(z.xx, 0.0);
    auto s = synthesise(t, rotated({1.7e-3, 0.3e-3, 0.3e-3}, 3), 1000.0);
    s[7] = 0.0f;
    s[9] = -12.0f;  // noise below zero
    const auto d = f->fit(s.data());
    for (double c : {d.xx, d.xy, d.xz, d.yy, d.yz, d.zz})
        EXPECT_TRUE(std::isfinite(c));
    s[4] = std::numeric_limits<float>::quiet_NaN();
    EXPECT_EQ(f->fit(s.data()).xx, 0.0);  // a broken voxel is empty
}

TEST(DtiFit, RefusesTablesThatCannotDetermineATensor) {
    GradientTable t;
    t.bvals = {0, 1000, 1000, 1000};
    t.bvecs = {glm::dvec3(0), {1, 0, 0}, {0, 1, 0}, {0, 0, 1}};
    EXPECT_FALSE(TensorFitter::create(t, {}));  // 3 directions
    GradientTable no_b0 = table();
    no_b0.bvals[0] = no_b0.bvals[1] = 1000.0;
    no_b0.bvecs[0] = {0, 0, 1};
    EXPECT_FALSE(TensorFitter::create(no_b0, {}));
    GradientTable zero_dir = table();
    zero_dir.bvecs[5] = glm::dvec3(0);
    auto e = TensorFitter::create(zero_dir, {});
    ASSERT_FALSE(e);
    EXPECT_NE(e.error().find("volume 5"), std::string::npos) << e.error();
}

TEST(DtiFit, VolumeFitIsThreadedMaskedAndReportsProgress) {
    const GradientTable t = table();
    std::vector<double> seen;
    FitOptions o;
    o.threads = 3;
    o.progress = [&](double f) { seen.push_back(f); };
    auto f = TensorFitter::create(t, o);
    ASSERT_TRUE(f);
    const std::size_t voxels = 500, n = t.bvals.size();
    std::vector<float> signal(voxels * n);
    std::vector<unsigned char> mask(voxels, 1);
    std::vector<Tensor6<double>> truth;
    for (std::size_t v = 0; v < voxels; ++v) {
        truth.push_back(rotated({1.5e-3, 0.5e-3, 0.3e-3}, static_cast<int>(v)));
        const auto s = synthesise(t, truth.back(), 1000.0);
        for (std::size_t k = 0; k < n; ++k)
            signal[k * voxels + v] = s[k];
    }
    mask[17] = 0;
    const auto out = f->fit_volume(signal, voxels, mask);
    ASSERT_EQ(out.size(), voxels);
    EXPECT_EQ(out[17].xx, 0.0f);
    for (std::size_t v = 0; v < voxels; ++v) {
        if (v == 17)
            continue;
        const Tensor6<double> got{out[v].xx, out[v].xy, out[v].xz, out[v].yy, out[v].yz, out[v].zz};
        ASSERT_LT(max_diff(got, truth[v]), 2e-9) << v;
    }
    ASSERT_FALSE(seen.empty());
    EXPECT_EQ(seen.back(), 1.0);
    EXPECT_TRUE(std::is_sorted(seen.begin(), seen.end()));
}

}  // namespace
}  // namespace tc
