// The server's frame encoding, on real rendered frames: TurboJPEG against OpenImageIO's JPEG, the
// project's encode_image against a bare tjCompress2 call, and the PNG candidates (OpenImageIO,
// libpng, and codec/png_writer over every filter, zlib level and strategy, libdeflate level, and
// parallel strips), each row time and bytes; then a table of the ratios, all from one run.
//
// Frames (GPU renderer, default scene and preset, rendered once at start): the phantom at
// 512x512 and 1024x768 in its default view, the phantom "full frame" (camera close: the
// bundles fill the image), and the real Philips scan (../shared/data; skipped with a message when
// absent) in its default view and full frame at 1024x768. Before timing, every PNG candidate's
// output of every frame is decoded by OpenImageIO and by libpng and compared with the frame.
//
// The table of ratios comes from --rounds=N (default 15) interleaved rounds after the Google
// Benchmark runs (see run_rounds); the busy-pool table from the Google Benchmark runs.
// Run: build/tests/encode_bench --benchmark_repetitions=3 --benchmark_enable_random_interleaving
// --benchmark_display_aggregates_only.
// --frames=a,b keeps only those frames (names as in the table), --save-frames=DIR writes them as
// PNG files, --benchmark_filter as usual.
#include <OpenImageIO/filesystem.h>
#include <OpenImageIO/imageio.h>
#include <benchmark/benchmark.h>
#include <fmt/format.h>
#include <png.h>
#include <turbojpeg.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <ctime>
#include <filesystem>
#include <functional>
#include <map>
#include <memory>
#include <optional>
#include <random>
#include <string>
#include <vector>

#include "codec/encoder.hpp"
#include "codec/image_files.hpp"
#include "codec/png_writer.hpp"
#include "data/datasets.hpp"
#include "gl/egl_platform.hpp"
#include "gl/renderer.hpp"
#include "tensorcast/protocol/scene.hpp"

