// The GPU ray caster's features (protocol/RENDERING.md), one by one: each against the CPU
// double-precision reference at a small size within a stated tolerance, and properties that
// cannot hold by accident (hiding a direction removes its colour, mirrored filters commute with
// mirroring, the lens and clip planes change only what they should, empty-space skipping
// changes nothing, the program cache and the lazy resources).
//
// Tolerances are in 8-bit levels per channel: `max` the largest difference, `mean` the mean
// over all channels, `over` the fraction of channels more than 8 levels off. What the GPU
// approximates (RENDERING.md, last section) sets them:
//   - float vs double arithmetic: a value moves across an 8-bit rounding step at most once,
//     i.e. 1 level, where nothing is discontinuous;
//   - 1024-entry transfer-function tables sampled linearly: a piecewise-linear function is exact
//     between texels and off by at most |slope change| * h / 4 at a knee (h = range / 1023), i.e.
//     under 1e-3 of opacity: invisible at 8 bits;
//   - discontinuities: a sample whose FA sits on the fa_clip threshold, or which lies on a clip
//     plane, may be kept by one renderer and removed by the other (a sample-boundary flip); such
//     a flip changes a pixel by up to one sample's opacity (tens of levels), but only on the
//     isolated pixels whose rays graze the boundary, so the mean and the `over` fraction stay
//     small;
//   - near-isotropic tensors: e1 (the colour) is ill-conditioned where the eigenvalue gap is at
//     the rounding level; the float solver then reports a different (equally valid) direction.
//     Only measures that make isotropic tissue visible (cs, md) see this.
#include <gtest/gtest.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <expected>
#include <limits>
#include <numbers>
#include <optional>
#include <string>
#include <utility>
#include <vector>

#include <glm/geometric.hpp>
#include <glm/gtc/matrix_transform.hpp>
#include <glm/mat3x3.hpp>
#include <glm/mat4x4.hpp>

#include "gl/egl_platform.hpp"
#include "gl/gl_world.hpp"
#include "gl/renderer.hpp"
#include "raycast/camera.hpp"
#include "raycast/cpu_raycast.hpp"
#include "volume/phantom.hpp"

