// Frame cost of the GPU ray caster on the default phantom: a 36-frame orbit at 512x512 and
// 1024x768 (the sizes of the design notes' reference table), the server's default view, and
// the encoders on a rendered frame, the tensor precision knob, frame readback (synchronous vs
// through pixel pack buffers), loading (time, CPU and GPU bytes) of the real scan and a
// 256^3 phantom, and the program cache (memory over 60 variants, the stall per new variant). Run:
// build/tests/render_bench  (add --benchmark_repetitions=3 for spread).
#include <benchmark/benchmark.h>

#include <fmt/format.h>
#include <malloc.h>
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <memory>
#include <numbers>
#include <optional>
#include <thread>
#include <vector>

#include "codec/encoder.hpp"
#include "data/datasets.hpp"
#include "gl/egl_platform.hpp"
#include "gl/probe.hpp"
#include "gl/renderer.hpp"

namespace {

struct World {
    std::optional<tc::gl::EglPlatform> platform;
    std::optional<tc::gl::Renderer> renderer;
    std::shared_ptr<tc::Dataset> dataset;  // the sources the GPU dataset points into
    // The phantom's tensors at both precisions (fp16 made by the first fp16 frame) and its MRI.
    std::optional<tc::gl::GpuDataset> volume;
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
        auto dataset = tc::build_dataset(tc::builtin_phantom_entry());
        if (!dataset)
            return x;
        x->dataset = std::move(*dataset);
        x->default_camera = x->dataset->default_camera;
        auto v = x->renderer->upload(x->dataset->dti.get(), x->dataset->mri.get(),
                                     tc::gl::TensorPrecision::fp32, tc::gl::MriFormat::unorm16);
        if (!v) {
            std::fprintf(stderr, "render_bench: %s\n", v.error().c_str());
            return x;
        }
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
    s.quality.samples_per_voxel = 2.0f;  // half-voxel steps
    s.quality.precision = tc::protocol::Precision::fp32;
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
        tc::gl::FrameTimings t;
        auto img = w->renderer->render(*w->volume, s, w->default_camera, &t);
        if (!img) {
            state.SkipWithError(img.error().c_str());
            return;
        }
        benchmark::DoNotOptimize(img->rgba.data());
    }
}
BENCHMARK(BM_RenderDefaultView)->Arg(512)->Unit(benchmark::kMillisecond)->UseRealTime();

// The tensor precision knob: the same default view from fp32 (24 B/voxel) and fp16 (12 B/voxel)
// textures (the image error is measured in gl_tests: GlResidency.Fp16...).
void BM_RenderDefaultViewPrecision(benchmark::State& state) {
    World* w = world();
    if (!w->volume) {
        state.SkipWithError("no GL context");
        return;
    }
    const bool half = state.range(1) == 16;
    tc::protocol::Scene s;
    s.viewport = {static_cast<int>(state.range(0)), static_cast<int>(state.range(0))};
    s.quality.precision = half ? tc::protocol::Precision::fp16 : tc::protocol::Precision::fp32;
    // One untimed frame makes the textures of this precision resident (and the program).
    if (auto first = w->renderer->render(*w->volume, s, w->default_camera); !first) {
        state.SkipWithError(first.error().c_str());
        return;
    }
    for (auto _ : state) {
        auto img = w->renderer->render(*w->volume, s, w->default_camera);
        if (!img) {
            state.SkipWithError(img.error().c_str());
            return;
        }
        benchmark::DoNotOptimize(img->rgba.data());
    }
    const auto& tex = w->volume->tensors[half ? 1 : 0];
    state.counters["texture_MiB"] = tex ? static_cast<double>(tex->bytes()) / 1048576.0 : 0.0;
    state.SetLabel(half ? "fp16" : "fp32");
}
BENCHMARK(BM_RenderDefaultViewPrecision)
    ->Args({512, 32})
    ->Args({512, 16})
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();