namespace {

using Bytes = std::vector<std::uint8_t>;
using tc::png::Deflater;
using tc::png::Filter;
using tc::png::Strategy;

struct Frame {
    std::string name;
    tc::Image image;
    double coverage = 0;  // fraction of pixels that are not the background colour
};

// ---- frames --------------------------------------------------------------------------------

tc::protocol::Camera closer(tc::protocol::Camera c, float factor) {
    c.eye = c.target + (c.eye - c.target) * factor;
    return c;
}

double coverage_of(const tc::Image& img, const std::uint8_t* background) {
    std::size_t n = 0;
    for (std::size_t i = 0; i < img.rgba.size(); i += 4)
        n += std::memcmp(&img.rgba[i], background, 4) != 0;
    return static_cast<double>(n) / static_cast<double>(img.rgba.size() / 4);
}

std::optional<tc::DatasetEntry> philips_entry() {
    const std::string d = TENSORCAST_SHARED_DATA_DIR "/philips_dwi";
    if (!std::filesystem::exists(d + "/dwi.nii.gz") || !std::filesystem::exists(d + "/dwi.bval") ||
        !std::filesystem::exists(d + "/dwi.bvec")) {
        std::printf("# philips: skipped, the shared test data is absent (%s)\n", d.c_str());
        return std::nullopt;
    }
    tc::DatasetEntry e;
    e.id = "philips_dwi";
    e.kind = tc::DatasetEntry::Kind::files;
    e.tensors.dwi = d + "/dwi.nii.gz";
    e.tensors.bval = d + "/dwi.bval";
    e.tensors.bvec = d + "/dwi.bvec";
    return e;
}

bool wanted(const std::vector<std::string>& only, const std::string& name) {
    return only.empty() || std::find(only.begin(), only.end(), name) != only.end();
}

std::vector<Frame> render_frames(const std::vector<std::string>& only) {
    std::vector<Frame> frames;
    auto p = tc::gl::EglPlatform::create(tc::gl::EglPlatform::options_from_environment());
    if (!p) {
        std::fprintf(stderr, "encode_bench: %s\n", p.error().c_str());
        return frames;
    }
    std::printf("# GL_RENDERER: %s\n", p->renderer().c_str());
    auto r = tc::gl::Renderer::create(tc::ShaderLibrary::embedded());
    if (!r) {
        std::fprintf(stderr, "encode_bench: %s\n", r.error().c_str());
        return frames;
    }
    auto scene = tc::protocol::scene_from_json(tc::protocol::default_scene_json());
    if (!scene) {
        std::fprintf(stderr, "encode_bench: the default scene: %s\n",
                     scene.error().message.c_str());
        return frames;
    }
    struct View {
        std::string name;
        int w, h;
        float closer;  // 1: the default view (frame_box for the aspect), < 1: nearer
    };
    auto render_dataset = [&](const tc::DatasetEntry& entry, const std::string& prefix,
                              const std::vector<View>& views) {
        bool any = false;
        for (const View& v : views)
            any |= wanted(only, prefix + "_" + v.name);
        if (!any)
            return;
        std::fprintf(stderr, "encode_bench: loading %s ...\n", entry.id.c_str());
        auto d = tc::build_dataset(entry);
        if (!d) {
            std::fprintf(stderr, "encode_bench: %s: %s\n", entry.id.c_str(), d.error().c_str());
            return;
        }
        auto g = r->upload((*d)->dti.get(), (*d)->mri.get(), tc::gl::TensorPrecision::fp16,
                           tc::gl::MriFormat::unorm16);
        if (!g) {
            std::fprintf(stderr, "encode_bench: upload: %s\n", g.error().c_str());
            return;
        }
        std::uint8_t background[4] = {0, 0, 0, 0};
        bool have_background = false;
        for (const View& v : views) {
            const std::string name = prefix + "_" + v.name;
            tc::protocol::Scene s = *scene;
            s.viewport = {v.w, v.h};
            const auto cam =
                closer(tc::frame_box((*d)->content_lo, (*d)->content_hi, double(v.w) / double(v.h)),
                       v.closer);
            auto img = r->render(*g, s, cam);
            if (!img) {
                std::fprintf(stderr, "encode_bench: render %s: %s\n", name.c_str(),
                             img.error().c_str());
                continue;
            }
            if (!have_background) {  // the default view's corner is background
                std::memcpy(background, img->rgba.data(), 4);
                have_background = true;
            }
            if (!wanted(only, name))
                continue;
            Frame f{name, std::move(*img), 0};
            f.coverage = coverage_of(f.image, background);
            frames.push_back(std::move(f));
        }
    };
    const std::vector<View> phantom_views = {{"512x512", 512, 512, 1.0f},
                                             {"1024x768", 1024, 768, 1.0f},
                                             {"full_1024x768", 1024, 768, 0.5f}};
    render_dataset(tc::builtin_phantom_entry(), "phantom", phantom_views);
    if (auto e = philips_entry()) {
        const std::vector<View> views = {{"1024x768", 1024, 768, 1.0f},
                                         {"full_1024x768", 1024, 768, 0.5f}};
        render_dataset(*e, "philips", views);
    }
    return frames;
}

// ---- direct library calls ------------------------------------------------------------------

struct TjDirect {
    tjhandle handle = tjInitCompress();
    unsigned char* buffer = nullptr;
    unsigned long capacity = 0;
    ~TjDirect() {
        tjFree(buffer);
        tjDestroy(handle);
    }
};

/// tjCompress2 with the handle made once; `reuse`: into a tjBufSize buffer kept from call to
/// call (TJFLAG_NOREALLOC), else into a buffer TurboJPEG allocates and we free.
std::expected<std::size_t, std::string> tj_direct(const tc::Image& img, int quality, int samp,
                                                  bool reuse) {
    thread_local TjDirect tj;
    if (reuse) {
        const unsigned long need = tjBufSize(img.width, img.height, samp);
        if (need > tj.capacity) {
            tjFree(tj.buffer);
            tj.buffer = tjAlloc(static_cast<int>(need));
            tj.capacity = need;
        }
        unsigned long size = tj.capacity;
        if (tjCompress2(tj.handle, img.rgba.data(), img.width, img.width * 4, img.height, TJPF_RGBX,
                        &tj.buffer, &size, samp, quality, TJFLAG_NOREALLOC) != 0)
            return std::unexpected(std::string(tjGetErrorStr2(tj.handle)));
        return size;
    }
    unsigned char* buf = nullptr;
    unsigned long size = 0;
    const int rc = tjCompress2(tj.handle, img.rgba.data(), img.width, img.width * 4, img.height,
                               TJPF_RGBX, &buf, &size, samp, quality, 0);
    tjFree(buf);
    if (rc != 0)
        return std::unexpected(std::string(tjGetErrorStr2(tj.handle)));
    return size;
}

void png_append(png_structp png, png_bytep data, png_size_t n) {
    auto* out = static_cast<Bytes*>(png_get_io_ptr(png));
    out->insert(out->end(), data, data + n);
}

void png_fail(png_structp png, png_const_charp) {
    png_longjmp(png, 1);
}

bool is_opaque(const tc::Image& img) {
    for (std::size_t i = 3; i < img.rgba.size(); i += 4)
        if (img.rgba[i] != 255)
            return false;
    return true;
}

/// libpng: the whole image at `level` with `filters` (PNG_ALL_FILTERS: libpng's adaptive
/// choice), RGB (filler stripped) when opaque.
bool libpng_write(png_structp png, png_infop info, const tc::Image& img, int level, int filters,
                  const std::vector<png_bytep>& rows, bool rgb) {
    if (setjmp(png_jmpbuf(png)))
        return false;
    png_set_compression_level(png, level);
    png_set_filter(png, PNG_FILTER_TYPE_BASE, filters);
    png_set_IHDR(png, info, static_cast<png_uint_32>(img.width),
                 static_cast<png_uint_32>(img.height), 8,
                 rgb ? PNG_COLOR_TYPE_RGB : PNG_COLOR_TYPE_RGB_ALPHA, PNG_INTERLACE_NONE,
                 PNG_COMPRESSION_TYPE_BASE, PNG_FILTER_TYPE_BASE);
    png_write_info(png, info);
    if (rgb)
        png_set_filler(png, 0, PNG_FILLER_AFTER);
    png_write_image(png, const_cast<png_bytepp>(rows.data()));
    png_write_end(png, nullptr);
    return true;
}

std::expected<Bytes, std::string> libpng_encode(const tc::Image& img, int level, int filters) {
    Bytes out;
    png_structp png = png_create_write_struct(PNG_LIBPNG_VER_STRING, nullptr, png_fail, nullptr);
    png_infop info = png ? png_create_info_struct(png) : nullptr;
    if (!info) {
        png_destroy_write_struct(&png, nullptr);
        return std::unexpected(std::string("libpng: out of memory"));
    }
    png_set_write_fn(png, &out, png_append, nullptr);
    std::vector<png_bytep> rows(static_cast<std::size_t>(img.height));
    for (int y = 0; y < img.height; ++y)
        rows[static_cast<std::size_t>(y)] =
            const_cast<png_bytep>(img.rgba.data() + static_cast<std::size_t>(y) *
                                                        static_cast<std::size_t>(img.width) * 4);
    const bool ok = libpng_write(png, info, img, level, filters, rows, is_opaque(img));
    png_destroy_write_struct(&png, &info);
    if (!ok)
        return std::unexpected(std::string("libpng: write failed"));
    return out;
}

/// libpng's simplified reader: the PNG as RGBA.
std::expected<tc::Image, std::string> libpng_decode(const Bytes& bytes) {
    png_image im{};
    im.version = PNG_IMAGE_VERSION;
    if (!png_image_begin_read_from_memory(&im, bytes.data(), bytes.size()))
        return std::unexpected(std::string(im.message));
    im.format = PNG_FORMAT_RGBA;
    tc::Image out;
    out.width = static_cast<int>(im.width);
    out.height = static_cast<int>(im.height);
    out.rgba.resize(PNG_IMAGE_SIZE(im));
    if (!png_image_finish_read(&im, nullptr, out.rgba.data(), 0, nullptr))
        return std::unexpected(std::string(im.message));
    return out;
}

/// OpenImageIO's PNG writer with no level set, byte for byte against encode_image's oiio
/// backend at level 6.
bool oiio_default_is_level6(const tc::Image& img) {
    std::vector<unsigned char> bytes;
    OIIO::Filesystem::IOVecOutput proxy(bytes);
    auto out = OIIO::ImageOutput::create("frame.png", &proxy);
    OIIO::ImageSpec spec(img.width, img.height, 4, OIIO::TypeDesc::UINT8);
    spec.attribute("oiio:UnassociatedAlpha", 1);
    if (!out || !out->open("frame.png", spec) ||
        !out->write_image(OIIO::TypeDesc::UINT8, img.rgba.data()) || !out->close())
        return false;
    auto six = tc::encode_any(img, {.encoding = tc::protocol::Encoding::png,
                                    .backend = tc::EncoderBackend::oiio,
                                    .png_level = 6});
    return six && Bytes(bytes.begin(), bytes.end()) == *six;
}

// ---- candidates ----------------------------------------------------------------------------

struct Candidate {
    std::string name;
    bool png = false;
    // The encoded bytes (PNG candidates, for the round-trip check and the timing) or only the
    // size (the direct tjCompress2 calls).
    std::function<std::expected<Bytes, std::string>(const tc::Image&)> encode;
    std::function<std::expected<std::size_t, std::string>(const tc::Image&)> size_only;
};

std::expected<Bytes, std::string> via_encode_image(const tc::Image& img, tc::EncodeOptions o) {
    return tc::encode_any(img, o);
}

std::string writer_name(const tc::png::Params& p) {
    std::string s = fmt::format("png writer {} L{} {}", tc::png::to_string(p.deflater), p.level,
                                tc::png::to_string(p.filter));
    if (p.deflater == Deflater::zlib && p.strategy != Strategy::standard)
        s += fmt::format(" {}", tc::png::to_string(p.strategy));
    if (p.strips > 1)
        s += fmt::format(" strips={}", p.strips);
    if (!p.rgb_when_opaque)
        s += " rgba";
    return s;
}

std::vector<Candidate> candidates() {
    using tc::EncoderBackend;
    using tc::Subsampling;
    const auto jpeg = tc::protocol::Encoding::jpeg;
    const auto png = tc::protocol::Encoding::png;
    std::vector<Candidate> c;
    auto add = [&](std::string name, bool is_png, tc::EncodeOptions o) {
        c.push_back({std::move(name),
                     is_png,
                     [o](const tc::Image& img) { return via_encode_image(img, o); },
                     {}});
    };
    add("jpeg turbo q95 4:4:4", false,
        {.encoding = jpeg, .jpeg_quality = 95, .subsampling = Subsampling::s444});
    add("jpeg turbo q80 4:2:0", false,
        {.encoding = jpeg, .jpeg_quality = 80, .subsampling = Subsampling::s420});
    add("jpeg oiio q95 4:4:4", false,
        {.encoding = jpeg,
         .jpeg_quality = 95,
         .subsampling = Subsampling::s444,
         .backend = EncoderBackend::oiio});
    add("jpeg oiio q80 4:2:0", false,
        {.encoding = jpeg,
         .jpeg_quality = 80,
         .subsampling = Subsampling::s420,
         .backend = EncoderBackend::oiio});
    auto direct = [&](std::string name, int q, int samp, bool reuse) {
        c.push_back({std::move(name), false, {}, [q, samp, reuse](const tc::Image& img) {
                         return tj_direct(img, q, samp, reuse);
                     }});
    };
    direct("tjCompress2 q95 4:4:4 reused buffer", 95, TJSAMP_444, true);
    direct("tjCompress2 q95 4:4:4 tj-allocated", 95, TJSAMP_444, false);
    direct("tjCompress2 q80 4:2:0 reused buffer", 80, TJSAMP_420, true);

    add("png encode_image default", true, {.encoding = png});
    add("png oiio L6 (its default)", true,
        {.encoding = png, .backend = EncoderBackend::oiio, .png_level = 6});
    add("png oiio L1", true, {.encoding = png, .backend = EncoderBackend::oiio, .png_level = 1});
    for (auto [label, filters] :
         {std::pair{"all (adaptive)", PNG_ALL_FILTERS}, std::pair{"up", PNG_FILTER_UP}}) {
        for (int level : {1, 6}) {
            if (level == 6 && filters != PNG_ALL_FILTERS)
                continue;
            c.push_back({fmt::format("png libpng L{} {}", level, label),
                         true,
                         [level, filters](const tc::Image& img) {
                             return libpng_encode(img, level, filters);
                         },
                         {}});
        }
    }
    auto writer = [&](tc::png::Params p) {
        c.push_back({writer_name(p),
                     true,
                     [p](const tc::Image& img) { return tc::png::encode(img, p); },
                     {}});
    };
    // Every filter at level 1 of both deflaters; levels 1..6 with the two cheap filters that
    // compress best (up, average); zlib's strategies; parallel strips; RGBA kept.
    for (Deflater d : {Deflater::libdeflate, Deflater::zlib}) {
        for (Filter f : {Filter::none, Filter::sub, Filter::paeth, Filter::adaptive})
            writer({.filter = f, .deflater = d, .level = 1});
        for (int level = 1; level <= 6; ++level)
            for (Filter f : {Filter::up, Filter::average})
                writer({.filter = f, .deflater = d, .level = level});
    }
    for (Filter f : {Filter::sub, Filter::up, Filter::average, Filter::paeth})
        writer({.filter = f, .deflater = Deflater::zlib, .level = 1, .strategy = Strategy::rle});
    for (Filter f : {Filter::up, Filter::average})
        writer(
            {.filter = f, .deflater = Deflater::zlib, .level = 1, .strategy = Strategy::huffman});
    for (Filter f : {Filter::average, Filter::paeth})
        writer(
            {.filter = f, .deflater = Deflater::zlib, .level = 6, .strategy = Strategy::filtered});
    for (int strips : {2, 4})
        for (Filter f : {Filter::up, Filter::average})
            writer({.filter = f, .deflater = Deflater::zlib, .level = 1, .strips = strips});
    for (Deflater d : {Deflater::libdeflate, Deflater::zlib})
        writer({.filter = Filter::average, .deflater = d, .level = 1, .rgb_when_opaque = false});
    return c;
}

/// Every PNG candidate's output decodes, by OpenImageIO and by libpng, to the frame's pixels.
bool check_round_trips(const std::vector<Frame>& frames, const std::vector<Candidate>& cands) {
    bool ok = true;
    for (const Frame& f : frames) {
        for (const Candidate& c : cands) {
            if (!c.png)
                continue;
            auto bytes = c.encode(f.image);
            if (!bytes) {
                std::fprintf(stderr, "%s / %s: %s\n", f.name.c_str(), c.name.c_str(),
                             bytes.error().c_str());
                ok = false;
                continue;
            }
            auto a = tc::decode_image(*bytes);
            auto b = libpng_decode(*bytes);
            const bool good = a && b && a->rgba == f.image.rgba && b->rgba == f.image.rgba;
            if (!good) {
                std::fprintf(stderr, "%s / %s: the PNG does not decode to the frame (%s)\n",
                             f.name.c_str(), c.name.c_str(),
                             !a   ? a.error().c_str()
                             : !b ? b.error().c_str()
                                  : "pixels differ");
                ok = false;
            }
        }
    }
    return ok;
}

// ---- benchmarks and the table --------------------------------------------------------------

void run_candidate(benchmark::State& state, const Frame* f, const Candidate* c) {
    std::size_t bytes = 0;
    for (auto _ : state) {
        if (c->encode) {
            auto b = c->encode(f->image);
            if (!b) {
                state.SkipWithError(b.error().c_str());
                return;
            }
            bytes = b->size();
            benchmark::DoNotOptimize(b->data());
        } else {
            auto n = c->size_only(f->image);
            if (!n) {
                state.SkipWithError(n.error().c_str());
                return;
            }
            bytes = *n;
        }
    }
    state.counters["bytes"] = static_cast<double>(bytes);
    state.SetItemsProcessed(state.iterations());
}

struct Samples {
    std::vector<double> ms, cpu_ms, frames_per_s;
};

struct Row {
    Samples repetitions, aggregate;
    double bytes = 0;
    /// The repetitions, or the median aggregate when only that was reported.
    const Samples& samples() const { return repetitions.ms.empty() ? aggregate : repetitions; }
};

double median(std::vector<double> v) {
    if (v.empty())
        return 0;
    std::sort(v.begin(), v.end());
    const std::size_t n = v.size();
    return n % 2 ? v[n / 2] : 0.5 * (v[n / 2 - 1] + v[n / 2]);
}

/// The console output, and every run kept for the table.
class Collector : public benchmark::ConsoleReporter {
  public:
    Collector() : ConsoleReporter(OO_Tabular) {}  // no colour codes in the saved output
    std::map<std::string, Row> rows;
    void ReportRuns(const std::vector<Run>& runs) override {
        for (const Run& r : runs) {
            if (r.error_occurred)
                continue;
            // Each repetition, or (--benchmark_display_aggregates_only) the median aggregate.
            const bool median_aggregate =
                r.run_type == Run::RT_Aggregate && r.aggregate_name == "median";
            if (r.run_type != Run::RT_Iteration && !median_aggregate)
                continue;
            Row& row = rows[r.run_name.function_name];
            auto& dst = median_aggregate ? row.aggregate : row.repetitions;
            dst.ms.push_back(r.GetAdjustedRealTime());
            dst.cpu_ms.push_back(r.GetAdjustedCPUTime());
            if (auto it = r.counters.find("bytes"); it != r.counters.end())
                row.bytes = it->second.value;
            if (auto it = r.counters.find("items_per_second"); it != r.counters.end())
                dst.frames_per_s.push_back(it->second.value);
        }
        ConsoleReporter::ReportRuns(runs);
    }
};

std::string key(const std::string& frame, const std::string& cand) {
    return frame + "/" + cand;
}

/// Process CPU time (every thread: the strips' too), ms.
double process_cpu_ms() {
    timespec ts{};
    clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &ts);
    return 1e3 * static_cast<double>(ts.tv_sec) + 1e-6 * static_cast<double>(ts.tv_nsec);
}

