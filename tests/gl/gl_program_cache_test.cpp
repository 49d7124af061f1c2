// The ray-casting program cache (Renderer, ProgramCacheLimits): it stays within its count and
// byte bounds over many variants, evicts the least recently used first and never the current
// frame's programs, and an evicted variant compiles again to the identical image. With the
// compile thread (RendererConfig::async_compile), a scene whose variant is not ready is drawn
// with a broader cached variant, and that image is the exact variant's, byte for byte: the
// broader variant's extra filter and clip-plane slots hold no-ops whose arithmetic is exact
// (a weight of 0 multiplies the hide product by exactly 1, context + (1 - context) * 1 rounds
// to exactly 1 for a context in [0, 1]; a plane with a zero normal leaves the interval bounds
// at +-1e30, which clamp to the same first and last samples), and an FA clip at 0 removes no
// sample (FA is never below 0). Renderers of their own here: the shared one's cache depends on
// the tests run before. Each new variant costs llvmpipe 1-3 s the first time it is compiled on
// a machine (Mesa's shader cache makes later runs fast), so the tests use few of them.
#include <gtest/gtest.h>

#include <cstdio>
#include <cstdlib>
#include <set>
#include <string>
#include <type_traits>
#include <vector>

#include "gl/gl_world.hpp"
#include "gl/renderer.hpp"