// Frame readback alone, each mode in turn at each size (so the ratio shows in one run): a
// framebuffer holding a pattern read into a new image, as a frame is (GpuOptions::readback
// auto measures the same at 1024x768 when the backend starts). Arguments: width, height,
// mode (0 sync, 1 pbo).
void BM_Readback(benchmark::State& state) {
    World* w = world();
    if (!w->renderer) {
        state.SkipWithError("no GL context");
        return;
    }
    const int width = static_cast<int>(state.range(0)), height = static_cast<int>(state.range(1));
    const auto mode = state.range(2) == 0 ? tc::gl::Readback::sync : tc::gl::Readback::pbo;
    auto target = tc::gl::make_readback_target(width, height);
    if (!target) {
        state.SkipWithError(target.error().c_str());
        return;
    }
    // Warm-up: the pixel pack buffer is made for this size by the first pbo read.
    if (auto first = w->renderer->read_pixels(target->framebuffer.name(), width, height, mode);
        !first) {
        state.SkipWithError(first.error().c_str());
        return;
    }
    for (auto _ : state) {
        auto img = w->renderer->read_pixels(target->framebuffer.name(), width, height, mode);
        if (!img) {
            state.SkipWithError(img.error().c_str());
            return;
        }
        benchmark::DoNotOptimize(img->rgba.data());
    }
    state.SetBytesProcessed(static_cast<std::int64_t>(state.iterations()) * width * height * 4);
    state.SetLabel(fmt::format("{} {}x{}", tc::gl::to_string(mode), width, height));
}
BENCHMARK(BM_Readback)
    ->Args({512, 512, 0})
    ->Args({512, 512, 1})
    ->Args({1024, 768, 0})
    ->Args({1024, 768, 1})
    ->Args({1920, 1080, 0})
    ->Args({1920, 1080, 1})
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();

// Loading: the time to build a dataset (read, fit or generate) and to make it resident, and its
// CPU and GPU bytes. 0: the real Philips scan (fitted on load; skipped when absent), 1: a 256^3
// phantom (0.75 mm, MRI on the same grid).
void BM_LoadDataset(benchmark::State& state) {
    World* w = world();
    if (!w->renderer) {
        state.SkipWithError("no GL context");
        return;
    }
    tc::DatasetEntry e;
    if (state.range(0) == 0) {
        const std::string d = TENSORCAST_SHARED_DATA_DIR "/philips_dwi";
        if (!std::filesystem::exists(d + "/dwi.nii.gz")) {
            state.SkipWithError("the shared test data is absent");
            return;
        }
        e.id = "philips";
        e.kind = tc::DatasetEntry::Kind::files;
        e.tensors.dwi = d + "/dwi.nii.gz";
        e.tensors.bval = d + "/dwi.bval";
        e.tensors.bvec = d + "/dwi.bvec";
        state.SetLabel("Philips DWI 112x112x32x17, WLS fit on load");
    } else {
        e.id = "phantom256";
        e.phantom.dims = {256, 256, 256};
        e.phantom.spacing_mm = 0.75;
        e.phantom.mri_factor = 1;
        state.SetLabel("phantom 256^3 + MRI 256^3");
    }
    double load_s = 0, upload_s = 0;
    std::uint64_t cpu = 0, gpu32 = 0, gpu16 = 0;
    for (auto _ : state) {
        const auto t0 = std::chrono::steady_clock::now();
        auto d = tc::build_dataset(e);
        const auto t1 = std::chrono::steady_clock::now();
        if (!d) {
            state.SkipWithError(d.error().c_str());
            return;
        }
        auto g = w->renderer->upload((*d)->dti.get(), (*d)->mri.get(),
                                     tc::gl::TensorPrecision::fp32, tc::gl::MriFormat::unorm16);
        if (!g) {
            state.SkipWithError(g.error().c_str());
            return;
        }
        const std::uint64_t mri = g->mri ? g->mri->bytes() : 0;
        const auto t2 = std::chrono::steady_clock::now();
        load_s += std::chrono::duration<double>(t1 - t0).count();
        upload_s += std::chrono::duration<double>(t2 - t1).count();
        cpu = (*d)->cpu_bytes;
        gpu32 = g->bytes();
        gpu16 = (*d)->dti->grid.voxel_count() * 12 + mri;
    }
    const double n = static_cast<double>(state.iterations());
    state.counters["load_s"] = load_s / n;
    state.counters["upload_s"] = upload_s / n;
    state.counters["cpu_MiB"] = static_cast<double>(cpu) / 1048576.0;
    state.counters["gpu_fp32_MiB"] = static_cast<double>(gpu32) / 1048576.0;
    state.counters["gpu_fp16_MiB"] = static_cast<double>(gpu16) / 1048576.0;
}
BENCHMARK(BM_LoadDataset)->Arg(0)->Arg(1)->Iterations(1)->Unit(benchmark::kSecond)->UseRealTime();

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

// The program cache. Each feature combination is a program variant; llvmpipe makes its machine
// code at the variant's first draw (1-3 s on a loaded 2-core machine) unless Mesa's on-disk
// shader cache has it (then ~20 ms). For cold figures, give the run a fresh cache:
//   MESA_SHADER_CACHE_DIR=$(mktemp -d) build/tests/render_bench --benchmark_filter=ProgramCache
// (each argument uses variants of its own, so that every one is cold in a fresh cache).

double rss_mib() {
    long pages = 0, resident = 0;
    if (std::FILE* f = std::fopen("/proc/self/statm", "r")) {
        if (std::fscanf(f, "%ld %ld", &pages, &resident) != 2)
            resident = 0;
        std::fclose(f);
    }
    return static_cast<double>(resident) * 4096.0 / 1048576.0;
}