/// The table's measurement: `rounds` rounds, in each of which every candidate encodes every
/// frame once, in an order shuffled per round. Load from other processes that comes and goes
/// then falls on all candidates alike, which Google Benchmark's runs one after the other (even
/// interleaved by repetition) do not give on a shared machine.
std::map<std::string, Row> run_rounds(const std::vector<Frame>& frames,
                                      const std::vector<Candidate>& cands, int rounds) {
    std::map<std::string, Row> rows;
    std::vector<std::pair<const Frame*, const Candidate*>> jobs;
    for (const Frame& f : frames)
        for (const Candidate& c : cands)
            jobs.emplace_back(&f, &c);
    std::mt19937 rng(12345);
    for (auto [f, c] : jobs) {  // one warm-up each: thread-local buffers, compressors
        if (c->encode)
            (void)c->encode(f->image);
        else
            (void)c->size_only(f->image);
    }
    for (int r = 0; r < rounds; ++r) {
        std::fprintf(stderr, "encode_bench: round %d/%d\n", r + 1, rounds);
        std::shuffle(jobs.begin(), jobs.end(), rng);
        for (auto [f, c] : jobs) {
            const double cpu0 = process_cpu_ms();
            const auto t0 = std::chrono::steady_clock::now();
            std::size_t bytes = 0;
            if (c->encode) {
                auto b = c->encode(f->image);
                bytes = b ? b->size() : 0;
            } else {
                auto n = c->size_only(f->image);
                bytes = n ? *n : 0;
            }
            const auto t1 = std::chrono::steady_clock::now();
            Row& row = rows[key(f->name, c->name)];
            row.repetitions.cpu_ms.push_back(process_cpu_ms() - cpu0);
            row.repetitions.ms.push_back(
                std::chrono::duration<double, std::milli>(t1 - t0).count());
            row.bytes = static_cast<double>(bytes);
        }
    }
    return rows;
}

