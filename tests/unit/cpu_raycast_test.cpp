#include "raycast/cpu_raycast.hpp"

#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <limits>
#include <set>

#include "raycast/tensor_solvers.hpp"
#include "volume/phantom.hpp"

namespace tc {
namespace {

/// The phantom at 4 mm (the same head as the default one), MRI on the same grid: small and
/// quick to render, still resolving the callosal arc.
const Phantom& small_phantom() {
    static const Phantom p = [] {
        PhantomParams params;
        params.dims = {40, 48, 36};
        params.spacing_mm = 4.0;
        params.mri_factor = 1;
        return make_phantom(params);
    }();
    return p;
}

protocol::Camera look_from(const glm::vec3& eye, const glm::vec3& up = {0, 0, 1}) {
    protocol::Camera c;
    c.eye = eye;
    c.target = {0, 0, 0};
    c.up = up;
    c.fov_deg = 35.0f;
    return c;
}

/// Seen from the front (anterior, +y): the image's right is the subject's left (-x).
protocol::Camera front() {
    return look_from({0, 300, 0});
}

protocol::Scene base_scene(int w, int h) {
    protocol::Scene s;
    s.viewport = {w, h};
    s.quality.jitter = false;
    return s;
}

int channel_diff(const Image& a, const Image& b, int x, int y) {
    int d = 0;
    for (int c = 0; c < 4; ++c)
        d = std::max(d, std::abs(int(a.pixel(x, y)[c]) - int(b.pixel(x, y)[c])));
    return d;
}

int max_diff(const Image& a, const Image& b) {
    int d = 0;
    for (int y = 0; y < a.height; ++y)
        for (int x = 0; x < a.width; ++x)
            d = std::max(d, channel_diff(a, b, x, y));
    return d;
}

bool red_dominant(const std::uint8_t* px) {
    return px[0] >= 64 && px[0] > 1.5 * std::max(px[1], px[2]);
}

int count_red(const Image& img) {
    int n = 0;
    for (int y = 0; y < img.height; ++y)
        for (int x = 0; x < img.width; ++x)
            n += red_dominant(img.pixel(x, y));
    return n;
}

long alpha_sum(const Image& img) {
    long s = 0;
    for (int y = 0; y < img.height; ++y)
        for (int x = 0; x < img.width; ++x)
            s += img.pixel(x, y)[3];
    return s;
}

int non_background(const Image& img, const std::uint8_t* bg) {
    int n = 0;
    for (int y = 0; y < img.height; ++y)
        for (int x = 0; x < img.width; ++x)
            n += !std::equal(bg, bg + 4, img.pixel(x, y));
    return n;
}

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

TEST(CpuRaycast, NonFiniteVoxelsSampleAsTheZeroTensor) {
    TensorVolume v;
    v.grid = centred_grid({2, 2, 2}, 1.0);
    v.components.assign(8 * 6, 1.0f);
    v.components[7 * 6 + 2] = std::numeric_limits<float>::quiet_NaN();  // voxel (1,1,1)
    v.components[6 * 6 + 0] = std::numeric_limits<float>::infinity();   // voxel (0,1,1)
    const Tensor6<double> mid = sample_tensor(v, glm::dvec3(0.5));
    EXPECT_DOUBLE_EQ(mid.xx, 6.0 / 8.0);
    EXPECT_DOUBLE_EQ(mid.xz, 6.0 / 8.0);
    EXPECT_DOUBLE_EQ(sample_tensor(v, glm::dvec3(0.75)).yy, 0.0);  // at the NaN voxel's centre
}

TEST(CpuRaycast, PcgHashAndJitterFollowTheSpec) {
    // Values of the formula in RENDERING.md, computed independently (Python, unsigned 32-bit).
    EXPECT_EQ(pcg_hash(0u), 129708002u);
    EXPECT_EQ(pcg_hash(1u), 2831084092u);
    EXPECT_EQ(pcg_hash(12345u), 4099845390u);
    EXPECT_DOUBLE_EQ(jitter_offset(3, 5), 0.6297280788421631);
    std::set<double> distinct;
    double sum = 0.0;
    for (int y = 0; y < 64; ++y) {
        for (int x = 0; x < 64; ++x) {
            const double j = jitter_offset(x, y);
            ASSERT_GE(j, 0.0);
            ASSERT_LT(j, 1.0);
            ASSERT_EQ(j, jitter_offset(x, y));
            distinct.insert(j);
            sum += j;
        }
    }
    EXPECT_GT(distinct.size(), 4000u);
    EXPECT_NEAR(sum / 4096.0, 0.5, 0.03);
    EXPECT_LT(jitter_offset(1 << 30, 1 << 30), 1.0);
}

TEST(CpuRaycast, LensWeightIsOneInsideZeroOutsideSmoothBetween) {
    protocol::Lens lens;
    lens.enabled = true;
    lens.centre = {0.25f, 0.5f};
    lens.radius = 0.2f;
    lens.edge = 0.1f;
    // 200 x 100: centre at (50, 50); d in units of the height 100.
    EXPECT_DOUBLE_EQ(lens_weight(lens, 50.0, 50.0, 200, 100), 1.0);
    EXPECT_DOUBLE_EQ(lens_weight(lens, 59.0, 50.0, 200, 100), 1.0);   // d = 0.09
    EXPECT_NEAR(lens_weight(lens, 65.0, 50.0, 200, 100), 0.5, 1e-6);  // d = 0.15
    EXPECT_DOUBLE_EQ(lens_weight(lens, 50.0, 70.5, 200, 100), 0.0);   // d = 0.205
    EXPECT_DOUBLE_EQ(lens_weight(lens, 150.0, 50.0, 200, 100), 0.0);
    lens.edge = 0.0f;
    EXPECT_DOUBLE_EQ(lens_weight(lens, 69.0, 50.0, 200, 100), 1.0);
    EXPECT_DOUBLE_EQ(lens_weight(lens, 71.0, 50.0, 200, 100), 0.0);
    lens.enabled = false;
    EXPECT_DOUBLE_EQ(lens_weight(lens, 50.0, 50.0, 200, 100), 0.0);
}

TEST(CpuRaycast, FilterFactorCombinesKeepHideMirrorAndContext) {
    protocol::DtiLayer layer;
    const glm::dvec3 x(1, 0, 0), y(0, 1, 0), z(0, 0, 1);
    EXPECT_EQ(filter_factor(layer, x), 1.0);  // no filters
    protocol::DirectionFilter keep_z;
    keep_z.direction = {0, 0, 1};
    keep_z.cutoff_deg = 30.0f;
    layer.filters = {keep_z};
    EXPECT_DOUBLE_EQ(filter_factor(layer, z), 1.0);
    EXPECT_DOUBLE_EQ(filter_factor(layer, -z), 1.0);  // sign-free
    EXPECT_DOUBLE_EQ(filter_factor(layer, x), 0.0);
    const double c40 = std::cos(40.0 * std::numbers::pi / 180.0);
    const glm::dvec3 at40(std::sqrt(1.0 - c40 * c40), 0.0, c40);
    EXPECT_DOUBLE_EQ(filter_factor(layer, at40), 0.0);  // beyond the cut-off
    layer.context = 0.25f;
    EXPECT_DOUBLE_EQ(filter_factor(layer, x), 0.25);
    EXPECT_DOUBLE_EQ(filter_factor(layer, z), 1.0);
    // Half-way through the transition: x = 0.5, cubic 0.5, degree-9 0.5 too (both symmetric).
    const double cut = std::cos(30.0 * std::numbers::pi / 180.0);
    const double c = cut + 0.5 * 0.5 * (1.0 - cut);
    const glm::dvec3 mid(std::sqrt(1.0 - c * c), 0.0, c);
    layer.context = 0.0f;
    EXPECT_NEAR(filter_factor(layer, mid), 0.5, 1e-9);
    // A keep filter along y joins as a union; a hide filter along x removes.
    protocol::DirectionFilter keep_y = keep_z, hide_x = keep_z;
    keep_y.direction = {0, 1, 0};
    hide_x.direction = {1, 0, 0};
    hide_x.hide = true;
    layer.filters = {keep_z, keep_y};
    EXPECT_DOUBLE_EQ(filter_factor(layer, y), 1.0);
    EXPECT_DOUBLE_EQ(filter_factor(layer, x), 0.0);
    layer.filters = {hide_x};
    EXPECT_DOUBLE_EQ(filter_factor(layer, x), 0.0);
    EXPECT_DOUBLE_EQ(filter_factor(layer, y), 1.0);
    // Mirrored: (1, 0, 1) also selects (-1, 0, 1).
    protocol::DirectionFilter diag = keep_z;
    diag.direction = {0.70710678f, 0.0f, 0.70710678f};
    layer.filters = {diag};
    const glm::dvec3 other = glm::normalize(glm::dvec3(-1, 0, 1));
    EXPECT_DOUBLE_EQ(filter_factor(layer, other), 0.0);
    layer.filters[0].mirrored = true;
    EXPECT_NEAR(filter_factor(layer, other), 1.0, 1e-12);
}

TEST(CpuRaycast, MeasuresMatchTheEigenvalueFormulas) {
    const Tensor6<double> t = prolate_tensor(glm::normalize(glm::dvec3(1, 2, 3)), 1.7e-3, 0.3e-3);
    const Anisotropy<double> a = anisotropy(glm::dvec3(1.7e-3, 0.3e-3, 0.3e-3));
    EXPECT_NEAR(dti_measure(t, protocol::Measure::fa), a.fa, 1e-12);
    EXPECT_NEAR(dti_measure(t, protocol::Measure::ra), a.ra, 1e-9);
    EXPECT_NEAR(dti_measure(t, protocol::Measure::cl), a.cl, 1e-9);
    EXPECT_NEAR(dti_measure(t, protocol::Measure::cp), a.cp, 1e-9);
    EXPECT_NEAR(dti_measure(t, protocol::Measure::cs), a.cs, 1e-9);
    EXPECT_NEAR(dti_measure(t, protocol::Measure::md), 2.3e-3 / 3.0, 1e-15);
    const Tensor6<double> zero{};
    for (auto m : {protocol::Measure::fa, protocol::Measure::ra, protocol::Measure::cl,
                   protocol::Measure::cp, protocol::Measure::cs, protocol::Measure::md})
        EXPECT_EQ(dti_measure(zero, m), 0.0);
    const Tensor6<double> nan{std::nan(""), 0, 0, 1, 0, 1};
    EXPECT_EQ(dti_measure(nan, protocol::Measure::cl), 0.0);
    EXPECT_EQ(dti_measure(nan, protocol::Measure::md), 0.0);
}

TEST(CpuRaycast, ViewAwayFromTheVolumeIsBackground) {
    const Phantom& p = small_phantom();
    protocol::Scene s = base_scene(24, 16);
    s.background = {0.2f, 0.4f, 0.6f, 1.0f};
    s.mri.enabled = true;
    protocol::Camera away;
    away.eye = {0, 0, 500};
    away.target = {0, 0, 1000};
    away.up = {0, 1, 0};
    const Image img = render_reference(p.dti, &p.t1, s, away);
    ASSERT_EQ(img.width, 24);
    ASSERT_EQ(img.height, 16);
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

TEST(CpuRaycast, UniformSlabOpacityFollowsTheStepCorrection) {
    // An isotropic block, measure md with a constant opacity 0.2 per voxel: the central ray
    // crosses 8 voxels, A = 1 - 0.8^8; colour +x (isotropic e1) = pure red.
    TensorVolume v;
    v.grid = centred_grid({8, 8, 8}, 1.0);
    v.components.assign(v.grid.voxel_count() * 6, 0.0f);
    for (std::size_t i = 0; i < v.grid.voxel_count(); ++i)
        v.set(i, isotropic_tensor(1e-3f));
    protocol::Scene s = base_scene(2, 2);
    s.background = {0, 0, 0, 0};
    s.dti.measure = protocol::Measure::md;
    s.dti.transfer.opacity = protocol::Curve{{{0.0f, 0.2f}}};
    s.quality.termination = 1.0f;
    for (float spv : {1.0f, 2.0f, 4.0f}) {
        s.quality.samples_per_voxel = spv;
        protocol::Camera narrow = look_from({0, 0, 100}, {0, 1, 0});
        narrow.fov_deg = 2.0f;  // every ray within a degree of the z axis
        const Image img = render_reference(v, s, narrow);
        for (int y = 0; y < 2; ++y) {
            for (int x = 0; x < 2; ++x) {
                const auto* px = img.pixel(x, y);
                EXPECT_EQ(px[0], 255) << spv;
                EXPECT_EQ(px[1], 0);
                EXPECT_EQ(px[2], 0);
                EXPECT_EQ(px[3], std::lround((1.0 - std::pow(0.8, 8.0)) * 255.0)) << spv;
            }
        }
    }
}

TEST(CpuRaycast, HidingLeftRightRemovesTheRedCallosum) {
    const Phantom& p = small_phantom();
    protocol::Scene s = base_scene(64, 64);
    const Image plain = render_reference(p.dti, s, front());
    protocol::DirectionFilter hide;
    hide.direction = {1, 0, 0};
    hide.cutoff_deg = 40.0f;
    hide.hide = true;
    s.dti.filters = {hide};
    const Image hidden = render_reference(p.dti, s, front());
    EXPECT_GT(count_red(plain), 30);
    EXPECT_EQ(count_red(hidden), 0);
    // The rest (the blue corticospinal tracts) is still there.
    const std::uint8_t black[4] = {0, 0, 0, 255};
    EXPECT_GT(non_background(hidden, black), 40);
}

TEST(CpuRaycast, MirroredFilterWithMirroredCameraGivesTheMirrorImage) {
    const Phantom& p = small_phantom();
    protocol::Scene s = base_scene(48, 40);
    protocol::DirectionFilter diag;
    diag.direction = {0.70710678f, 0.0f, 0.70710678f};
    diag.cutoff_deg = 35.0f;
    diag.mirrored = true;
    s.dti.filters = {diag};
    s.dti.context = 0.1f;
    const protocol::Camera a = look_from({120, 260, 90});
    const protocol::Camera b = look_from({-120, 260, 90});
    auto mirror_error = [&](const protocol::Scene& scene) {
        const Image ia = render_reference(p.dti, scene, a);
        const Image ib = render_reference(p.dti, scene, b);
        int worst = 0;
        for (int y = 0; y < ia.height; ++y)
            for (int x = 0; x < ia.width; ++x)
                for (int c = 0; c < 4; ++c)
                    worst = std::max(worst, std::abs(int(ia.pixel(x, y)[c]) -
                                                     int(ib.pixel(ia.width - 1 - x, y)[c])));
        return worst;
    };
    EXPECT_LE(mirror_error(s), 1);
    s.dti.filters[0].mirrored = false;  // one limb only: no longer symmetric
    EXPECT_GT(mirror_error(s), 40);
}

TEST(CpuRaycast, PixelsOutsideTheLensAreUnchanged) {
    const Phantom& p = small_phantom();
    protocol::Scene s = base_scene(48, 48);
    s.mri.enabled = true;
    s.mri.weight = 0.3f;
    s.quality.jitter = true;
    const Image plain = render_reference(p.dti, &p.t1, s, front());
    // A lens that changes nothing (inside = outside, defaults for the transfer functions).
    s.lens.enabled = true;
    s.lens.centre = {0.4f, 0.55f};
    s.lens.radius = 0.25f;
    s.lens.edge = 0.05f;
    s.lens.dti_weight = s.dti.weight;
    s.lens.mri_weight = s.mri.weight;
    EXPECT_EQ(max_diff(plain, render_reference(p.dti, &p.t1, s, front())), 0);
    for (auto model : {protocol::LensModel::weights, protocol::LensModel::contour}) {
        s.lens.model = model;
        s.lens.dti_weight = 0.0f;
        s.lens.mri_weight = 1.0f;
        const Image lensed = render_reference(p.dti, &p.t1, s, front());
        int inside_changed = 0;
        for (int y = 0; y < 48; ++y) {
            for (int x = 0; x < 48; ++x) {
                if (lens_weight(s.lens, x + 0.5, y + 0.5, 48, 48) == 0.0) {
                    ASSERT_EQ(channel_diff(plain, lensed, x, y), 0) << x << "," << y;
                } else {
                    inside_changed += channel_diff(plain, lensed, x, y) > 8;
                }
            }
        }
        EXPECT_GT(inside_changed, 30);
    }
}

TEST(CpuRaycast, ClipPlaneRemovesTheHalfSpaceItPointsTo) {
    const Phantom& p = small_phantom();
    protocol::Scene s = base_scene(48, 48);
    s.mri.enabled = true;
    s.background = {0.1f, 0.2f, 0.3f, 1.0f};
    const protocol::Camera cam = front();  // eye at x = 0: a ray with dx > 0 stays at x > 0
    const Image plain = render_reference(p.dti, &p.t1, s, cam);
    s.clip_planes = {protocol::ClipPlane{{1, 0, 0}, 0.0f}};
    const Image clipped = render_reference(p.dti, &p.t1, s, cam);
    const CameraModel model = make_camera(cam, 48, 48);
    const std::uint8_t bg[4] = {26, 51, 77, 255};
    int right_seen = 0, checked_left = 0;
    for (int y = 0; y < 48; ++y) {
        for (int x = 0; x < 48; ++x) {
            const double dx = pixel_ray(model, x, y).direction.x;
            if (dx > 0.0) {
                // Subject's right (x > 0) is on the image's left seen from the front.
                EXPECT_LT(x, 24);
                right_seen += !std::equal(bg, bg + 4, plain.pixel(x, y));
                ASSERT_TRUE(std::equal(bg, bg + 4, clipped.pixel(x, y))) << x << "," << y;
            } else {
                ASSERT_EQ(channel_diff(plain, clipped, x, y), 0) << x << "," << y;
                ++checked_left;
            }
        }
    }
    EXPECT_GT(right_seen, 300);
    EXPECT_EQ(checked_left, 48 * 24);
}

TEST(CpuRaycast, ContextBracketsTheFilter) {
    const Phantom& p = small_phantom();
    protocol::Scene s = base_scene(40, 40);
    s.background = {0, 0, 0, 0};
    s.quality.termination = 1.0f;  // alpha then grows with every sample's opacity
    const Image none = render_reference(p.dti, s, front());
    protocol::DirectionFilter keep;
    keep.direction = {0, 0, 1};
    keep.cutoff_deg = 30.0f;
    s.dti.filters = {keep};
    Image ctx[3];
    const float contexts[3] = {0.0f, 0.5f, 1.0f};
    for (int i = 0; i < 3; ++i) {
        s.dti.context = contexts[i];
        ctx[i] = render_reference(p.dti, s, front());
    }
    EXPECT_EQ(max_diff(ctx[2], none), 0);
    for (int y = 0; y < 40; ++y) {
        for (int x = 0; x < 40; ++x) {
            ASSERT_LE(ctx[0].pixel(x, y)[3], ctx[1].pixel(x, y)[3]);
            ASSERT_LE(ctx[1].pixel(x, y)[3], ctx[2].pixel(x, y)[3]);
        }
    }
    EXPECT_LT(alpha_sum(ctx[0]) + 500, alpha_sum(ctx[1]));
    EXPECT_LT(alpha_sum(ctx[1]) + 500, alpha_sum(ctx[2]));
    EXPECT_GT(alpha_sum(ctx[0]), 0);  // the blue tracts stay
}

TEST(CpuRaycast, NonFiniteVoxelsAreZeroTensorsAndMinimumIntensity) {
    const Phantom& p = small_phantom();
    TensorVolume bad = p.dti, zeroed = p.dti;
    ScalarVolume bad_mri = p.t1, min_mri = p.t1;
    const float nan = std::numeric_limits<float>::quiet_NaN();
    const float inf = std::numeric_limits<float>::infinity();
    float lo = std::numeric_limits<float>::max();
    for (float v : p.t1.values)
        lo = std::min(lo, v);
    for (std::size_t i = 0; i < bad.grid.voxel_count(); i += 7) {
        bad.components[i * 6 + (i % 6)] = (i % 2) ? nan : -inf;
        for (int c = 0; c < 6; ++c)
            zeroed.components[i * 6 + c] = 0.0f;
    }
    for (std::size_t i = 3; i < bad_mri.values.size(); i += 5) {
        bad_mri.values[i] = (i % 2) ? nan : inf;
        min_mri.values[i] = lo;
    }
    protocol::Scene s = base_scene(32, 32);
    s.background = {0, 0, 0, 0};
    s.mri.enabled = true;
    s.mri.kind = protocol::MriTransferKind::value_fa;
    s.mri.transfer2d = {{0.0f, 1.0f}, {0.0f, 1.0f}, {0.0f, 0.1f, 0.05f, 0.3f}};
    s.mri.shading.enabled = true;
    s.lens.enabled = true;
    s.lens.model = protocol::LensModel::contour;
    s.lens.mri_weight = 1.0f;
    s.quality.jitter = true;
    const Image a = render_reference(bad, &bad_mri, s, front());
    const Image b = render_reference(zeroed, &min_mri, s, front());
    EXPECT_EQ(max_diff(a, b), 0);
    const std::uint8_t clear[4] = {0, 0, 0, 0};
    EXPECT_GT(non_background(a, clear), 200);
    // Over an opaque background every pixel is opaque (no NaN reached the compositing).
    s.background = {0.5f, 0.5f, 0.5f, 1.0f};
    const Image opaque = render_reference(bad, &bad_mri, s, front());
    for (int y = 0; y < 32; ++y)
        for (int x = 0; x < 32; ++x)
            ASSERT_EQ(opaque.pixel(x, y)[3], 255);
    s.background = {0, 0, 0, 0};
    // Entirely non-finite volumes: nothing to see (FA 0, intensity range empty).
    std::fill(bad.components.begin(), bad.components.end(), nan);
    std::fill(bad_mri.values.begin(), bad_mri.values.end(), nan);
    s.mri.kind = protocol::MriTransferKind::value;
    EXPECT_EQ(non_background(render_reference(bad, &bad_mri, s, front()), clear), 0);
}

TEST(CpuRaycast, IsotropicVolumeIsPureRedUnderMd) {
    const Phantom& p = small_phantom();
    TensorVolume iso = p.dti;
    for (std::size_t i = 0; i < iso.grid.voxel_count(); ++i)
        iso.set(i, i % 3 == 0 ? Tensor6<float>{} : isotropic_tensor(1e-3f));
    protocol::Scene s = base_scene(32, 32);
    s.background = {0, 0, 0, 0};
    const std::uint8_t clear[4] = {0, 0, 0, 0};
    EXPECT_EQ(non_background(render_reference(iso, s, front()), clear), 0);  // FA 0 everywhere
    s.dti.measure = protocol::Measure::md;
    s.dti.transfer.opacity = protocol::Curve{{{0.0f, 0.0f}, {1e-3f, 0.3f}}};
    s.dti.transfer.brightness = protocol::Curve{{{0.0f, 0.6f}}};
    const Image img = render_reference(iso, s, front());
    EXPECT_GT(non_background(img, clear), 300);
    for (int y = 0; y < 32; ++y) {
        for (int x = 0; x < 32; ++x) {
            const auto* px = img.pixel(x, y);
            ASSERT_EQ(px[1], 0);
            ASSERT_EQ(px[2], 0);
            if (px[3] > 0) {
                ASSERT_EQ(px[0], 153);  // straight alpha: |e1| = +x times brightness 0.6
            }
        }
    }
}

TEST(CpuRaycast, MriOnlyIsGrey) {
    const Phantom& p = small_phantom();
    protocol::Scene s = base_scene(32, 32);
    s.dti.enabled = false;
    s.mri.enabled = true;
    const std::uint8_t black[4] = {0, 0, 0, 255};
    for (bool shaded : {false, true}) {
        s.mri.shading.enabled = shaded;
        s.mri.shading.headlight = !shaded;
        s.mri.shading.light_dir = {0.3f, 0.5f, 0.8f};
        const Image img = render_reference(p.dti, &p.t1, s, look_from({100, 250, 120}));
        EXPECT_GT(non_background(img, black), 300) << shaded;
        for (int y = 0; y < 32; ++y) {
            for (int x = 0; x < 32; ++x) {
                const auto* px = img.pixel(x, y);
                ASSERT_EQ(px[0], px[1]);
                ASSERT_EQ(px[1], px[2]);
            }
        }
    }
    // Without an MRI volume the MRI layer is inactive: only the background.
    EXPECT_EQ(non_background(render_reference(p.dti, nullptr, s, front()), black), 0);
}

TEST(CpuRaycast, ShadingFollowsTheGradientOfARamp) {
    // Intensity rises along x, so n = +x everywhere; with the headlight L = V = H = -ray
    // direction d: colour = v (ambient + diffuse |d.x|) + specular |d.x|^shininess.
    ScalarVolume mri;
    mri.grid = centred_grid({12, 6, 6}, 1.0);
    mri.values.resize(mri.grid.voxel_count());
    for (int k = 0; k < 6; ++k)
        for (int j = 0; j < 6; ++j)
            for (int i = 0; i < 12; ++i)
                mri.values[mri.grid.index(i, j, k)] = static_cast<float>(i);
    TensorVolume dti;
    dti.grid = mri.grid;
    dti.components.assign(dti.grid.voxel_count() * 6, 0.0f);
    protocol::Scene s = base_scene(16, 16);
    s.dti.enabled = false;
    s.mri.enabled = true;
    s.mri.transfer.opacity = protocol::Curve{{{0.0f, 0.3f}}};
    s.background = {0, 0, 0, 0};
    const protocol::Camera cam = look_from({0, 0, 15}, {0, 1, 0});
    const Image flat = render_reference(dti, &mri, s, cam);
    s.mri.shading.enabled = true;
    s.mri.shading.ambient = 0.5f;
    const Image shaded = render_reference(dti, &mri, s, cam);
    const CameraModel model = make_camera(cam, 16, 16);
    const protocol::Shading& sh = s.mri.shading;
    int lit = 0;
    for (int y = 0; y < 16; ++y) {
        for (int x = 0; x < 16; ++x) {
            const double dx = std::abs(pixel_ray(model, x, y).direction.x);
            ASSERT_EQ(flat.pixel(x, y)[3], shaded.pixel(x, y)[3]);
            const double expected =
                flat.pixel(x, y)[0] * (sh.ambient + sh.diffuse * dx) +
                (flat.pixel(x, y)[3] > 0 ? 255.0 * sh.specular * std::pow(dx, sh.shininess) : 0.0);
            ASSERT_NEAR(shaded.pixel(x, y)[0], expected, 1.0) << x << "," << y;
            lit += flat.pixel(x, y)[0] > 40;
        }
    }
    EXPECT_GT(lit, 60);
}

TEST(CpuRaycast, ImportanceStrengthHidesTheMriBehindTheSelection) {
    const Phantom& p = small_phantom();
    protocol::Scene s = base_scene(32, 32);
    s.background = {0, 0, 0, 0};
    s.quality.termination = 1.0f;
    s.dti.measure = protocol::Measure::md;  // every brain voxel: an opaque DTI mask
    s.dti.transfer.opacity = protocol::Curve{{{0.0f, 0.0f}, {0.5e-3f, 0.5f}}};
    s.mri.enabled = true;
    s.mri.transfer.opacity = protocol::Curve{{{0.05f, 0.0f}, {0.3f, 0.2f}}};
    const protocol::Camera cam = front();
    protocol::Scene dti_only = s, mri_only = s;
    dti_only.mri.enabled = false;
    mri_only.dti.enabled = false;
    const Image d = render_reference(p.dti, &p.t1, dti_only, cam);
    const Image m = render_reference(p.dti, &p.t1, mri_only, cam);
    s.compositing = protocol::Compositing::importance;
    // Without the other layer, importance compositing is the single layer.
    {
        protocol::Scene one = s;
        one.mri.enabled = false;
        EXPECT_LE(max_diff(render_reference(p.dti, &p.t1, one, cam), d), 1);
    }
    s.importance_strength = 0.0f;
    const Image weak = render_reference(p.dti, &p.t1, s, cam);
    s.importance_strength = 1.0f;
    const Image strong = render_reference(p.dti, &p.t1, s, cam);
    int masked = 0, differs = 0;
    for (int y = 0; y < 32; ++y) {
        for (int x = 0; x < 32; ++x) {
            // Strength 0: the MRI image over the DTI image.
            const auto* pd = d.pixel(x, y);
            const auto* pm = m.pixel(x, y);
            const double ad = pd[3] / 255.0, am = pm[3] / 255.0;
            const double a = am + (1.0 - am) * ad;
            ASSERT_NEAR(weak.pixel(x, y)[3], a * 255.0, 2.0);
            if (a > 0.2) {
                for (int c = 0; c < 3; ++c) {
                    const double col = (am * pm[c] + (1.0 - am) * ad * pd[c]) / a;
                    ASSERT_NEAR(weak.pixel(x, y)[c], col, 3.0) << x << "," << y << "," << c;
                }
            }
            // Strength 1: where the DTI is opaque the MRI is gone.
            if (pd[3] == 255) {
                ++masked;
                ASSERT_LE(channel_diff(strong, d, x, y), 1) << x << "," << y;
                differs += channel_diff(weak, d, x, y) > 20;
            }
        }
    }
    EXPECT_GT(masked, 200);
    EXPECT_GT(differs, 100);
}

TEST(CpuRaycast, ThreadCountDoesNotChangeTheImage) {
    const Phantom& p = small_phantom();
    protocol::Scene s = base_scene(33, 29);
    s.quality.jitter = true;
    s.mri.enabled = true;
    s.mri.kind = protocol::MriTransferKind::value_gradient;
    s.mri.transfer2d = {{0.2f, 1.0f}, {0.0f, 0.1f}, {0.0f, 0.05f, 0.1f, 0.4f}};
    s.mri.shading.enabled = true;
    s.lens.enabled = true;
    s.lens.model = protocol::LensModel::contour;
    protocol::DirectionFilter keep;
    keep.direction = {0, 0, 1};
    keep.mirrored = true;
    s.dti.filters = {keep};
    s.dti.context = 0.3f;
    const protocol::Camera cam = look_from({90, 240, 110});
    const Image one = render_reference(p.dti, &p.t1, s, cam, {.threads = 1});
    for (int threads : {2, 5, 0}) {
        const Image many = render_reference(p.dti, &p.t1, s, cam, {.threads = threads});
        EXPECT_EQ(one.rgba, many.rgba) << threads;
    }
    // A region (a tile of a frame rendered in bands) holds exactly the frame's pixels there.
    const std::array<int, 4> region{7, 5, s.viewport.width - 9, 11};
    const Image part = render_reference(p.dti, &p.t1, s, cam, {.threads = 2, .region = region});
    ASSERT_EQ(part.width, region[2]);
    ASSERT_EQ(part.height, region[3]);
    for (int y = 0; y < region[3]; ++y) {
        for (int x = 0; x < region[2]; ++x) {
            for (int c = 0; c < 4; ++c) {
                const std::size_t whole =
                    ((static_cast<std::size_t>(region[1] + y) * one.width) + region[0] + x) * 4 + c;
                const std::size_t mine = (static_cast<std::size_t>(y) * part.width + x) * 4 + c;
                ASSERT_EQ(part.rgba[mine], one.rgba[whole]) << x << "," << y;
            }
        }
    }
    const std::uint8_t black[4] = {0, 0, 0, 255};
    EXPECT_GT(non_background(one, black), 200);
}

TEST(CpuRaycast, JitterShiftsSamplesDeterministically) {
    const Phantom& p = small_phantom();
    protocol::Scene s = base_scene(32, 32);
    const Image centred = render_reference(p.dti, s, front());
    s.quality.jitter = true;
    const Image a = render_reference(p.dti, s, front());
    const Image b = render_reference(p.dti, s, front());
    EXPECT_EQ(a.rgba, b.rgba);
    EXPECT_NE(a.rgba, centred.rgba);
    EXPECT_LE(max_diff(a, centred), 128);  // a shift of less than one step, not a new image
}

TEST(CpuRaycast, FaClipRemovesLowAnisotropy) {
    const Phantom& p = small_phantom();
    protocol::Scene s = base_scene(32, 32);
    s.background = {0, 0, 0, 0};
    s.dti.measure = protocol::Measure::md;
    s.dti.transfer.opacity = protocol::Curve{{{0.0f, 0.0f}, {0.5e-3f, 0.2f}}};
    const Image all = render_reference(p.dti, s, front());
    s.dti.fa_clip = 0.5f;
    const Image fibres = render_reference(p.dti, s, front());
    EXPECT_LT(alpha_sum(fibres) * 3, alpha_sum(all));
    EXPECT_GT(alpha_sum(fibres), 0);
}

}  // namespace
}  // namespace tc