/// Variant i of 60: 0-4 directional filters x 0-2 clip planes x four measures (the issue's
/// set); `other` draws them with jitter on, which makes 60 different variants.
tc::protocol::Scene variant_scene(int i, bool other) {
    tc::protocol::Scene s;
    s.viewport = {64, 64};
    s.quality.precision = tc::protocol::Precision::fp32;
    s.quality.jitter = other;
    s.dti.measure = static_cast<tc::protocol::Measure>((i / 15) % 4);
    for (int k = 0; k < i % 5; ++k) {
        tc::protocol::DirectionFilter f;
        f.direction = {0, 0, 1};
        f.hide = k % 2 == 1;
        s.dti.filters.push_back(f);
    }
    for (int k = 0; k < (i / 5) % 3; ++k) {
        tc::protocol::ClipPlane c;
        c.offset_mm = 20.0f + static_cast<float>(k);
        s.clip_planes.push_back(c);
    }
    return s;
}

// RSS after compiling 60 variants in a renderer of its own: 0 unbounded, 1 the default bounds
// (ProgramCacheLimits). Memory is measured from before the renderer was made (after
// malloc_trim), so it includes what compiling left behind besides the programs.
void BM_ProgramCacheRss(benchmark::State& state) {
    World* w = world();
    if (!w->volume) {
        state.SkipWithError("no GL context");
        return;
    }
    const bool bounded = state.range(0) == 1;
    tc::gl::RendererConfig config;
    config.async_compile = false;
    if (!bounded)
        config.program_cache = {std::size_t{1} << 20, ~std::uint64_t{0}};
    for (auto _ : state) {
        malloc_trim(0);
        const double before = rss_mib();
        auto r = tc::gl::Renderer::create(tc::ShaderLibrary::embedded(), config);
        if (!r) {
            state.SkipWithError(r.error().c_str());
            return;
        }
        for (int i = 0; i < 60; ++i) {
            if (auto img = r->render(*w->volume, variant_scene(i, bounded), orbit(i)); !img) {
                state.SkipWithError(img.error().c_str());
                return;
            }
        }
        const double after = rss_mib();
        const tc::gl::ProgramCacheStats st = r->program_cache_stats();
        state.counters["rss_growth_MiB"] = after - before;
        state.counters["programs"] = static_cast<double>(st.programs);
        state.counters["estimate_MiB"] = static_cast<double>(st.bytes) / 1048576.0;
        state.counters["evictions"] = static_cast<double>(st.evictions);
        state.counters["first_draws_s"] = st.first_draw_ms / 1000.0;
        std::printf(
            "60 variants, %s: RSS %.0f -> %.0f MiB (+%.0f), %zu programs held (%.0f MiB "
            "estimated), %llu evictions; %.1f s compiling + %.1f s in first draws\n",
            bounded ? "default bounds (32 programs, 128 MiB)" : "unbounded", before, after,
            after - before, st.programs, static_cast<double>(st.bytes) / 1048576.0,
            static_cast<unsigned long long>(st.evictions), st.compile_ms / 1000.0,
            st.first_draw_ms / 1000.0);
    }
    state.SetLabel(bounded ? "default bounds" : "unbounded");
}
BENCHMARK(BM_ProgramCacheRss)
    ->Arg(0)
    ->Arg(1)
    ->Iterations(1)
    ->Unit(benchmark::kSecond)
    ->UseRealTime();