void print_table(const std::vector<Frame>& frames, const std::vector<Candidate>& cands,
                 const std::map<std::string, Row>& rows, int rounds) {
    // Ratios use the process CPU time per frame (every thread of the encode, the strips' too):
    // on a shared machine other processes' load changes the wall time far more than the CPU
    // time. The wall time is shown beside it.
    auto cpu_of = [&](const std::string& k) -> std::optional<double> {
        auto it = rows.find(k);
        if (it == rows.end() || it->second.samples().cpu_ms.empty())
            return std::nullopt;
        return median(it->second.samples().cpu_ms);
    };
    std::printf(
        "\n# Medians over %d interleaved rounds. cpu: process CPU ms per frame (all threads), "
        "wall: ms per frame; x turbo: cpu / cpu of TurboJPEG q95 4:4:4 through encode_image on "
        "the same frame (PNG aim <= 4).\n",
        rounds);
    for (const Frame& f : frames) {
        const auto turbo = cpu_of(key(f.name, "jpeg turbo q95 4:4:4"));
        std::printf("\n## %s %dx%d, %.0f %% of the pixels not background\n", f.name.c_str(),
                    f.image.width, f.image.height, 100.0 * f.coverage);
        std::printf("%-44s %9s %9s %10s %8s\n", "candidate", "cpu ms", "wall ms", "bytes",
                    "x turbo");
        for (const Candidate& c : cands) {
            const std::string k = key(f.name, c.name);
            const auto cpu = cpu_of(k);
            if (!cpu)
                continue;
            const Row& row = rows.at(k);
            std::printf("%-44s %9.3f %9.3f %10.0f %8.2f\n", c.name.c_str(), *cpu,
                        median(row.samples().ms), row.bytes, turbo ? *cpu / *turbo : 0.0);
        }
        auto ratio = [&](const char* what, const std::string& a, const std::string& b) {
            const auto x = cpu_of(key(f.name, a)), y = cpu_of(key(f.name, b));
            if (x && y)
                std::printf("ratio %-58s %6.3f\n", what, *x / *y);
        };
        ratio("oiio / turbo, q95 4:4:4 (> 1.15: turbo is the hot path)", "jpeg oiio q95 4:4:4",
              "jpeg turbo q95 4:4:4");
        ratio("oiio / turbo, q80 4:2:0", "jpeg oiio q80 4:2:0", "jpeg turbo q80 4:2:0");
        ratio("encode_image / tjCompress2, q95 4:4:4 (aim <= 1.15)", "jpeg turbo q95 4:4:4",
              "tjCompress2 q95 4:4:4 reused buffer");
        ratio("encode_image / tjCompress2, q80 4:2:0", "jpeg turbo q80 4:2:0",
              "tjCompress2 q80 4:2:0 reused buffer");
        ratio("tjCompress2 tj-allocated / reused buffer, q95", "tjCompress2 q95 4:4:4 tj-allocated",
              "tjCompress2 q95 4:4:4 reused buffer");
        ratio("png encode_image default / turbo q95 (aim <= 4)", "png encode_image default",
              "jpeg turbo q95 4:4:4");
        ratio("png oiio L6 / turbo q95", "png oiio L6 (its default)", "jpeg turbo q95 4:4:4");
    }
}