namespace tc::gl {
namespace {

using protocol::Camera;
using protocol::Scene;
using testing::world;

Camera oblique() {
    Camera c;
    c.eye = {150, 200, 120};
    c.target = {0, 0, 0};
    c.up = {0, 0, 1};
    c.fov_deg = 35.0f;
    return c;
}

/// A small DTI scene with `filters` directional filters (keep, hide and mirrored ones),
/// `clips` clip planes and optionally an FA clip: each count is a program variant of its own.
Scene dti_scene(int filters, int clips, float fa_clip = 0.0f) {
    Scene s;
    s.viewport = {32, 32};
    s.quality.precision = protocol::Precision::fp32;
    s.quality.jitter = false;
    s.quality.solver = protocol::Solver::robust;
    s.dti.fa_clip = fa_clip;
    s.dti.context = 0.3f;
    const glm::vec3 dirs[] = {{0, 0, 1}, {1, 0, 0}, {0, 1, 0}, {1, 1, 0}};
    for (int k = 0; k < filters; ++k) {
        protocol::DirectionFilter f;
        f.direction = glm::normalize(dirs[k % 4]);
        f.cutoff_deg = 35.0f + 5.0f * static_cast<float>(k);
        f.hide = k % 3 == 1;
        f.mirrored = k % 3 == 2;
        f.kind = k % 2 ? protocol::SmoothStepKind::degree9 : protocol::SmoothStepKind::cubic;
        s.dti.filters.push_back(f);
    }
    const glm::vec3 normals[] = {{1, 0, 0}, {0, 1, 1}, {0, 0, -1}};
    for (int k = 0; k < clips; ++k) {
        protocol::ClipPlane c;
        c.normal = glm::normalize(normals[k % 3]);
        c.offset_mm = 12.0f - 6.0f * static_cast<float>(k);
        s.clip_planes.push_back(c);
    }
    return s;
}

/// Both layers; `importance` draws them in two passes (two variants per frame).
Scene both_layers(int filters, int clips, bool importance) {
    Scene s = dti_scene(filters, clips);
    s.mri.enabled = true;
    s.mri.weight = 0.6f;
    if (importance)
        s.compositing = protocol::Compositing::importance;
    return s;
}

Renderer make_renderer(const ProgramCacheLimits& limits, bool async) {
    RendererConfig config;
    config.program_cache = limits;
    config.async_compile = async;
    auto r = Renderer::create(ShaderLibrary::embedded(), config);
    EXPECT_TRUE(r) << (r ? "" : r.error());
    return std::move(*r);
}

Image frame(Renderer& r, const Scene& s) {
    auto img = r.render(*world().dataset, s, oblique());
    EXPECT_TRUE(img) << (img ? "" : img.error());
    return img ? *img : Image{};
}

/// The variant of `s` (of its first pass in the importance mode).
Variant variant(const Scene& s) {
    return Renderer::variant_for(s, true,
                                 s.compositing == protocol::Compositing::importance ? 1 : 0);
}

/// Largest per-channel difference in 8-bit levels (255 when the sizes differ).
int max_difference(const Image& a, const Image& b) {
    if (a.width != b.width || a.height != b.height || a.rgba.size() != b.rgba.size())
        return 255;
    int m = 0;
    for (std::size_t i = 0; i < a.rgba.size(); ++i)
        m = std::max(m, std::abs(int(a.rgba[i]) - int(b.rgba[i])));
    return m;
}

/// Pixels not the (black) background: an image that shows nothing proves nothing.
int lit(const Image& img) {
    int n = 0;
    for (std::size_t i = 0; i + 3 < img.rgba.size(); i += 4)
        n += img.rgba[i] + img.rgba[i + 1] + img.rgba[i + 2] > 24;
    return n;
}

constexpr std::uint64_t kUnbounded = ~std::uint64_t{0};

TEST(GlProgramCache, NeverHoldsMoreThanItsCountBound) {
    REQUIRE_GL();
    Renderer r = make_renderer({3, kUnbounded}, false);
    const std::vector<std::pair<int, int>> counts = {{0, 0}, {1, 0}, {2, 0}, {0, 1},
                                                     {1, 1}, {2, 1}, {3, 0}};
    for (const auto& [filters, clips] : counts) {
        frame(r, dti_scene(filters, clips));
        EXPECT_LE(r.cached_programs(), 3u) << filters << " filters, " << clips << " planes";
        EXPECT_TRUE(r.has_program(variant(dti_scene(filters, clips))));
    }
    const ProgramCacheStats st = r.program_cache_stats();
    EXPECT_EQ(st.programs, 3u);
    EXPECT_EQ(st.compiles, counts.size() + 1) << "each variant once, and the default one";
    EXPECT_EQ(st.evictions, st.compiles - st.programs);
    EXPECT_EQ(st.bytes, st.programs * (st.bytes / st.programs)) << "one estimate per program";
    std::printf(
        "count bound 3: %zu programs, %.1f MB estimated, %llu compiles (%.0f ms compile "
        "and link, %.0f ms first draws), %llu evictions\n",
        st.programs, st.bytes / 1048576.0, static_cast<unsigned long long>(st.compiles),
        st.compile_ms, st.first_draw_ms, static_cast<unsigned long long>(st.evictions));
}

TEST(GlProgramCache, NeverHoldsMoreThanItsByteBound) {
    REQUIRE_GL();
    // The estimate of one program, from a renderer holding only the default variant.
    std::uint64_t per_program = 0;
    {
        Renderer probe = make_renderer({}, false);
        ASSERT_EQ(probe.program_cache_stats().programs, 1u);
        per_program = probe.program_cache_stats().bytes;
    }
    ASSERT_GT(per_program, 0u);
    const std::uint64_t bound = 2 * per_program + per_program / 2;  // room for two
    Renderer r = make_renderer({100, bound}, false);
    for (const auto& [filters, clips] :
         std::vector<std::pair<int, int>>{{0, 0}, {1, 0}, {0, 1}, {1, 1}, {2, 0}}) {
        frame(r, dti_scene(filters, clips));
        const ProgramCacheStats st = r.program_cache_stats();
        EXPECT_LE(st.bytes, bound);
        EXPECT_LE(st.programs, 2u);
    }
    EXPECT_EQ(r.program_cache_stats().evictions, 4u);
}

TEST(GlProgramCache, TheFeatureListMakesEveryVariantsKeyAndDefines) {
    // Each feature of TC_VARIANT_FEATURES changed alone gives another key, and its #define
    // (named once, with the value) follows it.
    const Variant base;
    const auto base_defines = base.defines();
    std::set<std::string> names;
    for (const auto& d : base_defines)
        EXPECT_TRUE(names.insert(d.name).second) << d.name << " is defined twice";
    std::size_t features = 0;
#define TC_X(type, member, init, define, letter)                                    \
    {                                                                               \
        ++features;                                                                 \
        Variant v;                                                                  \
        if constexpr (std::is_same_v<type, bool>)                                   \
            v.member = !v.member;                                                   \
        else                                                                        \
            v.member = v.member + 2;                                                \
        EXPECT_NE(v.key(), base.key()) << #member;                                  \
        std::string value;                                                          \
        for (const auto& d : v.defines())                                           \
            if (d.name == define)                                                   \
                value = d.value;                                                    \
        const bool is_bool = std::is_same_v<type, bool>;                            \
        const std::string want =                                                    \
            is_bool ? std::string(v.member ? "1" : "0") : std::to_string(v.member); \
        EXPECT_EQ(value, want) << define;                                           \
    }
    TC_VARIANT_FEATURES(TC_X)
#undef TC_X
    EXPECT_EQ(base_defines.size(), features);
    // The key names every feature: the default variant's, spelled out.
    EXPECT_EQ(base.key(), "dtruemfalsep0M0s0bfalsef0c0Ffalsek0SfalselfalseL0jfalseefalsegfalse");
}

TEST(GlProgramCache, EvictsTheLeastRecentlyUsedAndAnEvictedVariantDrawsTheSameImageAgain) {
    REQUIRE_GL();
    Renderer r = make_renderer({3, kUnbounded}, false);
    const Scene a = dti_scene(1, 0), b = dti_scene(2, 0), c = dti_scene(0, 1), d = dti_scene(1, 1);
    frame(r, a);
    const Image b_first = frame(r, b);
    frame(r, c);  // evicts the default variant: {a, b, c}
    EXPECT_FALSE(r.has_program(Renderer::variant_for(Scene{}, false)));
    frame(r, a);  // a is now the most recently used: b the least
    frame(r, d);
    EXPECT_TRUE(r.has_program(variant(a))) << "used recently, kept";
    EXPECT_FALSE(r.has_program(variant(b))) << "the least recently used, evicted";
    EXPECT_TRUE(r.has_program(variant(c)));
    EXPECT_TRUE(r.has_program(variant(d)));
    const std::uint64_t compiles = r.program_cache_stats().compiles;
    const Image b_again = frame(r, b);  // compiled again; evicts c
    EXPECT_EQ(r.program_cache_stats().compiles, compiles + 1);
    EXPECT_FALSE(r.has_program(variant(c)));
    EXPECT_GT(lit(b_first), 20);
    EXPECT_EQ(b_again.rgba, b_first.rgba) << "max difference " << max_difference(b_again, b_first);
}

TEST(GlProgramCache, KeepsTheProgramsOfTheFrameBeingDrawn) {
    REQUIRE_GL();
    // An importance frame needs two variants; a bound of one must not evict the first pass's
    // program while the second is compiled.
    Renderer r = make_renderer({1, kUnbounded}, false);
    const Scene s = both_layers(1, 0, true);
    const Image img = frame(r, s);
    EXPECT_EQ(r.cached_programs(), 2u) << "both passes', beyond the bound while in use";
    auto reference = world().renderer->render(*world().dataset, s, oblique());
    ASSERT_TRUE(reference) << reference.error();
    EXPECT_GT(lit(img), 20);
    EXPECT_EQ(img.rgba, reference->rgba) << "max difference " << max_difference(img, *reference);
    frame(r, dti_scene(0, 0));  // a new frame: the importance passes are no longer in use
    EXPECT_EQ(r.cached_programs(), 1u);
}

/// A renderer with the compile thread, or a skip where it cannot run here.
#define REQUIRE_ASYNC(r)                                                                    \
    do {                                                                                    \
        if (!(r).program_cache_stats().async_compile)                                       \
            GTEST_SKIP() << "no compile thread (MESA_SHADER_CACHE_DISABLE, or no context)"; \
    } while (0)

TEST(GlProgramCache, ABroaderVariantDrawsTheExactVariantsImageWhileItIsPrepared) {
    REQUIRE_GL();
    Renderer r = make_renderer({}, true);
    REQUIRE_ASYNC(r);
    struct Case {
        const char* what;
        Scene wide, exact;
    };
    const std::vector<Case> cases = {
        {"no filters, planes or FA clip; context 0.3", dti_scene(3, 2, 0.2f), dti_scene(0, 0)},
        {"hide and mirrored filters, a plane", dti_scene(3, 2, 0.2f), dti_scene(2, 1)},
        {"a keep filter, two planes, an FA clip", dti_scene(3, 2, 0.2f), dti_scene(1, 2, 0.2f)},
        {"both layers in one pass, one plane", both_layers(2, 2, false), both_layers(0, 1, false)},
        {"importance: both passes", both_layers(2, 1, true), both_layers(1, 0, true)},
    };
    for (const Case& c : cases) {
        frame(r, c.wide);  // compiled here: nothing broader is cached
        const std::uint64_t fallbacks = r.program_cache_stats().fallback_passes;
        const Image fallback = frame(r, c.exact);
        const std::uint64_t used = r.program_cache_stats().fallback_passes - fallbacks;
        EXPECT_EQ(used, c.exact.compositing == protocol::Compositing::importance ? 2u : 1u)
            << c.what;
        EXPECT_FALSE(r.has_program(variant(c.exact))) << c.what << ": not compiled here yet";
        r.wait_for_compile_thread();
        const Image exact = frame(r, c.exact);
        EXPECT_TRUE(r.has_program(variant(c.exact))) << c.what << ": compiled once prepared";
        EXPECT_EQ(r.program_cache_stats().fallback_passes - fallbacks, used) << c.what;
        EXPECT_GT(lit(exact), 20) << c.what;
        // Tolerance 0: the no-ops are exact in IEEE arithmetic (see the file comment).
        EXPECT_EQ(fallback.rgba, exact.rgba)
            << c.what << ": max difference " << max_difference(fallback, exact);
    }
    const ProgramCacheStats st = r.program_cache_stats();
    std::printf(
        "fallback: %llu passes drawn broader, %llu variants prepared by the compile "
        "thread, %llu slow hand-overs; render thread %.0f ms compiling, %.0f ms in first "
        "draws over %llu compiles\n",
        static_cast<unsigned long long>(st.fallback_passes),
        static_cast<unsigned long long>(st.warmed),
        static_cast<unsigned long long>(st.warm_handoff_misses), st.compile_ms, st.first_draw_ms,
        static_cast<unsigned long long>(st.compiles));
}

TEST(GlProgramCache, AFamilyThatVariesGetsItsBroadestVariantPrepared) {
    REQUIRE_GL();
    Renderer r = make_renderer({}, true);
    REQUIRE_ASYNC(r);
    frame(r, dti_scene(1, 0));
    frame(r, dti_scene(2, 0));  // a second member of the family: its broadest is prepared
    r.wait_for_compile_thread();
    Scene broadest = dti_scene(static_cast<int>(protocol::kMaxFilters),
                               static_cast<int>(protocol::kMaxClipPlanes), 0.2f);
    EXPECT_TRUE(r.has_program(variant(broadest))) << "prepared and compiled here";
    const Scene next = dti_scene(3, 1);
    const std::uint64_t fallbacks = r.program_cache_stats().fallback_passes;
    const Image fallback = frame(r, next);
    EXPECT_EQ(r.program_cache_stats().fallback_passes, fallbacks + 1);
    r.wait_for_compile_thread();
    const Image exact = frame(r, next);
    EXPECT_TRUE(r.has_program(variant(next)));
    EXPECT_GT(lit(exact), 20);
    EXPECT_EQ(fallback.rgba, exact.rgba) << "max difference " << max_difference(fallback, exact);
}

TEST(GlProgramCache, ADeferredFrameIsDrawnOnceItsVariantIsPreparedAndMatchesOneCompiledAtOnce) {
    // RendererConfig::defer_new_variants (what the server's backend uses): a frame whose variant
    // nothing cached can draw is not drawn (FrameTimings::deferred, an empty image) while the
    // compile thread prepares it; drawn again once prepared, it is the image of a renderer that
    // compiled the variant at once, byte for byte (the same program text and driver). A render
    // without timings (the warm-up at upload) is never deferred.
    REQUIRE_GL();
    RendererConfig config;
    config.defer_new_variants = true;
    auto made = Renderer::create(ShaderLibrary::embedded(), config);
    ASSERT_TRUE(made) << made.error();
    Renderer& r = *made;
    REQUIRE_ASYNC(r);
    Renderer direct = make_renderer({}, false);
    for (const Scene& s : {dti_scene(2, 1, 0.2f), both_layers(1, 1, true)}) {
        FrameTimings t;
        auto first = r.render(*world().dataset, s, oblique(), &t);
        ASSERT_TRUE(first) << first.error();
        EXPECT_TRUE(t.deferred);
        EXPECT_EQ(first->width, 0);
        EXPECT_FALSE(r.has_program(variant(s))) << "not compiled on the render thread";
        r.wait_for_compile_thread();
        FrameTimings again;
        auto drawn = r.render(*world().dataset, s, oblique(), &again);
        ASSERT_TRUE(drawn) << drawn.error();
        EXPECT_FALSE(again.deferred);
        EXPECT_TRUE(r.has_program(variant(s)));
        const Image expected = frame(direct, s);
        EXPECT_GT(lit(expected), 20);
        EXPECT_EQ(drawn->rgba, expected.rgba)
            << "max difference " << max_difference(*drawn, expected);
    }
    EXPECT_GE(r.program_cache_stats().deferred_frames, 2u);
    // No timings: drawn at once (compiled here, or with a broader variant prepared meanwhile).
    const Scene plain = dti_scene(3, 0);
    const Image at_once = frame(r, plain);
    EXPECT_GT(lit(at_once), 20);
    EXPECT_EQ(at_once.rgba, frame(direct, plain).rgba);
}

TEST(GlProgramCache, BoundsHoldWithTheCompileThreadToo) {
    REQUIRE_GL();
    Renderer r = make_renderer({3, kUnbounded}, true);
    for (const auto& [filters, clips] :
         std::vector<std::pair<int, int>>{{2, 1}, {1, 0}, {0, 1}, {1, 1}, {2, 0}, {0, 0}}) {
        frame(r, dti_scene(filters, clips));
        EXPECT_LE(r.cached_programs(), 3u);
        r.wait_for_compile_thread();  // adopting prepared variants respects the bound as well
        EXPECT_LE(r.cached_programs(), 3u);
    }
}

}  // namespace
}  // namespace tc::gl
