// The GPU ray caster on a real headless context (Mesa llvmpipe in CI), checked against
// properties that cannot hold by accident and against the CPU reference renderer.
#include <gtest/gtest.h>

#include <algorithm>
#include <array>
#include <cstdlib>
#include <limits>
#include <vector>

#include "core/cpu_raycast.hpp"
#include "core/phantom.hpp"
#include "gl/egl_platform.hpp"
#include "gl/program.hpp"
#include "gl/renderer.hpp"

namespace tc::gl {
namespace {

/// One context for the whole binary (EGL displays are per process).
struct GlWorld {
    std::optional<EglPlatform> platform;
    std::optional<Renderer> renderer;
    std::optional<GpuTensorVolume> volume;
    Phantom phantom;
    std::string failure;
};

GlWorld& world() {
    static GlWorld* w = [] {
        auto* g = new GlWorld;
        auto p = EglPlatform::create(EglPlatform::options_from_environment());
        if (!p) {
            g->failure = p.error();
            return g;
        }
        g->platform.emplace(std::move(*p));
        auto r = Renderer::create(ShaderLibrary::embedded());
        if (!r) {
            g->failure = r.error();
            return g;
        }
        g->renderer.emplace(std::move(*r));
        g->phantom = make_phantom();
        auto v = g->renderer->upload(g->phantom.dti);
        if (!v) {
            g->failure = v.error();
            return g;
        }
        g->volume.emplace(std::move(*v));
        return g;
    }();
    return *w;
}

#define REQUIRE_GL()                                                      \
    do {                                                                  \
        if (!world().failure.empty()) {                                   \
            if (std::getenv("TENSORCAST_REQUIRE_GL"))                     \
                FAIL() << world().failure;                                \
            GTEST_SKIP() << "no OpenGL 4.3 context: " << world().failure; \
        }                                                                 \
    } while (0)

Image render_gpu(const protocol::Scene& s, const protocol::Camera& c) {
    auto img = world().renderer->render(*world().volume, s, c);
    EXPECT_TRUE(img) << (img ? "" : img.error());
    return img ? *img : Image{};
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
    auto good = build_program(ShaderLibrary::embedded(), "fullscreen.vert", "raycast.frag",
                              std::vector<ShaderDefine>{{"TC_VARIANT_TEST", "1"}});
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
    protocol::Scene s;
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
    protocol::Scene s;
    s.viewport = {64, 64};
    const auto c = camera({150, 200, 120}, {0, 0, 1});
    const Image reference = render_gpu(s, c);
    auto upload_and_render = [&](const TensorVolume& v) {
        auto gpu = world().renderer->upload(v);
        EXPECT_TRUE(gpu) << (gpu ? "" : gpu.error());
        auto img = world().renderer->render(*gpu, s, c);
        EXPECT_TRUE(img);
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
    auto gpu = world().renderer->upload(bad);
    ASSERT_TRUE(gpu);
    EXPECT_EQ(gpu->non_finite_voxels, static_cast<std::size_t>(n));
    EXPECT_EQ(upload_and_render(bad).rgba, upload_and_render(zeroed).rgba);
}

TEST(GlRender, MirroredCameraGivesTheMirroredImage) {
    REQUIRE_GL();
    protocol::Scene s;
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

}  // namespace
}  // namespace tc::gl