namespace tc::gl {
namespace {

using protocol::Camera;
using protocol::Scene;

using testing::world;

bool on_llvmpipe() {
    return !world().platform->hardware();
}

Image render_gpu(const Scene& s, const Camera& c, GpuDataset* d = nullptr) {
    FrameTimings t;
    auto img = world().renderer->render(d ? *d : *world().dataset, s, c, &t);
    EXPECT_TRUE(img) << (img ? "" : img.error());
    return img ? *img : Image{};
}

Image render_cpu(const Scene& s, const Camera& c, const TensorVolume* dti = nullptr,
                 const ScalarVolume* mri = nullptr) {
    return render_reference(dti ? *dti : world().phantom.dti, mri ? mri : &world().phantom.t1, s,
                            c);
}

Camera camera(glm::vec3 eye, glm::vec3 up, glm::vec3 target = {0, 0, 0}) {
    Camera c;
    c.eye = eye;
    c.target = target;
    c.up = up;
    c.fov_deg = 35.0f;
    return c;
}

const Camera kOblique = camera({150, 200, 120}, {0, 0, 1});
const Camera kAbove = camera({0, 0, 400}, {0, 1, 0});
const Camera kFront = camera({0, 400, 0}, {0, 0, 1});
const Camera kSide = camera({400, 0, 0}, {0, 0, 1});

/// A scene the GPU and the reference render comparably: fp32 tensors, no jitter, the robust
/// solver, empty-space skipping on (it must not change anything), `size` square.
Scene base_scene(int size = 80) {
    Scene s;
    s.viewport = {size, size};
    s.quality.precision = protocol::Precision::fp32;
    s.quality.jitter = false;
    s.quality.solver = protocol::Solver::robust;
    s.quality.empty_space_skipping = true;
    return s;
}

protocol::Curve ramp(float lo, float hi, float max) {
    return protocol::Curve{{{lo, 0.0f}, {hi, max}}};
}

struct Diff {
    int max = 0;
    double mean = 0.0;        // per channel, levels
    double over = 0.0;        // fraction of channels more than 8 levels off
    std::size_t pixels = 0;   // pixels with any channel different
    std::size_t changed = 0;  // channels different
};

Diff compare(const Image& a, const Image& b) {
    Diff d;
    EXPECT_EQ(a.width, b.width);
    EXPECT_EQ(a.height, b.height);
    if (a.rgba.size() != b.rgba.size() || a.rgba.empty()) {
        d.max = 255;
        return d;
    }
    std::size_t over = 0;
    for (std::size_t i = 0; i < a.rgba.size(); i += 4) {
        bool differs = false;
        for (std::size_t c = 0; c < 4; ++c) {
            const int e = std::abs(int(a.rgba[i + c]) - int(b.rgba[i + c]));
            d.mean += e;
            d.max = std::max(d.max, e);
            over += e > 8;
            d.changed += e != 0;
            differs = differs || e != 0;
        }
        d.pixels += differs;
    }
    d.mean /= static_cast<double>(a.rgba.size());
    d.over = static_cast<double>(over) / static_cast<double>(a.rgba.size());
    return d;
}

/// Pixels that differ from the (opaque) background by more than 8 levels in some channel.
int lit_pixels(const Image& img, const std::array<float, 4>& bg = {0, 0, 0, 1}) {
    int n = 0;
    for (int y = 0; y < img.height; ++y) {
        for (int x = 0; x < img.width; ++x) {
            const auto* p = img.pixel(x, y);
            bool lit = false;
            for (int c = 0; c < 3; ++c)
                lit = lit || std::abs(int(p[c]) - int(std::lround(bg[c] * 255.0f))) > 8;
            n += lit;
        }
    }
    return n;
}

struct Tolerance {
    int max = 1;
    double mean = 0.02;
    double over = 0.0;  // fraction of channels beyond 8 levels
};

void print(const char* what, const Diff& d) {
    std::printf("%-40s max %3d  mean %.4f  >8 %.4f%%  pixels %zu\n", what, d.max, d.mean,
                100.0 * d.over, d.pixels);
}

/// Renders `s` on the GPU and with the reference, and checks the difference against `tol`
/// (on llvmpipe; hardware filters textures with 8-bit fixed-point weights, which the transfer
/// functions turn into opacity differences at bundle edges, so there only the mean and the
/// outlier fraction are bounded, with the margin GlRender.MatchesTheCpuReferenceRenderer uses).
/// The image must show something (`min_lit` pixels), else the comparison proves nothing.
/// `dti` and `d` render another tensor volume (the same one, uploaded) instead of the phantom.
Diff expect_matches_reference(const std::string& what, const Scene& s, const Camera& c,
                              const Tolerance& tol, int min_lit = 200,
                              const TensorVolume* dti = nullptr, GpuDataset* d = nullptr) {
    const Image gpu = render_gpu(s, c, d);
    const Image cpu = render_cpu(s, c, dti);
    const Diff diff = compare(gpu, cpu);
    print(what.c_str(), diff);
    EXPECT_GE(lit_pixels(cpu, s.background), min_lit) << what << ": the image shows too little";
    if (on_llvmpipe()) {
        EXPECT_LE(diff.max, tol.max) << what;
        EXPECT_LE(diff.mean, tol.mean) << what;
        EXPECT_LE(diff.over, tol.over) << what;
    } else {
        EXPECT_LE(diff.mean, std::max(0.5, tol.mean)) << what;
        EXPECT_LE(diff.over, std::max(0.005, tol.over)) << what;
    }
    return diff;
}

// Float vs double where nothing is discontinuous: one rounding step, two where two rounded
// quantities add (see the file comment; measured on llvmpipe with skipping off: max 1-2).
constexpr Tolerance kSmooth{2, 0.02, 0.0};
// MRI shading: the gradient is stored as fp16 (2^-11 relative), which moves the normal by about
// 5e-4 rad; the specular term |n.h|^shininess (24) amplifies that to about 1 % of its value at
// grazing highlights: a few levels (measured: max 3 at half-voxel MRI steps, 5 at the 1 mm steps
// the tensor grid sets when both layers are on; mean 0.01).
constexpr Tolerance kShaded{6, 0.02, 0.0};
// The contour lens: (1 - |n.v|)^k is steep at grazing angles (slope up to k) and jumps to 1
// where |g| falls to 1e-5, so a sample whose fp16 gradient sits at that threshold or at a
// grazing angle can move a pixel by tens of levels; such pixels are rare (measured: max 14 on
// one channel of 19200, mean 0.003).
constexpr Tolerance kContour{32, 0.03, 0.001};

// ---- the DTI layer --------------------------------------------------------------------------

TEST(GlFeatures, EveryMeasureMatchesTheReference) {
    REQUIRE_GL();
    struct Case {
        protocol::Measure m;
        protocol::Curve tf;
        Tolerance tol;
        int min_lit = 200;
    };
    // cs and md make the isotropic tissue visible, where e1 (the colour) is ill-conditioned: a
    // few partial-volume samples near the bundles have eigenvalue gaps at float rounding level and
    // the float solver picks another direction there (measured with skipping off: cs max 13 on
    // 10 pixels, md max 3).
    const Tolerance near_isotropic{16, 0.02, 0.0002};
    const std::vector<Case> cases{
        {protocol::Measure::fa, ramp(0.25f, 0.7f, 0.5f), kSmooth},
        {protocol::Measure::ra, ramp(0.2f, 0.8f, 0.5f), kSmooth},
        {protocol::Measure::cl, ramp(0.15f, 0.6f, 0.5f), kSmooth},
        {protocol::Measure::cp, ramp(0.02f, 0.25f, 0.5f), kSmooth, 40},  // planar: crossings only
        {protocol::Measure::cs, ramp(0.6f, 1.0f, 0.15f), near_isotropic},
        {protocol::Measure::md, ramp(0.5e-3f, 3e-3f, 0.2f), near_isotropic},
    };
    for (const Case& k : cases) {
        Scene s = base_scene();
        s.dti.measure = k.m;
        s.dti.transfer.opacity = k.tf;
        expect_matches_reference(std::string("measure ") + std::string(to_string(k.m)), s, kOblique,
                                 k.tol, k.min_lit);
    }
}

TEST(GlFeatures, BrightnessModulationMatchesTheReference) {
    REQUIRE_GL();
    Scene s = base_scene();
    s.dti.transfer.brightness = protocol::Curve{{{0.3f, 0.4f}, {0.6f, 1.0f}, {0.9f, 1.8f}}};
    expect_matches_reference("brightness(fa)", s, kOblique, kSmooth);
    s.dti.measure = protocol::Measure::cl;
    s.dti.transfer.opacity = ramp(0.15f, 0.6f, 0.5f);
    s.dti.transfer.brightness = protocol::Curve{{{0.0f, 0.3f}, {0.7f, 1.5f}}};
    expect_matches_reference("brightness(cl)", s, kOblique, kSmooth);
}

protocol::DirectionFilter filter(glm::vec3 dir, float cutoff, float sharpness, bool hide = false,
                                 bool mirrored = false,
                                 protocol::SmoothStepKind kind = protocol::SmoothStepKind::cubic) {
    protocol::DirectionFilter f;
    f.direction = glm::normalize(dir);
    f.cutoff_deg = cutoff;
    f.sharpness = sharpness;
    f.hide = hide;
    f.mirrored = mirrored;
    f.kind = kind;
    return f;
}

TEST(GlFeatures, DirectionalFiltersMatchTheReference) {
    REQUIRE_GL();
    using K = protocol::SmoothStepKind;
    struct Case {
        const char* name;
        std::vector<protocol::DirectionFilter> filters;
        float context;
    };
    const std::vector<Case> cases{
        {"keep z cubic", {filter({0, 0, 1}, 30, 0.5f)}, 0.0f},
        {"keep z degree9 context .2",
         {filter({0, 0, 1}, 30, 0.5f, false, false, K::degree9)},
         0.2f},
        {"hide x", {filter({1, 0, 0}, 40, 0.5f, true)}, 0.0f},
        {"keep mirrored (1,0,1) context .3", {filter({1, 0, 1}, 25, 0.6f, false, true)}, 0.3f},
        {"keep y + keep z, hide mirrored x",
         {filter({0, 1, 0}, 30, 0.5f), filter({0, 0, 1}, 20, 0.3f, false, false, K::degree9),
          filter({1, 0, 0.3f}, 35, 0.4f, true, true)},
         0.1f},
    };
    for (const Case& k : cases) {
        Scene s = base_scene();
        s.dti.filters = k.filters;
        s.dti.context = k.context;
        expect_matches_reference(std::string("filters: ") + k.name, s, kOblique, kSmooth, 100);
    }
}

TEST(GlFeatures, FaClipMatchesTheReference) {
    REQUIRE_GL();
    // A hard threshold: samples whose FA is within rounding of it flip (see the file comment).
    const Tolerance flips{64, 0.05, 0.002};
    Scene s = base_scene();
    s.dti.transfer.opacity = ramp(0.1f, 0.6f, 0.5f);
    s.dti.fa_clip = 0.35f;
    expect_matches_reference("fa_clip .35 (fa)", s, kOblique, flips);
    s.dti.measure = protocol::Measure::md;
    s.dti.transfer.opacity = ramp(0.3e-3f, 1.0e-3f, 0.4f);
    s.dti.fa_clip = 0.3f;
    expect_matches_reference("fa_clip .3 (md)", s, kOblique, flips);
}

TEST(GlFeatures, ClipPlanesMatchTheReference) {
    REQUIRE_GL();
    // A sample within rounding of a plane may flip (see the file comment).
    const Tolerance flips{64, 0.05, 0.002};
    Scene s = base_scene();
    protocol::ClipPlane a;
    a.normal = {1, 0, 0};
    a.offset_mm = 3.0f;
    s.clip_planes = {a};
    expect_matches_reference("clip x > 3", s, kOblique, flips);
    protocol::ClipPlane b;
    b.normal = {0, 0.4f, 1};
    b.offset_mm = 12.0f;
    protocol::ClipPlane c;
    c.normal = {-1, -1, 0};
    c.offset_mm = 25.0f;
    s.clip_planes = {a, b, c};
    expect_matches_reference("three planes", s, kOblique, flips);
}

// ---- the MRI layer ----------------------------------------------------------------------------

Scene mri_scene(bool with_dti) {
    Scene s = base_scene();
    s.dti.enabled = with_dti;
    s.mri.enabled = true;
    s.mri.transfer.opacity = protocol::Curve{{{0.3f, 0.0f}, {0.8f, 0.05f}, {1.0f, 0.12f}}};
    return s;
}

protocol::Tf2d tf2d(std::vector<float> x, std::vector<float> y, std::vector<float> opacity) {
    protocol::Tf2d t;
    t.x = std::move(x);
    t.y = std::move(y);
    t.opacity = std::move(opacity);
    return t;
}

TEST(GlFeatures, MriTransferFunctionsMatchTheReference) {
    REQUIRE_GL();
    Scene s = mri_scene(false);
    expect_matches_reference("mri value, MRI only", s, kOblique, kSmooth);
    s.dti.enabled = true;
    expect_matches_reference("mri value + dti", s, kOblique, kSmooth);
    s.mri.kind = protocol::MriTransferKind::value_fa;
    s.mri.transfer2d = tf2d({0.3f, 0.7f, 1.0f}, {0.0f, 0.3f, 0.6f},
                            {0.0f, 0.005f, 0.01f, 0.0f, 0.1f, 0.2f, 0.0f, 0.3f, 0.5f});
    s.dti.enabled = false;
    expect_matches_reference("mri value x fa", s, kOblique, kSmooth);
    s.mri.kind = protocol::MriTransferKind::value_gradient;
    s.mri.transfer2d = tf2d({0.2f, 0.6f, 1.0f}, {0.0f, 0.05f, 0.2f},
                            {0.0f, 0.0f, 0.0f, 0.0f, 0.05f, 0.1f, 0.0f, 0.3f, 0.5f});
    expect_matches_reference("mri value x gradient", s, kOblique, kSmooth);
}

TEST(GlFeatures, MriShadingMatchesTheReference) {
    REQUIRE_GL();
    Scene s = mri_scene(false);
    s.mri.shading.enabled = true;
    expect_matches_reference("shading headlight", s, kOblique, kShaded);
    s.mri.shading.headlight = false;
    s.mri.shading.light_dir = {1, 1, 2};
    s.mri.shading.specular = 0.5f;
    s.mri.shading.shininess = 12.0f;
    s.dti.enabled = true;
    expect_matches_reference("shading light_dir + dti", s, kOblique, kShaded);
}

// ---- the lens, importance, quality knobs ------------------------------------------------------

Scene lens_scene(protocol::LensModel model) {
    Scene s = mri_scene(true);
    s.mri.weight = 0.0f;  // the MRI only inside the lens
    s.lens.enabled = true;
    s.lens.centre = {0.45f, 0.55f};
    s.lens.radius = 0.25f;
    s.lens.edge = 0.05f;
    s.lens.model = model;
    s.lens.dti_weight = 0.3f;
    s.lens.mri_weight = 1.0f;
    if (model == protocol::LensModel::weights) {
        s.lens.mri_transfer = protocol::Tf1d{ramp(0.2f, 0.7f, 0.3f), std::nullopt};
        s.lens.dti_transfer = protocol::Tf1d{ramp(0.15f, 0.5f, 0.6f), std::nullopt};
    } else {
        s.lens.mri_transfer = protocol::Tf1d{ramp(0.2f, 0.7f, 0.5f), std::nullopt};
        s.lens.contour_exponent = 3.0f;
    }
    return s;
}

TEST(GlFeatures, MagicLensMatchesTheReference) {
    REQUIRE_GL();
    expect_matches_reference("lens weights", lens_scene(protocol::LensModel::weights), kOblique,
                             kSmooth);
    expect_matches_reference("lens contour", lens_scene(protocol::LensModel::contour), kOblique,
                             kContour);
}

TEST(GlFeatures, ImportanceCompositingMatchesTheReference) {
    REQUIRE_GL();
    Scene s = mri_scene(true);
    s.compositing = protocol::Compositing::importance;
    s.importance_strength = 0.8f;
    expect_matches_reference("importance .8", s, kOblique, kSmooth);
    s.importance_strength = 1.0f;
    s.mri.shading.enabled = true;
    expect_matches_reference("importance 1 shaded", s, kOblique, kShaded);
}

TEST(GlFeatures, JitterMatchesTheReference) {
    REQUIRE_GL();
    // Both renderers implement the same hash: the lattices are the same per pixel.
    Scene s = base_scene();
    s.quality.jitter = true;
    expect_matches_reference("jitter, dti", s, kOblique, kSmooth);
    s = mri_scene(true);
    s.quality.jitter = true;
    expect_matches_reference("jitter, dti + mri", s, kOblique, kSmooth);
    // And it does something: the image differs from the unjittered one.
    Scene off = s;
    off.quality.jitter = false;
    EXPECT_GT(compare(render_gpu(s, kOblique), render_gpu(off, kOblique)).pixels, 200u);
}

// ---- empty-space skipping --------------------------------------------------------------------

/// Empty-space skipping skips only samples of zero opacity, which add nothing: the image must
/// not change. The program differs (ESS 1 vs 0) but each taken sample is computed by the same
/// code, so the images are expected to be identical; at most a handful of channels may move by
/// one level (a different instruction schedule).
void expect_skipping_changes_nothing(const std::string& what, Scene s, const Camera& c,
                                     GpuDataset* d = nullptr) {
    s.quality.empty_space_skipping = true;
    const Image on = render_gpu(s, c, d);
    s.quality.empty_space_skipping = false;
    const Image off = render_gpu(s, c, d);
    const Diff diff = compare(on, off);
    print(("ESS on vs off: " + what).c_str(), diff);
    EXPECT_GE(lit_pixels(off, s.background), 200) << what << ": the image shows too little";
    EXPECT_LE(diff.max, 1) << what;
    EXPECT_LE(diff.changed, 8u) << what;
}

TEST(GlFeatures, EmptySpaceSkippingDoesNotChangeTheImage) {
    REQUIRE_GL();
    Scene s = base_scene();
    expect_skipping_changes_nothing("default (fa)", s, kOblique);
    Scene cl = s;
    cl.dti.measure = protocol::Measure::cl;
    cl.dti.transfer.opacity = ramp(0.15f, 0.6f, 0.5f);
    expect_skipping_changes_nothing("cl", cl, kOblique);
    Scene clip = s;
    clip.dti.transfer.opacity = ramp(0.1f, 0.6f, 0.5f);
    clip.dti.fa_clip = 0.35f;
    expect_skipping_changes_nothing("fa_clip", clip, kOblique);
    // Measures that make the whole brain visible reach the blocks at the faces of the grid.
    Scene cs = s;
    cs.dti.measure = protocol::Measure::cs;
    cs.dti.transfer.opacity = ramp(0.6f, 1.0f, 0.15f);
    expect_skipping_changes_nothing("cs", cs, kOblique);
    expect_skipping_changes_nothing("mri only", mri_scene(false), kOblique);
    expect_skipping_changes_nothing("mri + dti", mri_scene(true), kOblique);
    Scene imp = mri_scene(true);
    imp.compositing = protocol::Compositing::importance;
    expect_skipping_changes_nothing("importance", imp, kOblique);
    expect_skipping_changes_nothing("lens", lens_scene(protocol::LensModel::weights), kOblique);
}

// ---- helpers for the property tests ----------------------------------------------------------

/// The pixels (y * width + x) whose rays pass within `radius` mm of `p`, in front of the eye.
std::vector<int> pixels_near(const Camera& c, int width, int height, const glm::dvec3& p,
                             double radius) {
    const CameraModel cam = make_camera(c, width, height);
    std::vector<int> out;
    for (int y = 0; y < height; ++y) {
        for (int x = 0; x < width; ++x) {
            const Ray r = pixel_ray(cam, x, y);
            const glm::dvec3 v = p - r.origin;
            if (glm::dot(v, r.direction) > 0.0 && glm::length(glm::cross(v, r.direction)) < radius)
                out.push_back(y * width + x);
        }
    }
    return out;
}

/// The largest channel difference of pixel `i` (y * width + x).
int pixel_diff(const Image& a, const Image& b, int i) {
    int m = 0;
    for (std::size_t c = 0; c < 4; ++c) {
        const std::size_t k = static_cast<std::size_t>(i) * 4 + c;
        m = std::max(m, std::abs(int(a.rgba[k]) - int(b.rgba[k])));
    }
    return m;
}

/// Where the ray of pixel (x, y) crosses the plane p[axis] = value.
glm::dvec3 ray_at(const CameraModel& cam, int x, int y, int axis, double value) {
    const Ray r = pixel_ray(cam, x, y);
    return r.origin + r.direction * ((value - r.origin[axis]) / r.direction[axis]);
}

bool red_dominant(const std::uint8_t* p) {
    return p[0] > 2 * std::max(p[1], p[2]) && p[0] > 40;
}
bool blue_dominant(const std::uint8_t* p) {
    return p[2] > 2 * std::max(p[0], p[1]) && p[2] > 40;
}

Image flip_horizontally(const Image& img) {
    Image out = img;
    for (int y = 0; y < img.height; ++y) {
        for (int x = 0; x < img.width; ++x) {
            std::copy_n(img.pixel(img.width - 1 - x, y), 4,
                        &out.rgba[(static_cast<std::size_t>(y) * img.width + x) * 4]);
        }
    }
    return out;
}

std::expected<GpuDataset, std::string> upload_volume(const TensorVolume& v,
                                                     const ScalarVolume* mri = nullptr) {
    return world().renderer->upload(&v, mri, TensorPrecision::fp32, MriFormat::unorm16);
}

// ---- solvers ----------------------------------------------------------------------------------

/// The phantom's tensors turned by the rotation `r` (D -> R D R^T in double, on the same grid):
/// no bundle lies in a coordinate plane any more. Isotropic tensors stay exactly isotropic (as
/// R c I R^T = c I; rounding would give them off-diagonal components of 1e-16 c).
TensorVolume rotated_tensors(const TensorVolume& v, const glm::dmat3& r) {
    TensorVolume out = v;
    for (std::size_t i = 0; i < v.grid.voxel_count(); ++i) {
        const Tensor6<float> t = v.at(i);
        if (t.xy == 0.0f && t.xz == 0.0f && t.yz == 0.0f && t.xx == t.yy && t.yy == t.zz)
            continue;
        const glm::dmat3 d(t.xx, t.xy, t.xz, t.xy, t.yy, t.yz, t.xz, t.yz, t.zz);
        const glm::dmat3 e = r * d * glm::transpose(r);
        out.set(i, {static_cast<float>(e[0][0]), static_cast<float>(e[0][1]),
                    static_cast<float>(e[0][2]), static_cast<float>(e[1][1]),
                    static_cast<float>(e[1][2]), static_cast<float>(e[2][2])});
    }
    return out;
}

/// The phantom turned by 0.45 rad about (1, 2, 3).
const TensorVolume& turned_phantom() {
    static const TensorVolume v = rotated_tensors(
        world().phantom.dti,
        glm::dmat3(glm::rotate(glm::dmat4(1.0), 0.45, glm::normalize(glm::dvec3(1, 2, 3)))));
    return v;
}

TEST(GlFeatures, RobustAndHasanSolversAgainstTheReference) {
    REQUIRE_GL();
    const TensorVolume& turned = turned_phantom();
    auto gpu_turned = upload_volume(turned);
    ASSERT_TRUE(gpu_turned) << gpu_turned.error();
    // As EveryMeasureMatchesTheReference: cs makes near-isotropic samples visible.
    const Tolerance near_isotropic{16, 0.02, 0.0002};
    // Hasan's closed form, cs: near isotropy v = (I1/3)^2 - I2/3 cancels, so eigenvalue gaps
    // below sqrt(eps) ~ 3e-4 of the eigenvalues are noise and the partial-volume samples next to
    // the bundles get another e1 (colour) than the reference's (measured: max 22 on 0.13 % of
    // the channels, mean 0.07): twice that.
    const Tolerance hasan_near_isotropic{32, 0.2, 0.003};
    // Hasan, fa: the phantom's fibres are axially symmetric (l2 = l3), where the paper's
    // acos argument s / v^1.5 is +-1 exactly and float rounding puts about a quarter of the
    // samples past it (float eigen_hasan on the CPU fails on 1802 of the 6700 voxels with FA >
    // 0.3 of the turned phantom). Those samples are drawn as isotropic (FA = 0:
    // transparent), a rounding lottery: no bound on the largest difference, the mean and the
    // outlier fraction at twice the measured (mean 1.0, 3.2 %); what is bounded exactly is the
    // sign (below).
    const Tolerance hasan_prolate{255, 2.0, 0.065};
    struct Case {
        protocol::Measure m;
        protocol::Curve tf;
    };
    const std::vector<Case> cases{{protocol::Measure::fa, ramp(0.25f, 0.7f, 0.5f)},
                                  {protocol::Measure::cs, ramp(0.6f, 1.0f, 0.15f)}};
    for (const Case& k : cases) {
        const std::string m(to_string(k.m));
        const bool isotropy_visible = k.m == protocol::Measure::cs;
        Scene s = base_scene();
        s.dti.measure = k.m;
        s.dti.transfer.opacity = k.tf;
        s.quality.solver = protocol::Solver::robust;
        const Tolerance tight = isotropy_visible ? near_isotropic : kSmooth;
        expect_matches_reference("robust " + m, s, kOblique, tight);
        expect_matches_reference("robust, turned phantom, " + m, s, kOblique, tight, 200, &turned,
                                 &*gpu_turned);

        s.quality.solver = protocol::Solver::hasan;
        expect_matches_reference("hasan, turned phantom, " + m, s, kOblique,
                                 isotropy_visible ? hasan_near_isotropic : hasan_prolate, 200,
                                 &turned, &*gpu_turned);
        if (isotropy_visible)
            continue;
        // Its failures are drawn as isotropic (FA = 0), so it can only remove opacity: per
        // pixel, alpha <= the reference's + 1 rounding level (transparent background; no early
        // termination, which would stop the reference earlier than a ray with holes).
        Scene t = s;
        t.background = {0, 0, 0, 0};
        t.quality.termination = 1.0f;
        const Image gpu = render_gpu(t, kOblique, &*gpu_turned);
        const Image cpu = render_cpu(t, kOblique, &turned);
        int above = 0, below = 0;
        for (std::size_t i = 3; i < gpu.rgba.size(); i += 4) {
            above += gpu.rgba[i] > cpu.rgba[i] + 1;
            below += gpu.rgba[i] + 1 < cpu.rgba[i];
        }
        std::printf("hasan, turned phantom, %s: alpha above the reference %d px, below %d px\n",
                    m.c_str(), above, below);
        EXPECT_EQ(above, 0) << m;
        EXPECT_GT(below, 50) << m << ": the failures the tolerance allows for did not happen";
        EXPECT_GE(lit_pixels(gpu, t.background), lit_pixels(cpu, t.background) * 9 / 10) << m;
        // On the axis-aligned phantom every bundle tensor has two zero off-diagonal components
        // (the bundles lie in coordinate planes), so the paper's eigenvector products all vanish:
        // every sample fails, is isotropic, and nothing is drawn.
        s.quality.solver = protocol::Solver::robust;
        EXPECT_GE(lit_pixels(render_gpu(s, kOblique)), 200) << m;
        s.quality.solver = protocol::Solver::hasan;
        EXPECT_EQ(lit_pixels(render_gpu(s, kOblique)), 0) << m;
    }
}

TEST(GlFeatures, FastSolverDiffersWhereDirectionsChange) {
    REQUIRE_GL();
    // The fast solver interpolates per-voxel eigenvalues and major eigenvectors instead of the
    // tensor: exact (to rounding) where the eight voxels around a sample share e1, wrong where
    // e1 changes from voxel to voxel.
    const PhantomGeometry& g = world().phantom.geometry;
    const double theta = std::asin(g.cst_x / g.cc_radius);
    const glm::dvec3 crossing(g.cst_x, g.cst_y, g.cc_centre_z - g.cc_radius * std::cos(theta));
    const glm::vec3 cr(crossing);
    constexpr int kSize = 80;

    // (1) The surface of a tract, seen from the side, away from the crossing. The partial-volume
    // tensor of a vertical tract and isotropic tissue has e1 = z exactly: the reference is pure
    // blue (r = g = 0). The isotropic voxels carry the e1 = +x convention, which the fast solver
    // blends into the tract's surface voxels: their pixels turn red. At a sample halfway between
    // a tract voxel and a tissue voxel the interpolated vector is (0.7, 0, 0.7), 180 levels of
    // red at half the core's opacity; a grazing ray composites a few (measured: 26-29 on
    // the outermost pixel of every row). Required: 16 (robust: 0), while the core pixels, whose
    // rays cross the surface shell only briefly, stay within 4 (measured <= 2).
    {
        const Camera side = camera(cr + glm::vec3(200, 0, 0), {0, 0, 1}, cr);
        Scene s = base_scene(kSize);
        const Image cpu = render_cpu(s, side);
        const Image robust = render_gpu(s, side);
        s.quality.solver = protocol::Solver::fast;
        const Image fast = render_gpu(s, side);
        const CameraModel cam = make_camera(side, kSize, kSize);
        int rows = 0, rows_red = 0, core = 0;
        for (int y = 0; y < kSize; ++y) {
            int row_pixels = 0, row_red = 0;
            for (int x = 0; x < kSize; ++x) {
                const glm::dvec3 p = ray_at(cam, x, y, 0, g.cst_x);
                const double dy = std::abs(p.y - g.cst_y);
                // Clear of the callosum and the cingula (z in [-5, 18]) and of the tract's ends.
                const bool clear =
                    (p.z > 22.0 && p.z < g.cst_z1 - 4.0) || (p.z < -10.0 && p.z > g.cst_z0 + 4.0);
                if (!clear || dy > g.cst_tube + 1.0)
                    continue;
                const auto* c = cpu.pixel(x, y);
                const auto* f = fast.pixel(x, y);
                EXPECT_EQ(c[0], 0) << x << "," << y;
                EXPECT_EQ(c[1], 0) << x << "," << y;
                EXPECT_LE(robust.pixel(x, y)[0], 1) << x << "," << y;
                ++row_pixels;
                row_red = std::max(row_red, int(f[0]));
                if (dy < 1.5) {
                    ++core;
                    EXPECT_LE(f[0], 4) << "core pixel " << x << "," << y;
                }
            }
            if (row_pixels > 0) {
                ++rows;
                rows_red += row_red >= 16;
            }
        }
        std::printf("fast, tract surface: %d of %d rows with red >= 16, %d core pixels\n", rows_red,
                    rows, core);
        EXPECT_GE(rows, 30);
        EXPECT_GE(core, 30);
        EXPECT_EQ(rows_red, rows);
        // Elsewhere the error is confined to the one-voxel shells where e1 changes (bundle
        // surfaces, the crossings): measured mean 0.49, 2.1 % of the channels beyond 8 levels.
        const Diff d = compare(fast, cpu);
        print("fast vs reference, side view", d);
        EXPECT_LE(d.mean, 1.0);
        EXPECT_LE(d.over, 0.04);
    }

    // (2) The crossing of the callosum with a tract, cut open by a clip plane just in front of
    // the tract's axis and seen from the front. The voxels there hold both bundles with weights
    // that change from voxel to voxel, so e1 turns by up to 60 degrees between neighbours; the
    // tensor mean of two fibres 60 degrees apart has FA 0.61 where interpolated eigenvalues keep
    // 0.82 (a fifth less opacity on the FA ramp), and the interpolated vectors depend on their
    // arbitrary signs. Measured within 6 mm of the crossing: max 25 levels, mean 6.2 (of each
    // pixel's largest channel difference); required: 10 and 2.5, where robust differs by at
    // most 1 rounding level.
    {
        const Camera front = camera(cr + glm::vec3(0, 200, 0), {0, 0, 1}, cr);
        Scene s = base_scene(kSize);
        protocol::ClipPlane cut;
        cut.normal = {0, 1, 0};
        cut.offset_mm = static_cast<float>(g.cst_y + 2.3);
        s.clip_planes = {cut};
        const Image cpu = render_cpu(s, front);
        const Image robust = render_gpu(s, front);
        s.quality.solver = protocol::Solver::fast;
        const Image fast = render_gpu(s, front);
        const std::vector<int> near = pixels_near(front, kSize, kSize, crossing, 6.0);
        int robust_max = 0, fast_max = 0;
        double fast_mean = 0.0;
        for (int i : near) {
            robust_max = std::max(robust_max, pixel_diff(robust, cpu, i));
            fast_max = std::max(fast_max, pixel_diff(fast, cpu, i));
            fast_mean += pixel_diff(fast, cpu, i);
        }
        fast_mean /= static_cast<double>(std::max<std::size_t>(1, near.size()));
        std::printf(
            "fast, crossing (%zu px): max %d, mean of the largest channel %.2f; robust "
            "max %d\n",
            near.size(), fast_max, fast_mean, robust_max);
        ASSERT_GE(near.size(), 30u);
        EXPECT_LE(robust_max, 1);
        EXPECT_GE(fast_max, 10);
        EXPECT_GE(fast_mean, 2.5);
        const Diff d = compare(fast, cpu);
        print("fast vs reference, crossing cut open", d);
        EXPECT_LE(d.mean, 1.0);  // measured 0.34, 1.2 % beyond 8 levels
        EXPECT_LE(d.over, 0.04);
    }
}

// ---- the reduced resolution ------------------------------------------------------------------

/// `img` scaled to width x height as a bilinear GL_LINEAR blit does: pixel centres aligned,
/// clamped to the edge texels.
Image bilinear_upscale(const Image& img, int width, int height) {
    Image out;
    out.width = width;
    out.height = height;
    out.rgba.resize(static_cast<std::size_t>(width) * height * 4);
    for (int y = 0; y < height; ++y) {
        const double v = std::clamp((y + 0.5) * img.height / height - 0.5, 0.0,
                                    static_cast<double>(img.height - 1));
        const int y0 = std::min(static_cast<int>(v), img.height - 1);
        const int y1 = std::min(y0 + 1, img.height - 1);
        const double fy = v - y0;
        for (int x = 0; x < width; ++x) {
            const double u = std::clamp((x + 0.5) * img.width / width - 0.5, 0.0,
                                        static_cast<double>(img.width - 1));
            const int x0 = std::min(static_cast<int>(u), img.width - 1);
            const int x1 = std::min(x0 + 1, img.width - 1);
            const double fx = u - x0;
            for (std::size_t c = 0; c < 4; ++c) {
                const double top = (1 - fx) * img.pixel(x0, y0)[c] + fx * img.pixel(x1, y0)[c];
                const double bottom = (1 - fx) * img.pixel(x0, y1)[c] + fx * img.pixel(x1, y1)[c];
                out.rgba[(static_cast<std::size_t>(y) * width + x) * 4 + c] =
                    static_cast<std::uint8_t>(std::lround((1 - fy) * top + fy * bottom));
            }
        }
    }
    return out;
}

TEST(GlFeatures, HalfResolutionIsScaledUpToTheViewport) {
    REQUIRE_GL();
    Scene s = base_scene();
    s.viewport = {80, 64};
    s.quality.resolution_scale = 0.5f;
    // Against the full-size reference: the 40 x 32 image holds a quarter of the rays, and the
    // bilinear scale blurs every edge over about two delivered pixels, by up to the edge's
    // contrast (the bundles are a few pixels wide: many of their pixels are edge pixels).
    // Measured: mean 2.3 levels, 5.0 % of the channels beyond 8 levels; bound 1.5x that. What
    // pins the image down is the next check.
    const Image half = render_gpu(s, kOblique);
    ASSERT_EQ(half.width, 80);
    ASSERT_EQ(half.height, 64);
    ASSERT_EQ(half.rgba.size(), std::size_t{80} * 64 * 4);
    const Diff d = compare(half, render_cpu(s, kOblique));
    print("resolution_scale .5 vs full-size reference", d);
    EXPECT_LE(d.mean, 3.5);
    EXPECT_LE(d.over, 0.075);
    // What it is exactly: the floor(s W) x floor(s H) image (here of an odd viewport: 40 x 31),
    // scaled up bilinearly. One level for the blit's own rounding.
    for (const protocol::Viewport vp : {protocol::Viewport{80, 64}, protocol::Viewport{81, 63}}) {
        s.viewport = vp;
        s.quality.resolution_scale = 0.5f;
        const Image up = render_gpu(s, kOblique);
        EXPECT_EQ(up.width, vp.width);
        EXPECT_EQ(up.height, vp.height);
        Scene small = s;
        small.viewport = {vp.width / 2, vp.height / 2};
        small.quality.resolution_scale = 1.0f;
        const Image low = render_gpu(small, kOblique);
        const Diff e = compare(up, bilinear_upscale(low, vp.width, vp.height));
        print(("reduced " + std::to_string(vp.width) + "x" + std::to_string(vp.height) +
               " vs the small image scaled up")
                  .c_str(),
              e);
        EXPECT_LE(e.max, 1);
        // And the scale did something: not the full-size image.
        s.quality.resolution_scale = 1.0f;
        EXPECT_GT(compare(up, render_gpu(s, kOblique)).over, 0.02);
    }
}

// ---- directional filters: properties ---------------------------------------------------------

/// The callosal arc seen from the front: pixels whose rays cross its front part (at y =
/// cc_half_length - 3) inside the tube (1.5 mm margin) where it runs within 20 degrees of
/// left-right.
std::vector<int> callosal_arc_pixels(const Camera& c, int size) {
    const PhantomGeometry& g = world().phantom.geometry;
    const CameraModel cam = make_camera(c, size, size);
    std::vector<int> out;
    for (int y = 0; y < size; ++y) {
        for (int x = 0; x < size; ++x) {
            const glm::dvec3 p = ray_at(cam, x, y, 1, g.cc_half_length - 3.0);
            const double r = std::hypot(p.x, p.z - g.cc_centre_z);
            const double angle =
                std::atan2(std::abs(p.x), g.cc_centre_z - p.z) * 180.0 / std::numbers::pi;
            if (std::abs(r - g.cc_radius) < g.cc_tube - 1.5 && angle < 20.0)
                out.push_back(y * size + x);
        }
    }
    return out;
}

TEST(GlFeatures, HidingLeftRightRemovesTheRedOfTheCallosum) {
    REQUIRE_GL();
    // From the front the callosum's front face is the first bundle along these rays and nothing
    // anisotropic lies behind it there (the tracts are at |x| = 22, the cingula at z = 14).
    // Where it runs within 20 degrees of left-right, e1 = (cos a, 0, sin a) is red-dominant
    // (r > 2 b for a < 26.6 degrees). The hide filter (40 degrees, sharpness 0.5) has weight 1
    // up to 28 degrees from x: every such sample is removed, and the samples it keeps (beyond
    // 28 degrees in the coronal plane) have r < 1.9 b, so no composite of them is red-dominant.
    constexpr int kSize = 96;
    const Camera front = camera({0, 300, 0}, {0, 0, 1});
    const std::vector<int> arc = callosal_arc_pixels(front, kSize);
    ASSERT_GE(arc.size(), 40u);
    Scene s = base_scene(kSize);
    const Image plain = render_gpu(s, front);
    s.dti.filters = {filter({1, 0, 0}, 40, 0.5f, true)};
    const Image hidden = render_gpu(s, front);
    std::size_t red_plain = 0, red_hidden = 0, red_hidden_anywhere = 0;
    for (int i : arc) {
        red_plain += red_dominant(&plain.rgba[static_cast<std::size_t>(i) * 4]);
        red_hidden += red_dominant(&hidden.rgba[static_cast<std::size_t>(i) * 4]);
    }
    for (std::size_t i = 0; i < hidden.rgba.size(); i += 4)
        red_hidden_anywhere += red_dominant(&hidden.rgba[i]);
    std::printf(
        "red-dominant over the arc (%zu px): %zu without the filter, %zu with it (%zu in "
        "the whole image)\n",
        arc.size(), red_plain, red_hidden, red_hidden_anywhere);
    EXPECT_GE(red_plain, arc.size() * 9 / 10);
    EXPECT_EQ(red_hidden, 0u);
}

TEST(GlFeatures, KeepingTheVerticalHighlightsThePyramidalTracts) {
    REQUIRE_GL();
    // From above: the tracts are seen end-on (e1 = z all along the ray, opaque), the callosum's
    // bottom between the cingula crossed vertically (about 9 mm of tube). Keep filter z, 30
    // degrees, context 0.15: the tracts have weight 1 (unchanged), the callosum (at least 50
    // degrees from z) weight 0, i.e. opacity x 0.15 per sample. Over its 9 samples (1 mm steps,
    // per-sample opacity 0.29 -> 0.038 after the step correction) the accumulated opacity drops
    // from 0.96 to 0.30: its pixels keep 0.31 of their red (measured 0.29-0.30; 8 or 10 samples
    // give 0.29 or 0.33), bound to [0.2, 0.4]: dimmed, and kept by the context.
    constexpr int kSize = 96;
    const PhantomGeometry& g = world().phantom.geometry;
    const Camera above = camera({0, 0, 260}, {0, 1, 0});
    const CameraModel cam = make_camera(above, kSize, kSize);
    Scene s = base_scene(kSize);
    const Image plain = render_gpu(s, above);
    s.dti.filters = {filter({0, 0, 1}, 30, 0.5f)};
    s.dti.context = 0.15f;
    const Image kept = render_gpu(s, above);
    int tract = 0, tract_blue = 0, cc = 0, cc_red = 0;
    for (int y = 0; y < kSize; ++y) {
        for (int x = 0; x < kSize; ++x) {
            const auto* p = plain.pixel(x, y);
            const auto* k = kept.pixel(x, y);
            const glm::dvec3 top = ray_at(cam, x, y, 2, g.cst_z1 - 2.0);
            if (std::hypot(std::abs(top.x) - g.cst_x, top.y - g.cst_y) < g.cst_tube - 2.0) {
                ++tract;
                tract_blue += blue_dominant(k);
                EXPECT_GE(int(k[2]), int(p[2]) - 2) << "tract pixel " << x << "," << y;
            }
            const glm::dvec3 bottom = ray_at(cam, x, y, 2, g.cc_centre_z - g.cc_radius);
            if (std::abs(bottom.x) < 4.0 && std::abs(bottom.y) < g.cc_half_length - 4.0) {
                ++cc;
                cc_red += red_dominant(p);
                EXPECT_LE(k[0], 0.4 * p[0]) << "callosum pixel " << x << "," << y;
                EXPECT_GE(k[0], 0.2 * p[0]) << "callosum pixel " << x << "," << y;
            }
        }
    }
    std::printf("tracts: %d/%d blue-dominant; callosum: %d px (%d red-dominant unfiltered)\n",
                tract_blue, tract, cc, cc_red);
    ASSERT_GE(tract, 12);
    ASSERT_GE(cc, 40);
    EXPECT_EQ(tract_blue, tract);
    EXPECT_GE(cc_red, cc * 9 / 10);
}

TEST(GlFeatures, MirroredFiltersCommuteWithMirroring) {
    REQUIRE_GL();
    // The phantom is mirror-symmetric at x = 0 and a mirrored filter takes the larger weight of
    // v and v mirrored: rendering under the mirrored camera gives the mirror image. Jitter off
    // (its hash of (x, y) is not that of (W - 1 - x, y)); as GlRender.MirroredCameraGivesThe-
    // MirroredImage: the sample points mirror exactly, one level for fp32 ray set-up.
    const Camera a = kOblique;
    const Camera b = camera({-150, 200, 120}, {0, 0, 1});
    Scene s = base_scene();
    s.dti.context = 0.2f;
    s.dti.filters = {filter({1, 0, 1}, 25, 0.6f, false, true),
                     filter({0, 0.3f, 1}, 20, 0.5f, false, true, protocol::SmoothStepKind::degree9),
                     filter({0.4f, 1, 0}, 30, 0.5f, true, true)};
    const Image ia = render_gpu(s, a);
    const Diff d = compare(ia, flip_horizontally(render_gpu(s, b)));
    print("mirrored filters, mirrored camera", d);
    EXPECT_GE(lit_pixels(ia), 100);
    if (on_llvmpipe()) {
        EXPECT_LE(d.max, 1);
        EXPECT_LT(d.mean, 0.01);
    } else {  // 8-bit texel weights round differently at mirrored positions (as GlRender)
        EXPECT_LT(d.mean, 0.1);
        EXPECT_LT(d.over, 0.002);
    }
    // Control: the oblique keep filter not mirrored keeps the right end of the arc in one view
    // and, mirrored, the left one: not the mirror image.
    s.dti.filters[0].mirrored = false;
    const Image ca = render_gpu(s, a);
    const Diff control = compare(ca, flip_horizontally(render_gpu(s, b)));
    print("control: one filter not mirrored", control);
    EXPECT_GE(lit_pixels(ca), 50);
    EXPECT_GT(control.over, 0.01);
}

// ---- the lens and clip planes change only what they should -----------------------------------

TEST(GlFeatures, TheLensChangesNothingOutsideItself) {
    REQUIRE_GL();
    // Beyond the lens's radius L = 0, and every quantity it changes is mix(outside, inside, 0),
    // i.e. exactly the outside value: pixels more than 1 px beyond the radius are identical to
    // the image without a lens (both layers on, the MRI visible outside).
    for (const auto model : {protocol::LensModel::weights, protocol::LensModel::contour}) {
        Scene s = mri_scene(true);
        const Image plain = render_gpu(s, kOblique);
        s.lens.enabled = true;
        s.lens.centre = {0.45f, 0.55f};
        s.lens.radius = 0.25f;
        s.lens.edge = 0.05f;
        s.lens.model = model;
        s.lens.dti_weight = 0.3f;
        s.lens.mri_weight = 0.6f;
        s.lens.dti_transfer = protocol::Tf1d{ramp(0.15f, 0.5f, 0.6f), std::nullopt};
        s.lens.mri_transfer = protocol::Tf1d{ramp(0.2f, 0.7f, 0.3f), std::nullopt};
        s.lens.contour_exponent = 3.0f;
        const Image lensed = render_gpu(s, kOblique);
        const int w = s.viewport.width, h = s.viewport.height;
        int outside = 0, outside_changed = 0, inside = 0, inside_changed = 0;
        for (int y = 0; y < h; ++y) {
            for (int x = 0; x < w; ++x) {
                const double d = std::hypot(x + 0.5 - s.lens.centre.x * w,
                                            y + 0.5 - s.lens.centre.y * h);  // pixels
                const int i = y * w + x;
                if (d > s.lens.radius * h + 1.0) {
                    ++outside;
                    outside_changed += pixel_diff(plain, lensed, i) != 0;
                } else if (d < (s.lens.radius - s.lens.edge) * h) {
                    ++inside;
                    inside_changed += pixel_diff(plain, lensed, i) > 8;
                }
            }
        }
        const char* name = model == protocol::LensModel::weights ? "weights" : "contour";
        std::printf("lens %s: %d of %d outside pixels changed, %d of %d inside\n", name,
                    outside_changed, outside, inside_changed, inside);
        EXPECT_GE(lit_pixels(plain), 2000) << name;
        EXPECT_EQ(outside_changed, 0) << name;
        EXPECT_GT(inside_changed, inside / 4) << name;
    }
}

TEST(GlFeatures, AMidSagittalClipPlaneRemovesExactlyOneHalf) {
    REQUIRE_GL();
    // Removing x > 0, seen by cameras on the plane x = 0: every ray stays on one side of it
    // (its x is t * dir.x). Rays into x > 0 lose every sample of both layers (the background,
    // exactly); rays into x < 0 lose none: the same samples as without the plane, one rounding
    // level for the other program. An even width keeps every pixel centre off the plane.
    protocol::ClipPlane plane;
    plane.normal = {1, 0, 0};
    plane.offset_mm = 0.0f;
    for (const Camera& c : {kFront, kAbove}) {
        Scene s = mri_scene(true);
        const Image whole = render_gpu(s, c);
        s.clip_planes = {plane};
        const Image clipped = render_gpu(s, c);
        const CameraModel cam = make_camera(c, s.viewport.width, s.viewport.height);
        int removed = 0, removed_lit = 0, kept = 0, kept_lit = 0, kept_max = 0;
        for (int y = 0; y < s.viewport.height; ++y) {
            for (int x = 0; x < s.viewport.width; ++x) {
                const auto* w = whole.pixel(x, y);
                const auto* p = clipped.pixel(x, y);
                const bool lit = std::max({w[0], w[1], w[2]}) > 8;
                if (pixel_ray(cam, x, y).direction.x > 0.0) {
                    ++removed;
                    removed_lit += lit;
                    EXPECT_TRUE(p[0] == 0 && p[1] == 0 && p[2] == 0 && p[3] == 255)
                        << x << "," << y << ": " << int(p[0]) << " " << int(p[1]) << " "
                        << int(p[2]);
                } else {
                    ++kept;
                    kept_lit += lit;
                    kept_max =
                        std::max(kept_max, pixel_diff(whole, clipped, y * s.viewport.width + x));
                }
            }
        }
        std::printf(
            "clip x > 0: %d pixels into x > 0 (%d lit without the plane), %d into x < 0 "
            "(%d lit, max change %d)\n",
            removed, removed_lit, kept, kept_lit, kept_max);
        EXPECT_EQ(removed, kept);
        EXPECT_GE(removed_lit, 400);
        EXPECT_GE(kept_lit, 400);
        EXPECT_LE(kept_max, 1);
    }
}

// ---- the context -------------------------------------------------------------------------------

TEST(GlFeatures, ContextZeroAndOneBracketTheFilteredImage) {
    REQUIRE_GL();
    // F = context + (1 - context) s: context 1 is F = 1, no filter at all (the same opacities,
    // exactly); a larger context raises every sample's opacity, so the accumulated alpha grows
    // with it per pixel (transparent background: the alpha is the volume's; no early termination,
    // which stops the more opaque ray earlier, at a lower alpha).
    Scene s = base_scene();
    s.background = {0, 0, 0, 0};
    s.quality.termination = 1.0f;
    const Image none = render_gpu(s, kOblique);
    s.dti.filters = {filter({0, 0, 1}, 30, 0.5f)};
    std::array<Image, 3> img;
    const std::array<float, 3> contexts{0.0f, 0.5f, 1.0f};
    for (std::size_t k = 0; k < 3; ++k) {
        s.dti.context = contexts[k];
        img[k] = render_gpu(s, kOblique);
    }
    EXPECT_EQ(img[2].rgba, none.rgba) << "context 1 differs from no filter";
    int violations = 0, between = 0;
    for (std::size_t i = 3; i < none.rgba.size(); i += 4) {
        const int a0 = img[0].rgba[i], a5 = img[1].rgba[i], a1 = img[2].rgba[i];
        violations += !(a0 <= a5 && a5 <= a1);
        between += a0 < a5 && a5 < a1;
    }
    std::printf("context 0 / .5 / 1: %d pixels strictly between, %d out of order\n", between,
                violations);
    EXPECT_EQ(violations, 0);
    EXPECT_GE(between, 200);
}

// ---- non-finite and isotropic input ------------------------------------------------------------

TEST(GlFeatures, NonFiniteVoxelsAndIsotropicRegionsRenderCleanly) {
    REQUIRE_GL();
    // The turned phantom (on which Hasan's solver draws something) with (a) an exactly isotropic
    // block (md 5e-3, above anything else in it) in front of the ventricles, (b) a solid block of
    // NaN voxels over the callosum's bottom, (c) NaN or Inf in one component of every 997th voxel.
    // The same volume with (b) and (c) zeroed must give identical images for every measure and
    // solver (non-finite voxels are the zero tensor); and the isotropic block must be drawn as
    // isotropic: with an md transfer function that only it reaches, every lit pixel is pure +x red
    // (e1 = +x by convention for isotropic tensors; the mixtures of the block with the isotropic
    // tissue around it are isotropic).
    static const auto volumes = [] {
        std::pair<TensorVolume, TensorVolume> v{turned_phantom(), turned_phantom()};
        auto& [bad, zeroed] = v;
        const Grid& grid = bad.grid;
        for (int k = 0; k < grid.dims.z; ++k) {
            for (int j = 0; j < grid.dims.y; ++j) {
                for (int i = 0; i < grid.dims.x; ++i) {
                    const glm::dvec3 p = grid.world(glm::dvec3(i, j, k));
                    const std::size_t vox = grid.index(i, j, k);
                    if (std::abs(p.x) < 20 && p.y > 44 && p.y < 64 && p.z > -20 && p.z < 4) {
                        bad.set(vox, isotropic_tensor(5e-3f));
                        zeroed.set(vox, isotropic_tensor(5e-3f));
                    }
                    if (std::abs(p.x) < 4 && std::abs(p.y) < 4 && p.z > -2 && p.z < 6) {
                        bad.set(vox, isotropic_tensor(std::numeric_limits<float>::quiet_NaN()));
                        zeroed.set(vox, Tensor6<float>{});
                    }
                }
            }
        }
        int n = 0;
        for (std::size_t vox = 0; vox < grid.voxel_count(); vox += 997) {
            const float poison = (n++ % 2) ? std::numeric_limits<float>::quiet_NaN()
                                           : -std::numeric_limits<float>::infinity();
            bad.components[vox * 6 + static_cast<std::size_t>(n % 6)] = poison;
            zeroed.set(vox, Tensor6<float>{});
        }
        return v;
    }();
    auto gpu_bad = upload_volume(volumes.first);
    auto gpu_zeroed = upload_volume(volumes.second);
    ASSERT_TRUE(gpu_bad) << gpu_bad.error();
    ASSERT_TRUE(gpu_zeroed) << gpu_zeroed.error();
    ASSERT_GT(gpu_bad->tensors[0]->non_finite_voxels, 500u);
    struct Case {
        protocol::Measure m;
        protocol::Curve tf;
    };
    const std::vector<Case> cases{
        {protocol::Measure::fa, ramp(0.25f, 0.7f, 0.5f)},
        {protocol::Measure::cs, ramp(0.6f, 1.0f, 0.15f)},
        {protocol::Measure::md, ramp(0.5e-3f, 3e-3f, 0.2f)},
        {protocol::Measure::md, ramp(3.5e-3f, 4.5e-3f, 0.3f)},  // the isotropic block only
    };
    const Camera view = camera({150, 260, 90}, {0, 0, 1});
    for (const auto solver :
         {protocol::Solver::robust, protocol::Solver::hasan, protocol::Solver::fast}) {
        for (std::size_t c = 0; c < cases.size(); ++c) {
            Scene s = base_scene(48);
            s.background = {0, 0, 0, 0};
            s.quality.solver = solver;
            s.dti.measure = cases[c].m;
            s.dti.transfer.opacity = cases[c].tf;
            const std::string what = std::string(to_string(solver)) + " " +
                                     std::string(to_string(cases[c].m)) + " #" + std::to_string(c);
            const Image bad = render_gpu(s, view, &*gpu_bad);
            const Image zeroed = render_gpu(s, view, &*gpu_zeroed);
            EXPECT_EQ(bad.rgba, zeroed.rgba) << what;
            int lit = 0, not_red = 0;
            for (std::size_t i = 0; i < bad.rgba.size(); i += 4) {
                const std::uint8_t* p = &bad.rgba[i];
                const bool shows = p[3] > 8;
                lit += shows;
                not_red += shows && (p[1] != 0 || p[2] != 0);
            }
            EXPECT_GE(lit, 40) << what << ": the image shows too little";
            if (c + 1 == cases.size()) {
                std::printf("%s: isotropic block %d px, %d not pure red\n", what.c_str(), lit,
                            not_red);
                EXPECT_EQ(not_red, 0) << what;
            }
        }
    }
}

// ---- resources: the program cache, lazy gradients, transfer-function tables ------------------

/// A coarse phantom (4 mm voxels, 2 mm MRI): an eighth of the voxels.
const Phantom& small_phantom() {
    static const Phantom p = make_phantom(PhantomParams{{40, 48, 36}, 4.0, 2});
    return p;
}

TEST(GlFeatures, ProgramsAreCompiledOncePerFeatureSetAndGradientsOnDemand) {
    REQUIRE_GL();
    // The cache: a renderer of its own (the shared one's depends on the tests run before), with
    // DTI-only variants (quick to compile), and no compile thread (which adds the broadest
    // variant of a family that varies: gl_program_cache_test.cpp).
    {
        RendererConfig config;
        config.async_compile = false;
        auto made = Renderer::create(ShaderLibrary::embedded(), config);
        ASSERT_TRUE(made) << made.error();
        Renderer& r = *made;
        auto frame = [&](const Scene& s) {
            auto img = r.render(*world().dataset, s, kOblique);
            EXPECT_TRUE(img) << (img ? "" : img.error());
        };
        EXPECT_EQ(r.cached_programs(), 1u);  // the default variant, built by create
        Scene a = base_scene(32);            // jitter off: not the default variant
        frame(a);
        EXPECT_EQ(r.cached_programs(), 2u) << "a new feature set";
        frame(a);
        EXPECT_EQ(r.cached_programs(), 2u) << "the same scene again";
        Scene a2 = a;  // what is a uniform or a table, not a feature
        a2.viewport = {40, 24};
        a2.dti.transfer.opacity = ramp(0.1f, 0.5f, 0.3f);
        a2.dti.weight = 0.7f;
        a2.background = {0.2f, 0.3f, 0.4f, 1.0f};
        a2.quality.samples_per_voxel = 1.5f;
        frame(a2);
        EXPECT_EQ(r.cached_programs(), 2u) << "only uniforms and tables changed";
        Scene b = a;
        b.clip_planes = {protocol::ClipPlane{}};
        frame(b);
        EXPECT_EQ(r.cached_programs(), 3u) << "one more feature";
        frame(b);
        frame(a);
        EXPECT_EQ(r.cached_programs(), 3u) << "both again";
    }

    // The variant of a DTI-only scene has no MRI layer, whether or not the dataset has an MRI;
    // features of an absent layer do not make another program.
    const Scene dti_only = base_scene(32);
    EXPECT_FALSE(Renderer::variant_for(dti_only, true).layer_mri);
    EXPECT_FALSE(Renderer::variant_for(mri_scene(true), false).layer_mri);
    EXPECT_TRUE(Renderer::variant_for(mri_scene(true), true).layer_mri);
    Scene shaded_off = dti_only;
    shaded_off.mri.shading.enabled = true;
    shaded_off.mri.kind = protocol::MriTransferKind::value_gradient;
    EXPECT_EQ(Renderer::variant_for(shaded_off, true).key(),
              Renderer::variant_for(dti_only, true).key());

    // Gradients are made by the first frame that shades, not before: a small phantom with an MRI
    // of its own (the shared dataset's gradients may exist already).
    const Phantom& small = small_phantom();
    auto up = upload_volume(small.dti, &small.t1);
    ASSERT_TRUE(up) << up.error();
    GpuDataset& d = *up;
    auto frame = [&](const Scene& s) { render_gpu(s, kOblique, &d); };
    ASSERT_TRUE(d.mri);
    EXPECT_FALSE(d.mri->gradient) << "at upload";
    frame(dti_only);
    frame(shaded_off);  // shading asked for, but of an absent layer
    EXPECT_FALSE(d.mri->gradient) << "after DTI-only frames";
    Scene unshaded = mri_scene(true);
    unshaded.viewport = {32, 32};
    frame(unshaded);
    EXPECT_FALSE(d.mri->gradient) << "after an unshaded MRI frame";
    Scene shaded = unshaded;
    shaded.mri.shading.enabled = true;
    frame(shaded);
    EXPECT_TRUE(d.mri->gradient) << "after a shaded frame";
}

TEST(GlFeatures, TransferFunctionTablesAreRebakedWhenTheyChange) {
    REQUIRE_GL();
    // A, then B (other transfer functions, the same program), then A again on one renderer: both
    // A images are the same, and B is what a fresh renderer draws for it. The occupancy grids of
    // empty-space skipping are rebuilt from the tables too.
    Scene a1 = mri_scene(true);  // 1-D tables, the phantom
    Scene b1 = a1;
    b1.dti.transfer.opacity = protocol::Curve{{{0.2f, 0.0f}, {0.5f, 0.2f}, {0.9f, 0.6f}}};
    b1.mri.transfer.opacity = ramp(0.5f, 0.9f, 0.2f);
    // 2-D tables (value x FA), on the small phantom: rebuilding an MRI occupancy grid from a
    // 2-D table costs seconds per change on llvmpipe for the full-size MRI.
    Scene a2 = mri_scene(false);
    a2.mri.kind = protocol::MriTransferKind::value_fa;
    a2.mri.transfer2d = tf2d({0.3f, 0.7f, 1.0f}, {0.0f, 0.3f, 0.6f},
                             {0.0f, 0.005f, 0.01f, 0.0f, 0.1f, 0.2f, 0.0f, 0.3f, 0.5f});
    Scene b2 = a2;
    b2.mri.transfer2d = tf2d({0.2f, 0.6f, 1.0f}, {0.0f, 0.2f, 0.5f},
                             {0.0f, 0.02f, 0.0f, 0.05f, 0.0f, 0.3f, 0.1f, 0.2f, 0.0f});
    auto small = upload_volume(small_phantom().dti, &small_phantom().t1);
    ASSERT_TRUE(small) << small.error();
    struct Case {
        const char* name;
        Scene a, b;
        GpuDataset* d;
    };
    const std::vector<Case> cases{{"1-D", a1, b1, &*world().dataset}, {"2-D", a2, b2, &*small}};
    for (const Case& k : cases) {
        const Image first = render_gpu(k.a, kOblique, k.d);
        const Image other = render_gpu(k.b, kOblique, k.d);
        const Image again = render_gpu(k.a, kOblique, k.d);
        auto fresh = Renderer::create(ShaderLibrary::embedded());
        ASSERT_TRUE(fresh) << fresh.error();
        auto fresh_b = fresh->render(*k.d, k.b, kOblique);
        ASSERT_TRUE(fresh_b) << fresh_b.error();
        EXPECT_EQ(first.rgba, again.rgba) << k.name << ": A, B, A";
        EXPECT_EQ(other.rgba, fresh_b->rgba) << k.name << ": B after A vs B on a fresh renderer";
        const Diff ab = compare(first, other);
        print((std::string(k.name) + " tables: A vs B").c_str(), ab);
        EXPECT_GT(ab.pixels, 500u) << k.name << ": B must look different";
    }
}

}  // namespace
}  // namespace tc::gl