/// The busy pool: the encoder pool's threads on the machine's cores, each encoding frames.
void print_pool(const Collector& col) {
    bool header = false;
    for (const auto& [k, row] : col.rows) {
        if (k.rfind("pool", 0) != 0)
            continue;
        if (!header) {
            std::printf("\n## busy pool: every thread encodes frame after frame\n");
            std::printf("%-72s %9s %12s\n", "benchmark", "ms/frame", "frames/s");
            std::printf(
                "# ms/frame: wall time of one frame in one thread (threads / frames per s)\n");
            header = true;
        }
        const double fps = median(row.samples().frames_per_s);
        const int threads = std::atoi(k.c_str() + 4);
        std::printf("%-72s %9.3f %12.1f\n", k.c_str(), fps > 0 ? 1e3 * threads / fps : 0.0, fps);
    }
}

}  // namespace

int main(int argc, char** argv) {
    std::vector<std::string> only;
    std::string save_dir;
    int rounds = 15;
    std::vector<char*> args;
    for (int i = 0; i < argc; ++i) {
        const std::string a = argv[i];
        if (a.rfind("--frames=", 0) == 0) {
            std::string list = a.substr(9);
            for (std::size_t p = 0; p <= list.size();) {
                const std::size_t q = std::min(list.find(',', p), list.size());
                if (q > p)
                    only.push_back(list.substr(p, q - p));
                p = q + 1;
            }
        } else if (a.rfind("--rounds=", 0) == 0) {
            rounds = std::atoi(a.c_str() + 9);
        } else if (a.rfind("--save-frames=", 0) == 0) {
            save_dir = a.substr(14);
        } else {
            args.push_back(argv[i]);
        }
    }
    int n = static_cast<int>(args.size());
    benchmark::Initialize(&n, args.data());
    if (benchmark::ReportUnrecognizedArguments(n, args.data()))
        return 1;

    const std::vector<Frame> frames = render_frames(only);
    if (frames.empty()) {
        std::fprintf(stderr, "encode_bench: no frame rendered\n");
        return 1;
    }
    for (const Frame& f : frames) {
        if (save_dir.empty())
            break;
        const std::string path = save_dir + "/" + f.name + ".png";
        if (auto w = tc::write_image_file(f.image, path); !w)
            std::fprintf(stderr, "encode_bench: %s\n", w.error().c_str());
    }
    const std::vector<Candidate> cands = candidates();
    std::printf("# frames: %zu, candidates: %zu\n", frames.size(), cands.size());
    std::printf("# OpenImageIO's PNG without a level set is its level 6: %s\n",
                oiio_default_is_level6(frames.front().image) ? "yes" : "NO");
    if (!check_round_trips(frames, cands))
        return 1;
    std::printf("# every PNG candidate decodes (OpenImageIO and libpng) to the frame's pixels\n");

    for (const Frame& f : frames)
        for (const Candidate& c : cands)
            benchmark::RegisterBenchmark(key(f.name, c.name).c_str(), run_candidate, &f, &c)
                ->Unit(benchmark::kMillisecond)
                ->MeasureProcessCPUTime()
                ->UseRealTime();
    // The encoder pool on this machine: two threads encoding the largest frame at once, single
    // strip against parallel strips.
    const Frame* big = &frames.back();
    for (const Candidate& c : cands) {
        const bool pool_row = c.name == "jpeg turbo q95 4:4:4" ||
                              c.name == "png encode_image default" ||
                              c.name == "png writer zlib L1 average" ||
                              c.name == "png writer zlib L1 average strips=2";
        if (!pool_row)
            continue;
        for (int threads : {1, 2})
            benchmark::RegisterBenchmark(
                fmt::format("pool{}/{}/{}", threads, big->name, c.name).c_str(), run_candidate, big,
                &c)
                ->Threads(threads)
                ->Unit(benchmark::kMillisecond)
                ->UseRealTime();
    }
    Collector collector;
    benchmark::RunSpecifiedBenchmarks(&collector);
    if (rounds > 0)
        print_table(frames, cands, run_rounds(frames, cands, rounds), rounds);
    print_pool(collector);
    benchmark::Shutdown();
    return 0;
}
