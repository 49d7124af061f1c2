// Frame cost of the GPU ray caster on the default phantom: a 36-frame orbit at 512x512 and
// 1024x768 (the sizes of the design notes' reference table), the server's default view, and
// the encoders on a rendered frame. Run: build/tests/render_bench  (add --benchmark_repetitions=3
// for spread).
#include <benchmark/benchmark.h>

#include <cmath>
#include <cstdio>
#include <numbers>
#include <optional>

#include "core/datasets.hpp"
#include "core/encoder.hpp"
#include "gl/egl_platform.hpp"
#include "gl/probe.hpp"
#include "gl/renderer.hpp"

namespace {

struct World {
    std::optional<tc::gl::EglPlatform> platform;
    std::optional<tc::gl::Renderer> renderer;
    std::optional<tc::gl::GpuTensorVolume> volume;
    tc::protocol::Camera default_camera;  // what a client gets without a camera
};

World* world() {
    static World* w = [] {
        auto* x = new World;
        auto p = tc::gl::EglPlatform::create(tc::gl::EglPlatform::options_from_environment());
        if (!p) {
            std::fprintf(stderr, "render_bench: %s\n", p.error().c_str());
            return x;
        }
        x->platform.emplace(std::move(*p));
        std::fprintf(stderr, "GL_RENDERER: %s (%s)\n", x->platform->renderer().c_str(),
                     x->platform->description().c_str());
        auto r = tc::gl::Renderer::create(tc::ShaderLibrary::embedded());
        if (!r)
            return x;
        x->renderer.emplace(std::move(*r));
        const auto dataset = tc::build_dataset(tc::builtin_phantom_entry());
        x->default_camera = dataset->default_camera;
        auto v = x->renderer->upload(dataset->phantom.dti);
        if (v)
            x->volume.emplace(std::move(*v));
        return x;
    }();
    return w;
}

tc::protocol::Camera orbit(int frame) {
    const double a = 2.0 * std::numbers::pi * (frame % 36) / 36.0;
    tc::protocol::Camera c;
    c.eye = glm::vec3(static_cast<float>(420.0 * std::cos(a)),
                      static_cast<float>(420.0 * std::sin(a)), 150.0f);
    c.target = {0, 0, 0};
    c.up = {0, 0, 1};
    return c;
}

void BM_Render(benchmark::State& state) {
    World* w = world();
    if (!w->volume) {
        state.SkipWithError("no GL context");
        return;
    }
    tc::protocol::Scene s;
    s.viewport = {static_cast<int>(state.range(0)), static_cast<int>(state.range(1))};
    s.samples_per_voxel = 2.0f;  // half-voxel steps
    int frame = 0;
    double render = 0, readback = 0;
    for (auto _ : state) {
        tc::gl::FrameTimings t;
        auto img = w->renderer->render(*w->volume, s, orbit(frame++), &t);
        if (!img) {
            state.SkipWithError(img.error().c_str());
            return;
        }
        render += t.render_ms;
        readback += t.readback_ms;
        benchmark::DoNotOptimize(img->rgba.data());
    }
    state.counters["render_ms"] = render / static_cast<double>(state.iterations());
    state.counters["readback_ms"] = readback / static_cast<double>(state.iterations());
}
BENCHMARK(BM_Render)
    ->Args({512, 512})
    ->Args({1024, 768})
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();

// The server's default view of the phantom (framing its bundles): every ray crosses the box.
void BM_RenderDefaultView(benchmark::State& state) {
    World* w = world();
    if (!w->volume) {
        state.SkipWithError("no GL context");
        return;
    }
    tc::protocol::Scene s;
    s.viewport = {static_cast<int>(state.range(0)), static_cast<int>(state.range(0))};
    for (auto _ : state) {
        auto img = w->renderer->render(*w->volume, s, w->default_camera);
        if (!img) {
            state.SkipWithError(img.error().c_str());
            return;
        }
        benchmark::DoNotOptimize(img->rgba.data());
    }
}
BENCHMARK(BM_RenderDefaultView)->Arg(512)->Unit(benchmark::kMillisecond)->UseRealTime();

void BM_Encode(benchmark::State& state) {
    World* w = world();
    if (!w->volume) {
        state.SkipWithError("no GL context");
        return;
    }
    tc::protocol::Scene s;
    s.viewport = {1024, 768};
    auto img = w->renderer->render(*w->volume, s, orbit(3));
    if (!img) {
        state.SkipWithError(img.error().c_str());
        return;
    }
    const auto enc =
        state.range(0) == 0 ? tc::protocol::Encoding::png : tc::protocol::Encoding::jpeg;
    std::size_t bytes = 0;
    for (auto _ : state) {
        auto b = tc::encode_image(*img, {enc, 95});
        bytes = b ? b->size() : 0;
        benchmark::DoNotOptimize(bytes);
    }
    state.counters["bytes"] = static_cast<double>(bytes);
    state.SetLabel(state.range(0) == 0 ? "png 1024x768" : "jpeg q95 4:4:4 1024x768");
}
BENCHMARK(BM_Encode)->Arg(0)->Arg(1)->Unit(benchmark::kMillisecond);

// Tensors per second through the GLSL robust solver (the GPU probe), 1M DTI-like tensors.
void BM_GpuProbeRobust(benchmark::State& state) {
    World* w = world();
    if (!w->platform) {
        state.SkipWithError("no GL context");
        return;
    }
    auto probe = tc::gl::EigenProbe::create();
    if (!probe) {
        state.SkipWithError(probe.error().c_str());
        return;
    }
    std::vector<tc::Tensor6<float>> tensors;
    for (int i = 0; i < (1 << 20); ++i) {
        const float a = 1e-3f * (1.0f + 0.5f * std::sin(0.001f * static_cast<float>(i)));
        tensors.push_back({a, 1e-4f, 2e-4f, 0.6e-3f, -1e-4f, 0.3e-3f});
    }
    (void)probe->run(tensors);  // compile at the first dispatch
    double total_ms = 0;
    for (auto _ : state) {
        double ms = 0;
        auto r = probe->run(tensors, &ms);
        if (!r) {
            state.SkipWithError(r.error().c_str());
            return;
        }
        total_ms += ms;
    }
    state.counters["tensors_per_s_dispatch"] = static_cast<double>(tensors.size()) *
                                               static_cast<double>(state.iterations()) /
                                               (total_ms / 1000.0);
}
BENCHMARK(BM_GpuProbeRobust)->Unit(benchmark::kMillisecond)->UseRealTime();

}  // namespace

BENCHMARK_MAIN();