// The render thread's stall per new variant: a user adding directional filters (1-4) and clip
// planes (0-2) one at a time, 12 variants of one family, each new scene followed by four
// frames of it 100 ms apart (dragging). 0: compiled on the render thread; 1: the compile thread
// with the broader-variant fallback; 2: that, and a frame with nothing to draw it with deferred
// (RendererConfig::defer_new_variants, as the server runs): tried again every 20 ms as the
// render service does, the render thread free between tries. For 2 a new-variant frame's
// figure is its longest single render call (what another client's frame waits behind), and its
// latency (until drawn) is printed apart. Counters: the new-variant frames' median and largest
// render-thread time (prepare + draw + readback), the frames drawn with a broader variant and
// the steady frame of the exact variants against that of the fallback frames.
void BM_ProgramCacheNewVariantStall(benchmark::State& state) {
    World* w = world();
    if (!w->volume) {
        state.SkipWithError("no GL context");
        return;
    }
    const bool async = state.range(0) >= 1;
    const bool defer = state.range(0) == 2;
    tc::gl::RendererConfig config;
    config.async_compile = async;
    config.defer_new_variants = defer;
    for (auto _ : state) {
        auto r = tc::gl::Renderer::create(tc::ShaderLibrary::embedded(), config);
        if (!r) {
            state.SkipWithError(r.error().c_str());
            return;
        }
        std::vector<double> new_frames, fallback_frames, exact_frames, latencies;
        std::vector<tc::protocol::Scene> scenes;
        for (int clips = 0; clips <= 2; ++clips) {
            for (int filters = 1; filters <= 4; ++filters) {
                // A family of its own per argument, and none of BM_ProgramCacheRss's.
                tc::protocol::Scene s = variant_scene(0, false);
                s.viewport = {256, 256};
                s.quality.solver = tc::protocol::Solver::hasan;
                const tc::protocol::Measure measures[] = {tc::protocol::Measure::cs,
                                                          tc::protocol::Measure::md,
                                                          tc::protocol::Measure::cl};
                s.dti.measure = measures[state.range(0)];
                s.dti.filters = variant_scene(filters, false).dti.filters;
                s.clip_planes = variant_scene(5 * clips, false).clip_planes;
                scenes.push_back(s);
            }
        }
        for (const auto& s : scenes) {
            for (int k = 0; k < 5; ++k) {
                const std::uint64_t fallbacks = r->program_cache_stats().fallback_passes;
                const double first_draws = r->program_cache_stats().first_draw_ms;
                tc::gl::FrameTimings t;
                double longest = 0.0;
                const auto asked = std::chrono::steady_clock::now();
                for (;;) {
                    t = {};
                    if (auto img = r->render(*w->volume, s, orbit(3), &t); !img) {
                        state.SkipWithError(img.error().c_str());
                        return;
                    }
                    longest = std::max(longest, t.prepare_ms + t.render_ms + t.readback_ms);
                    if (!t.deferred)
                        break;
                    std::this_thread::sleep_for(std::chrono::milliseconds(20));
                }
                if (k == 0) {
                    new_frames.push_back(longest);
                    latencies.push_back(std::chrono::duration<double, std::milli>(
                                            std::chrono::steady_clock::now() - asked)
                                            .count());
                }
                // The draw alone, where no variant's first draw (code generation) is in it.
                if (r->program_cache_stats().first_draw_ms > first_draws + 1.0)
                    continue;
                if (r->program_cache_stats().fallback_passes > fallbacks)
                    fallback_frames.push_back(t.render_ms);
                else
                    exact_frames.push_back(t.render_ms);
                std::this_thread::sleep_for(std::chrono::milliseconds(100));
            }
        }
        auto median = [](std::vector<double> v) {
            if (v.empty())
                return 0.0;
            std::sort(v.begin(), v.end());
            return v[v.size() / 2];
        };
        const tc::gl::ProgramCacheStats st = r->program_cache_stats();
        state.counters["new_variant_median_ms"] = median(new_frames);
        state.counters["new_variant_max_ms"] =
            *std::max_element(new_frames.begin(), new_frames.end());
        state.counters["fallback_passes"] = static_cast<double>(st.fallback_passes);
        state.counters["fallback_draw_ms"] = median(fallback_frames);
        state.counters["exact_draw_ms"] = median(exact_frames);
        state.counters["new_variant_latency_ms"] = median(latencies);
        state.counters["new_variant_latency_max_ms"] =
            *std::max_element(latencies.begin(), latencies.end());
        state.counters["deferred_tries"] = static_cast<double>(st.deferred_frames);
        const char* mode = defer   ? "compile thread + fallback + deferral"
                           : async ? "compile thread + fallback"
                                   : "render-thread compiles";
        std::printf(
            "%s: new-variant frames hold the render thread median %.0f ms, max %.0f ms (of "
            "%zu), drawn after median %.0f ms, max %.0f ms (%llu deferred tries); %llu passes "
            "drawn broader "
            "(draw median %.1f ms vs %.1f ms exact); render thread %.2f s compiling, %.2f s in "
            "first draws; %llu variants prepared off the thread, %llu slow hand-overs\n",
            mode, median(new_frames), *std::max_element(new_frames.begin(), new_frames.end()),
            new_frames.size(), median(latencies),
            *std::max_element(latencies.begin(), latencies.end()),
            static_cast<unsigned long long>(st.deferred_frames),
            static_cast<unsigned long long>(st.fallback_passes), median(fallback_frames),
            median(exact_frames), st.compile_ms / 1000.0, st.first_draw_ms / 1000.0,
            static_cast<unsigned long long>(st.warmed),
            static_cast<unsigned long long>(st.warm_handoff_misses));
    }
    state.SetLabel(defer ? "compile thread, deferred" : async ? "compile thread" : "render thread");
}
BENCHMARK(BM_ProgramCacheNewVariantStall)
    ->Arg(0)
    ->Arg(1)
    ->Arg(2)
    ->Iterations(1)
    ->Unit(benchmark::kSecond)
    ->UseRealTime();

}  // namespace

BENCHMARK_MAIN();
