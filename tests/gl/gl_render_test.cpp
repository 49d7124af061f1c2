// The GPU ray caster on a real headless context (Mesa llvmpipe in CI), checked against
// properties that cannot hold by accident and against the CPU reference renderer.
#include <gtest/gtest.h>

#include <algorithm>
#include <array>
#include <cstdlib>
#include <limits>
#include <vector>

#include <unistd.h>

#include <cmath>
#include <filesystem>

#include "gl/egl_platform.hpp"
#include "gl/gl_world.hpp"
#include "gl/program.hpp"
#include "gl/renderer.hpp"
#include "raycast/cpu_raycast.hpp"
#include "volume/nifti_io.hpp"
#include "volume/phantom.hpp"
#include "volume/volume_loader.hpp"

namespace tc::gl {
namespace {

using testing::world;

Image render_gpu(const protocol::Scene& s, const protocol::Camera& c) {
    FrameTimings t;
    auto img = world().renderer->render(*world().dataset, s, c, &t);
    EXPECT_TRUE(img) << (img ? "" : img.error());
    return img ? *img : Image{};
}

/// The scene quality under which the GPU image is comparable with the CPU reference: fp32
/// tensors, a fixed lattice (jitter off) and the given samples per voxel.
protocol::Scene comparable_scene() {
    protocol::Scene s;
    s.quality.precision = protocol::Precision::fp32;
    s.quality.jitter = false;
    s.quality.solver = protocol::Solver::robust;
    return s;
}

/// A dataset of `v` alone (no MRI) at fp32.
std::optional<GpuDataset> upload_dataset(const TensorVolume& v) {
    auto d = world().renderer->upload(&v, nullptr, TensorPrecision::fp32, MriFormat::unorm16);
    EXPECT_TRUE(d) << (d ? "" : d.error());
    if (!d)
        return std::nullopt;
    return std::move(*d);
}

protocol::Camera camera(glm::vec3 eye, glm::vec3 up, glm::vec3 target = {0, 0, 0}) {
    protocol::Camera c;
    c.eye = eye;
    c.target = target;
    c.up = up;
    c.fov_deg = 35.0f;
    return c;
}

TEST(GlPlatform, ContextIsCoreProfile43OrNewer) {
    REQUIRE_GL();
    const auto& p = *world().platform;
    EXPECT_FALSE(p.renderer().empty());
    int major = 0, minor = 0;
    ASSERT_EQ(std::sscanf(p.gl_version().c_str(), "%d.%d", &major, &minor), 2) << p.gl_version();
    EXPECT_TRUE(major > 4 || (major == 4 && minor >= 3)) << p.gl_version();
    GLint mask = 0;
    glGetIntegerv(GL_CONTEXT_PROFILE_MASK, &mask);
    EXPECT_TRUE(mask & GL_CONTEXT_CORE_PROFILE_BIT);
    std::printf("GL_RENDERER: %s via %s\n", p.renderer().c_str(), p.description().c_str());
}

TEST(GlPlatform, FailureListsWhatWasTried) {
    REQUIRE_GL();
    if (world().platform->hardware())
        GTEST_SKIP() << "a hardware device exists here";
    // No hardware device on this machine: asking for one must fail and say what was tried.
    EglPlatform::Options o;
    o.prefer = EglPlatform::Preference::device;
    auto r = EglPlatform::create(o);
    ASSERT_FALSE(r);
    EXPECT_NE(r.error().find("Tried:"), std::string::npos) << r.error();
    EXPECT_NE(r.error().find("hardware EGL devices: none found"), std::string::npos) << r.error();
    ASSERT_TRUE(world().platform->make_current());
}

TEST(GlShaders, DriverErrorsPointAtTheOriginalFileAndLine) {
    REQUIRE_GL();
    const ShaderFile files[] = {
        {"top.frag",
         "#version 430 core\n#include \"lib.glsl\"\nout vec4 c;\nvoid main() { c = f(); }\n"},
        {"lib.glsl", "// helper\nvec4 f() {\n  return undefined_thing;\n}\n"},
        {"fullscreen.vert", ShaderLibrary::embedded().find("fullscreen.vert")->source},
    };
    const ShaderLibrary lib(files);
    auto p = build_program(lib, "fullscreen.vert", "top.frag");
    ASSERT_FALSE(p);
    EXPECT_NE(p.error().find("lib.glsl:3"), std::string::npos) << p.error();
    // The shader's own defaults for the variant's features; the renderer's interface names.
    std::vector<ShaderDefine> defines = Renderer::shader_interface();
    defines.push_back({"TC_VARIANT_TEST", "1"});
    auto good =
        build_program(ShaderLibrary::embedded(), "fullscreen.vert", "raycast.frag", defines);
    EXPECT_TRUE(good) << (good ? "" : good.error());
}

TEST(GlRender, OutsideTheProjectedVolumeIsBackground) {
    REQUIRE_GL();
    protocol::Scene s;
    s.viewport = {96, 80};
    s.background = {0.25f, 0.5f, 0.75f, 1.0f};
    const auto c = camera({220, 260, 180}, {0, 0, 1});
    const Image img = render_gpu(s, c);
    ASSERT_EQ(img.width, 96);
    const CameraModel cam = make_camera(c, 96, 80);
    glm::dvec3 lo, hi;
    world().phantom.dti.grid.world_bounds(lo, hi);
    int outside = 0, inside_lit = 0;
    for (int y = 0; y < img.height; ++y) {
        for (int x = 0; x < img.width; ++x) {
            double t0, t1;
            const Ray r = pixel_ray(cam, x, y);
            const auto* px = img.pixel(x, y);
            // 1 mm margin: only pixels whose rays clearly miss the volume box.
            if (!intersect_box(r, lo - 1.0, hi + 1.0, t0, t1)) {
                ++outside;
                ASSERT_EQ(px[0], 64) << x << "," << y;
                ASSERT_EQ(px[1], 128);
                ASSERT_EQ(px[2], 191);
                ASSERT_EQ(px[3], 255);
            } else if (px[0] != 64 || px[1] != 128 || px[2] != 191) {
                ++inside_lit;
            }
        }
    }
    EXPECT_GT(outside, img.width * img.height / 4);  // the test looked at many pixels
    EXPECT_GT(inside_lit, 50);                       // and the phantom is drawn
}

/// The world point where a pixel's ray crosses the plane z = h.
glm::dvec3 at_height(const CameraModel& cam, int x, int y, double h) {
    const Ray r = pixel_ray(cam, x, y);
    return r.origin + r.direction * ((h - r.origin.z) / r.direction.z);
}

TEST(GlRender, ViewFromAboveShowsRedCallosumBlueTractsGreenCingula) {
    REQUIRE_GL();
    const PhantomGeometry& g = world().phantom.geometry;
    protocol::Scene s;
    s.viewport = {128, 128};
    const auto c = camera({0, 0, 400}, {0, 1, 0});
    const Image img = render_gpu(s, c);
    const CameraModel cam = make_camera(c, 128, 128);
    struct Tally {
        int n = 0, dominant = 0;
    } cc, cst, cing;
    for (int y = 0; y < img.height; ++y) {
        for (int x = 0; x < img.width; ++x) {
            const auto* px = img.pixel(x, y);
            const int r = px[0], gr = px[1], b = px[2];
            // Over the callosum's bottom between the cingula.
            const auto p0 = at_height(cam, x, y, g.cc_centre_z - g.cc_radius);
            if (std::abs(p0.x) < 4.0 && std::abs(p0.y) < g.cc_half_length - 4.0) {
                ++cc.n;
                cc.dominant += r > gr && r > b;
            }
            // Over the top of a corticospinal tract, well inside its radius.
            const auto p1 = at_height(cam, x, y, g.cst_z1 - 2.0);
            if (std::hypot(std::abs(p1.x) - g.cst_x, p1.y - g.cst_y) < g.cst_tube - 2.0) {
                ++cst.n;
                cst.dominant += b > r && b > gr;
            }
            // Over a cingulum.
            const auto p2 = at_height(cam, x, y, g.cing_z + g.cing_tube);
            if (std::abs(std::abs(p2.x) - g.cing_x) < g.cing_tube - 2.0 &&
                std::abs(p2.y) < g.cing_half - 4.0) {
                ++cing.n;
                cing.dominant += gr > r && gr > b;
            }
        }
    }
    ASSERT_GT(cc.n, 20);
    ASSERT_GT(cst.n, 4);
    ASSERT_GT(cing.n, 20);
    std::printf("dominant colour: callosum red %d/%d, tracts blue %d/%d, cingula green %d/%d\n",
                cc.dominant, cc.n, cst.dominant, cst.n, cing.dominant, cing.n);
    EXPECT_GE(cc.dominant, cc.n * 9 / 10) << cc.dominant << "/" << cc.n;
    EXPECT_GE(cst.dominant, cst.n * 9 / 10) << cst.dominant << "/" << cst.n;
    EXPECT_GE(cing.dominant, cing.n * 9 / 10) << cing.dominant << "/" << cing.n;
}

struct Diff {
    double mean = 0.0;  // mean absolute difference per channel, in 8-bit levels
    int max = 0;
    double over = 0.0;  // fraction of channel values differing by more than `threshold`
};
Diff compare(const Image& a, const Image& b, int threshold) {
    Diff d;
    std::size_t over = 0;
    for (std::size_t i = 0; i < a.rgba.size(); ++i) {
        const int e = std::abs(int(a.rgba[i]) - int(b.rgba[i]));
        d.mean += e;
        d.max = std::max(d.max, e);
        over += e > threshold;
    }
    d.mean /= static_cast<double>(a.rgba.size());
    d.over = static_cast<double>(over) / static_cast<double>(a.rgba.size());
    return d;
}

TEST(GlRender, MatchesTheCpuReferenceRenderer) {
    REQUIRE_GL();
    // fp32 tensors and no jitter: the GPU and the reference take the same samples.
    protocol::Scene s = comparable_scene();
    s.viewport = {96, 96};
    int n = 0;
    for (const auto& c : {camera({150, 200, 120}, {0, 0, 1}), camera({0, 0, 400}, {0, 1, 0}),
                          camera({-300, 40, -60}, {0, 0, 1})}) {
        // Opaque, then a transparent and a half-transparent coloured background (components
        // chosen away from 8-bit rounding ties, where fp32 and fp64 may round apart).
        const std::array<std::array<float, 4>, 3> backgrounds{
            {{0.0f, 0.0f, 0.0f, 1.0f}, {0.0f, 0.0f, 0.0f, 0.0f}, {0.81f, 0.62f, 0.33f, 0.5f}}};
        s.background = backgrounds[static_cast<std::size_t>(n++)];
        const Image gpu = render_gpu(s, c);
        const Image cpu = render_reference(world().phantom.dti, s, c);
        ASSERT_EQ(gpu.rgba.size(), cpu.rgba.size());
        const Diff d = compare(gpu, cpu, 8);
        std::printf("GPU vs CPU reference: mean %.3f, max %d, >8 levels %.4f%%\n", d.mean, d.max,
                    100.0 * d.over);
        // Tolerance. llvmpipe filters float textures with fp32 weights: the only difference
        // from the fp64 reference is rounding, which moves a value across an 8-bit step at
        // most once (measured: max 1 level, mean 0.002). Hardware texture units use 8-bit
        // fixed-point texel weights, which the FA ramp turns into opacity differences at
        // bundle edges; there the bound is a mean under half a level and at most 0.5 % of
        // values more than 8 levels off.
        if (!world().platform->hardware()) {
            EXPECT_LE(d.max, 2);
            EXPECT_LT(d.mean, 0.02);
        } else {
            EXPECT_LT(d.mean, 0.5);
            EXPECT_LT(d.over, 0.005);
        }
    }
}

TEST(GlRender, UnitsAndNonFiniteVoxelsDoNotChangeTheImage) {
    REQUIRE_GL();
    protocol::Scene s = comparable_scene();
    s.viewport = {64, 64};
    const auto c = camera({150, 200, 120}, {0, 0, 1});
    const Image reference = render_gpu(s, c);
    auto upload_and_render = [&](const TensorVolume& v) {
        auto gpu = upload_dataset(v);
        if (!gpu)
            return Image{};
        auto img = world().renderer->render(*gpu, s, c);
        EXPECT_TRUE(img) << (img ? "" : img.error());
        return img ? *img : Image{};
    };
    // The same field in other units (m^2/s, and an absurd 1e-25 mm^2/s): FA and e1 are
    // scale-free and the textures are stored at unit scale, so the image is the same.
    for (float factor : {1e-6f, 1e-25f}) {
        TensorVolume v = world().phantom.dti;
        for (auto& x : v.components)
            x *= factor;
        const Image img = upload_and_render(v);
        EXPECT_LE(compare(img, reference, 0).max, 1) << factor;
    }
    // NaN and Inf voxels are empty space: the image equals that of zero tensors there.
    TensorVolume bad = world().phantom.dti, zeroed = world().phantom.dti;
    int n = 0;
    for (std::size_t vox = 0; vox < bad.grid.voxel_count(); vox += 997) {
        const float poison = (n++ % 2) ? std::numeric_limits<float>::quiet_NaN()
                                       : std::numeric_limits<float>::infinity();
        bad.components[vox * 6 + static_cast<std::size_t>(n % 6)] = poison;
        for (int k = 0; k < 6; ++k)
            zeroed.components[vox * 6 + static_cast<std::size_t>(k)] = 0;
    }
    auto gpu = upload_dataset(bad);
    ASSERT_TRUE(gpu);
    ASSERT_TRUE(gpu->tensors[0]);
    EXPECT_EQ(gpu->tensors[0]->non_finite_voxels, static_cast<std::size_t>(n));
    EXPECT_EQ(upload_and_render(bad).rgba, upload_and_render(zeroed).rgba);
}

TEST(GlRender, MirroredCameraGivesTheMirroredImage) {
    REQUIRE_GL();
    // Jitter off: the jitter hash of pixel (x, y) is not that of its mirror (W - 1 - x, y).
    protocol::Scene s = comparable_scene();
    s.viewport = {120, 90};
    const Image a = render_gpu(s, camera({150, 200, 120}, {0, 0, 1}));
    const Image b = render_gpu(s, camera({-150, 200, 120}, {0, 0, 1}));
    Image flipped = b;
    for (int y = 0; y < b.height; ++y) {
        for (int x = 0; x < b.width; ++x) {
            std::copy_n(b.pixel(b.width - 1 - x, y), 4,
                        &flipped.rgba[(static_cast<std::size_t>(y) * b.width + x) * 4]);
        }
    }
    const Diff d = compare(a, flipped, 4);
    std::printf("mirror symmetry: mean %.4f, max %d, >4 levels %.4f%%\n", d.mean, d.max,
                100.0 * d.over);
    // The phantom is exactly symmetric and the pixel grid is symmetric about the image centre,
    // so the sample points mirror exactly in exact arithmetic; only fp32 rounding in the ray
    // set-up differs (measured on llvmpipe: identical images). Allow one level of rounding on
    // llvmpipe; on hardware, 8-bit texel weights round differently at mirrored positions.
    if (!world().platform->hardware()) {
        EXPECT_LE(d.max, 1);
        EXPECT_LT(d.mean, 0.01);
    } else {
        EXPECT_LT(d.mean, 0.1);
        EXPECT_LT(d.over, 0.002);
    }
    // And the test has teeth: the image is not itself symmetric (an oblique view).
    const Diff self = compare(a, b, 4);
    EXPECT_GT(self.over, 0.01);
}

// ---- residency: precision knobs, MRI textures, lazy gradients --------------------------------

std::vector<float> read_texture(const Texture& t, GLenum format, int channels, std::size_t n) {
    std::vector<float> out(n * static_cast<std::size_t>(channels));
    glPixelStorei(GL_PACK_ALIGNMENT, 1);
    glGetTextureImage(t.name(), 0, format, GL_FLOAT,
                      static_cast<GLsizei>(out.size() * sizeof(float)), out.data());
    return out;
}

TEST(GlResidency, Fp16TensorsHoldHalfTheBytesAndBarelyChangeTheImage) {
    REQUIRE_GL();
    const auto& dti = world().phantom.dti;
    auto half = world().renderer->upload(dti, TensorPrecision::fp16);
    ASSERT_TRUE(half) << half.error();
    ASSERT_TRUE(world().dataset->tensors[0]);
    EXPECT_EQ(world().dataset->tensors[0]->bytes(), dti.grid.voxel_count() * 24);
    EXPECT_EQ(half->bytes(), dti.grid.voxel_count() * 12);
    // The stored components: fp16 keeps 11 significant bits of the unit-scaled values.
    const auto a16 = read_texture(half->a, GL_RGBA, 4, dti.grid.voxel_count());
    double worst = 0.0;
    for (std::size_t i = 0; i < dti.grid.voxel_count(); ++i) {
        for (int k = 0; k < 4; ++k) {
            const double exact = dti.components[i * 6 + static_cast<std::size_t>(k)] / half->scale;
            worst = std::max(worst, std::abs(a16[i * 4 + static_cast<std::size_t>(k)] - exact));
        }
    }
    // Values are at most 1 in magnitude, where one half-precision step is at most 2^-11; GL
    // lets the float-to-half conversion truncate rather than round (llvmpipe does: measured
    // 4.7e-4), so the bound is one step, not half of one.
    EXPECT_LE(worst, std::ldexp(1.0, -11) + 1e-9) << worst;
    protocol::Scene s = comparable_scene();
    s.viewport = {128, 128};
    const auto c = camera({150, 200, 120}, {0, 0, 1});
    const Image ref = render_gpu(s, c);
    // The same dataset at the fp16 knob: the renderer makes the fp16 textures on first use.
    s.quality.precision = protocol::Precision::fp16;
    const Image img = render_gpu(s, c);
    ASSERT_TRUE(world().dataset->tensors[1]);
    EXPECT_EQ(world().dataset->tensors[1]->bytes(), dti.grid.voxel_count() * 12);
    EXPECT_EQ(world().dataset->tensors[1]->scale, half->scale);
    const Diff d = compare(img, ref, 4);
    std::printf(
        "fp16 vs fp32 tensors: mean %.4f, max %d, >4 levels %.4f%% (12 vs 24 bytes/voxel)\n",
        d.mean, d.max, 100.0 * d.over);
    // FA moves by about 1e-3 under that rounding, and the opacity ramp (slope 1/0.5) and colour
    // turn it into well under a level per sample: a mean under 0.05 levels, and only where a
    // value sits on an 8-bit step or a bundle edge does a pixel differ by a few levels.
    EXPECT_LT(d.mean, 0.05);
    EXPECT_LT(d.over, 0.001);
}

TEST(GlResidency, MriTexturesHoldTheValuesToTheirFormatsPrecision) {
    REQUIRE_GL();
    const ScalarVolume& t1 = world().phantom.t1;
    const std::size_t n = t1.grid.voxel_count();
    for (MriFormat f : {MriFormat::unorm8, MriFormat::unorm16, MriFormat::float32}) {
        auto g = world().renderer->upload(t1, f);
        ASSERT_TRUE(g) << g.error();
        EXPECT_EQ(g->bytes(), n * mri_bytes_per_voxel(f)) << to_string(f);
        EXPECT_FALSE(g->gradient) << "gradients are made only on request";
        const auto texels = read_texture(g->values, GL_RED, 1, n);
        double worst = 0.0;
        for (std::size_t i = 0; i < n; ++i) {
            const double back = g->offset + g->scale * texels[i];
            worst = std::max(worst, std::abs(back - t1.values[i]));
        }
        // Half a quantisation step of the value range (0.75 - 0.0 here), or exact for float.
        const double range = g->scale;
        const double bound = f == MriFormat::unorm8    ? range * 0.5 / 255 + 1e-6
                             : f == MriFormat::unorm16 ? range * 0.5 / 65535 + 1e-6
                                                       : 0.0;
        EXPECT_LE(worst, bound) << to_string(f);
    }
}

TEST(GlResidency, MriGradientsAreMadeOnRequestAndMatchALinearField) {
    REQUIRE_GL();
    // f = 3x + 2y - z (world mm) on an oblique grid with 1 x 1.5 x 5 mm voxels: the gradient
    // is (3, 2, -1) everywhere, whatever the grid's orientation.
    ScalarVolume v;
    v.grid.dims = {12, 10, 6};
    const double c = std::cos(0.5), sn = std::sin(0.5);
    v.grid.voxel_to_world =
        glm::dmat4(glm::dvec4(c, sn, 0, 0) * 1.0, glm::dvec4(-sn, c, 0, 0) * 1.5,
                   glm::dvec4(0, 0, 1, 0) * 5.0, glm::dvec4(-7, 4, 2, 1));
    v.values.resize(v.grid.voxel_count());
    for (int k = 0; k < 6; ++k) {
        for (int j = 0; j < 10; ++j) {
            for (int i = 0; i < 12; ++i) {
                const glm::dvec3 w = v.grid.world({i, j, k});
                v.values[v.grid.index(i, j, k)] = static_cast<float>(3 * w.x + 2 * w.y - w.z);
            }
        }
    }
    for (MriFormat f : {MriFormat::float32, MriFormat::unorm16}) {
        auto g = world().renderer->upload(v, f);
        ASSERT_TRUE(g) << g.error();
        const std::uint64_t before = g->bytes();
        ASSERT_TRUE(world().renderer->ensure_gradients(*g, v));
        ASSERT_TRUE(g->gradient);
        EXPECT_EQ(g->bytes(), before + v.grid.voxel_count() * 8);
        const auto grad = read_texture(g->gradient, GL_RGBA, 4, v.grid.voxel_count());
        // Gradients are of the values divided by their range (max - min), for every format.
        const auto [lo, hi] = std::minmax_element(v.values.begin(), v.values.end());
        EXPECT_FLOAT_EQ(g->range, *hi - *lo);
        const double unit = 1.0 / (*hi - *lo);
        for (std::size_t i = 0; i < v.grid.voxel_count(); ++i) {
            const glm::dvec3 got(grad[i * 4], grad[i * 4 + 1], grad[i * 4 + 2]);
            // Central or one-sided differences of a linear field are exact; what remains is
            // fp16 storage (2^-11 relative to the largest component, 3.75 here), whatever the
            // format.
            const double tol = 2e-3 * 3.75 * unit;
            EXPECT_NEAR(got.x, 3.0 * unit, tol) << i;
            EXPECT_NEAR(got.y, 2.0 * unit, tol) << i;
            EXPECT_NEAR(got.z, -1.0 * unit, tol) << i;
            EXPECT_NEAR(grad[i * 4 + 3], std::sqrt(14.0) * unit, tol) << i;
        }
    }
}

// ---- one tensor field, three files: the same image -------------------------------------------

/// Writes `v` (world frame, on an axis-aligned RAS grid) re-indexed so that file index
/// (i', j', k') holds voxel perm(i', j', k'), with the affine that keeps every voxel's world
/// position, and its tensors in `frame` of that affine.
RawVolume reindexed(const TensorVolume& v, bool flip_x, bool swap_xy, TensorLayout layout,
                    TensorFrame frame) {
    const glm::ivec3 d = v.grid.dims;
    const glm::ivec3 fd = swap_xy ? glm::ivec3(d.y, d.x, d.z) : d;
    // Source voxel of file voxel (i', j', k').
    auto source = [&](int i, int j, int k) {
        glm::ivec3 s = swap_xy ? glm::ivec3(j, i, k) : glm::ivec3(i, j, k);
        if (flip_x)
            s.x = d.x - 1 - s.x;
        return s;
    };
    // Affine: world(file ijk) = world(source(ijk)), linear in ijk.
    const glm::dvec3 o = v.grid.world(glm::dvec3(source(0, 0, 0)));
    glm::dmat4 a(1.0);
    for (int axis = 0; axis < 3; ++axis) {
        glm::ivec3 e(0);
        e[axis] = 1;
        a[axis] = glm::dvec4(v.grid.world(glm::dvec3(source(e.x, e.y, e.z))) - o, 0.0);
    }
    a[3] = glm::dvec4(o, 1.0);
    const glm::dmat3 m = frame_to_world(a, frame);  // file frame -> world
    RawVolume out;
    out.header.dims = {fd.x, fd.y, fd.z};
    out.header.components = 6;
    out.header.voxel_to_world = a;
    const std::size_t n = v.grid.voxel_count();
    out.data.assign(n * 6, 0.0f);
    Grid fg;
    fg.dims = fd;
    for (int k = 0; k < fd.z; ++k) {
        for (int j = 0; j < fd.y; ++j) {
            for (int i = 0; i < fd.x; ++i) {
                const glm::ivec3 s = source(i, j, k);
                const Tensor6<float> t = v.at(v.grid.index(s.x, s.y, s.z));
                const glm::dmat3 w(t.xx, t.xy, t.xz, t.xy, t.yy, t.yz, t.xz, t.yz, t.zz);
                const glm::dmat3 f = glm::transpose(m) * w * m;  // into the file's frame
                const std::size_t q = fg.index(i, j, k);
                const double xx = f[0][0], xy = f[1][0], xz = f[2][0], yy = f[1][1], yz = f[2][1],
                             zz = f[2][2];
                const std::array<double, 6> c =
                    layout == TensorLayout::mrtrix      ? std::array{xx, yy, zz, xy, xz, yz}
                    : layout == TensorLayout::symmatrix ? std::array{xx, xy, yy, xz, yz, zz}
                                                        : std::array{xx, xy, xz, yy, yz, zz};
                for (std::size_t comp = 0; comp < 6; ++comp)
                    out.data[comp * n + q] = static_cast<float>(c[comp]);
            }
        }
    }
    return out;
}

TEST(GlRender, OneFieldWrittenInThreeLayoutsAndFramesRendersTheSameImage) {
    REQUIRE_GL();
    PhantomParams small;
    small.dims = {40, 48, 36};
    small.spacing_mm = 4.0;
    small.mri_factor = 1;
    const Phantom ph = make_phantom(small);
    const auto dir = std::filesystem::temp_directory_path() /
                     ("tensorcast_gl_layouts_" + std::to_string(::getpid()));
    std::filesystem::create_directories(dir);
    struct File {
        std::string name;
        TensorSource source;
    };
    std::vector<File> files;
    {  // MRtrix: RAS voxel order, tensors in world.
        RawVolume r = reindexed(ph.dti, false, false, TensorLayout::mrtrix, TensorFrame::world);
        NiftiWriteOptions o;
        o.description = "MRtrix version: 3.0.4";
        ASSERT_TRUE(write_nifti_volume((dir / "mrtrix.nii").string(), r, o));
        files.push_back({"mrtrix", {}});
        files.back().source.tensor = (dir / "mrtrix.nii").string();
    }
    {  // FSL dtifit: LAS voxel order (x flipped), tensors in FSL's bvec frame.
        RawVolume r = reindexed(ph.dti, true, false, TensorLayout::fsl, TensorFrame::fsl);
        ASSERT_TRUE(write_nifti_volume((dir / "fsl.nii.gz").string(), r));
        files.push_back({"fsl", {}});
        files.back().source.tensor = (dir / "fsl.nii.gz").string();
        files.back().source.layout = TensorLayout::fsl;
    }
    {  // SYMMATRIX: x and y axes swapped, tensors in the voxel frame (set in the catalogue).
        RawVolume r = reindexed(ph.dti, false, true, TensorLayout::symmatrix, TensorFrame::voxel);
        NiftiWriteOptions o;
        o.intent_code = 1005;
        o.components_on_5th_axis = true;
        ASSERT_TRUE(write_nifti_volume((dir / "sym.nii").string(), r, o));
        files.push_back({"symmatrix", {}});
        files.back().source.tensor = (dir / "sym.nii").string();
        files.back().source.frame = TensorFrame::voxel;
    }
    protocol::Scene s = comparable_scene();
    s.viewport = {96, 96};
    const auto cam = camera({150, 200, 120}, {0, 0, 1});
    auto truth_gpu = upload_dataset(ph.dti);
    ASSERT_TRUE(truth_gpu);
    auto truth = world().renderer->render(*truth_gpu, s, cam);
    ASSERT_TRUE(truth);
    const Image truth_cpu = render_reference(ph.dti, s, cam);
    for (const auto& f : files) {
        LoadReport report;
        auto v = load_tensor_volume(f.source, {}, {}, report);
        ASSERT_TRUE(v) << v.error();
        auto gpu = upload_dataset(*v);
        ASSERT_TRUE(gpu);
        auto img = world().renderer->render(*gpu, s, cam);
        ASSERT_TRUE(img);
        const Diff d = compare(*img, *truth, 0);
        const Diff dc = compare(render_reference(*v, s, cam), truth_cpu, 0);
        std::printf("%s file vs the field itself: GPU max %d mean %.4f, CPU max %d mean %.4f\n",
                    f.name.c_str(), d.max, d.mean, dc.max, dc.mean);
        // The same world samples of the same tensors: only float rounding of the texture
        // coordinates and of the rotation back into world differs, which moves a value across
        // an 8-bit step at most once.
        EXPECT_LE(d.max, 1) << f.name;
        EXPECT_LT(d.mean, 0.01) << f.name;
        EXPECT_LE(dc.max, 1) << f.name;
        EXPECT_LT(dc.mean, 0.01) << f.name;
    }
    std::filesystem::remove_all(dir);
}

}  // namespace
}  // namespace tc::gl
