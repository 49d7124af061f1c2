#pragma once
// The GL tests' shared context: one EGL platform, renderer and uploaded phantom for the whole
// gl_tests binary (EGL displays are per process), made on first use.

#include <gtest/gtest.h>

#include <cstdlib>
#include <optional>
#include <string>

#include "gl/egl_platform.hpp"
#include "gl/renderer.hpp"
#include "volume/phantom.hpp"

namespace tc::gl::testing {

struct GlWorld {
    std::optional<EglPlatform> platform;
    std::optional<Renderer> renderer;
    Phantom phantom;
    std::optional<GpuDataset> dataset;  // the phantom's tensors (fp32 at upload) and its T1
    std::string failure;
};

inline GlWorld& world() {
    static GlWorld* w = [] {
        auto* g = new GlWorld;
        auto p = EglPlatform::create(EglPlatform::options_from_environment());
        if (!p) {
            g->failure = p.error();
            return g;
        }
        g->platform.emplace(std::move(*p));
        // No compile thread: the shared renderer lives until the process exits (a thread of its
        // own could still be compiling then), and its tests expect each scene's own variant.
        RendererConfig config;
        config.async_compile = false;
        auto r = Renderer::create(ShaderLibrary::embedded(), config);
        if (!r) {
            g->failure = r.error();
            return g;
        }
        g->renderer.emplace(std::move(*r));
        g->phantom = make_phantom();
        auto d = g->renderer->upload(&g->phantom.dti, &g->phantom.t1, TensorPrecision::fp32,
                                     MriFormat::unorm16);
        if (!d) {
            g->failure = d.error();
            return g;
        }
        g->dataset.emplace(std::move(*d));
        return g;
    }();
    return *w;
}

}  // namespace tc::gl::testing

// Skips (or fails, under TENSORCAST_REQUIRE_GL) without a context; makes it current, since a
// test may have made a context of its own current.
#define REQUIRE_GL()                                                                         \
    do {                                                                                     \
        if (!::tc::gl::testing::world().failure.empty()) {                                   \
            if (std::getenv("TENSORCAST_REQUIRE_GL"))                                        \
                FAIL() << ::tc::gl::testing::world().failure;                                \
            GTEST_SKIP() << "no OpenGL 4.3 context: " << ::tc::gl::testing::world().failure; \
        }                                                                                    \
        ASSERT_TRUE(::tc::gl::testing::world().platform->make_current());                    \
    } while (0)
