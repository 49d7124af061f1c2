// Speed against accuracy of the GPU ray caster: every quality preset and a one-knob sweep from
// `balanced`, timed over a camera orbit and compared with the double-precision CPU reference
// (protocol/RENDERING.md, reference knobs); the cost of each rendering feature; and how the
// frame time scales with the tensor grid and the image size. Writes CSV files and (with
// gnuplot) a Pareto plot of error against frame time. Figures go to standard output as they
// are measured, progress to standard error.
//
//   build/tests/quality_bench                 # everything, results in tests/bench/results
//   build/tests/quality_bench --smoke --out /tmp/qb   # the CI smoke run (seconds)
//
// Frame time is FrameTimings::render_ms + readback_ms: the ray-casting draw (and the upscale
// of a reduced resolution) and the readback, without the one-time preparation (lazy uploads,
// table baking, occupancy grids, program compilation); the cpu_ms columns are the process's CPU
// time over the whole render call (on llvmpipe that is the ray casting itself, summed over its
// threads, and other processes on the machine inflate it far less than the wall clock). Every
// configuration first renders one
// warm-up frame that is not counted. On a shared machine the load changes while the benchmark
// runs, so the configurations that are compared are interleaved: the quality rows of a dataset
// and the scaling rows in rounds (each renders its orbit once per round), each feature's scene
// with and without it frame by frame (each on its own renderer and GPU dataset, so alternating
// rebuilds nothing).
#include <algorithm>
#include <array>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <ctime>
#include <filesystem>
#include <fstream>
#include <functional>
#include <map>
#include <memory>
#include <numbers>
#include <optional>
#include <string>
#include <string_view>
#include <thread>
#include <tuple>
#include <utility>
#include <vector>

#include <fmt/format.h>
#include <nlohmann/json.hpp>

#include "data/datasets.hpp"
#include "gl/egl_platform.hpp"
#include "gl/renderer.hpp"
#include "raycast/cpu_raycast.hpp"
#include "tensorcast/protocol/scene.hpp"

namespace {

namespace fs = std::filesystem;
using nlohmann::json;
using tc::protocol::Preset;
using tc::protocol::Quality;
using tc::protocol::Scene;

// ---- options -------------------------------------------------------------------------------

struct Options {
    fs::path out;
    bool out_given = false;
    fs::path data = TENSORCAST_SHARED_DATA_DIR;
    int width = 512, height = 512;
    int views = 8;
    int error_views = 3;
    int repeats = 3;
    int feature_views = 6;
    int feature_repeats = 1;
    int threads = 0;
    bool smoke = false;
    bool skip_quality = false;
    bool skip_scaling = false;
    bool skip_features = false;
    bool feature_errors = false;
    bool plot = true;
    std::vector<std::string> datasets{"phantom", "philips_dwi"};
};

constexpr const char* kUsage = R"(quality_bench: speed and accuracy of the GPU ray caster.

Usage: quality_bench [options]

  --out DIR          where the CSV files and the plot go
                     (default: <source>/tests/bench/results; with --smoke: a folder
                     tensorcast_quality_smoke in the system's temporary directory)
  --data DIR         the shared data folder holding philips_dwi/ (default: the build's
                     ../shared/data)
  --size WxH         image size of the quality rows and feature costs (default 512x512)
  --views N          camera positions on the orbit (default 8)
  --error-views N    of those, how many are compared with the CPU reference (default 3)
  --repeats N        rounds (default 3): in each, every configuration renders its orbit
                     once, so frames = views x repeats, plus one warm-up frame that is
                     not counted
  --feature-views N  camera positions of the feature costs (default 6: scenes with the MRI
                     take seconds a frame on llvmpipe)
  --feature-repeats N  orbits of the feature costs (default 1)
  --threads N        CPU reference worker threads (default 0: all cores)
  --datasets LIST    comma-separated, of phantom and philips_dwi (default both; philips_dwi
                     is skipped with a message when its files are absent)
  --skip-quality     no presets and knob sweep (quality.csv)
  --skip-features    no feature costs (features.csv)
  --skip-scaling     no scaling with grid and image size (scaling.csv)
  --feature-errors   also compare every feature scene (with and without) with the CPU
                     reference at the first view, printed only (a check of the features)
  --plot             draw pareto.png with gnuplot after quality.csv (the default)
  --no-plot          do not draw it
  --smoke            tiny configuration for CI: 64x64, 2 views (features too), 1 error
                     view, 1 repeat, phantom only, scaling at 64^3 and two small sizes,
                     no plot (options after --smoke override these)
  --help             this text

Writes quality.csv, pareto_front.csv, features.csv, scaling.csv, run.txt and pareto.png.
ms columns: render + readback, wall clock; cpu_ms columns: the process's CPU time per
frame over all threads (llvmpipe's included), which other load on the machine inflates less.
)";

[[noreturn]] void usage_error(const std::string& message) {
    std::fprintf(stderr, "quality_bench: %s (see --help)\n", message.c_str());
    std::exit(2);
}

int parse_int(const std::string& s, const char* name, int lo) {
    char* end = nullptr;
    const long v = std::strtol(s.c_str(), &end, 10);
    if (s.empty() || *end != '\0' || v < lo || v > 100000)
        usage_error(fmt::format("{} must be an integer >= {}, not '{}'", name, lo, s));
    return static_cast<int>(v);
}

std::vector<std::string> split(const std::string& s, char sep) {
    std::vector<std::string> out;
    std::size_t start = 0;
    while (start <= s.size()) {
        const std::size_t end = s.find(sep, start);
        const std::string part = s.substr(start, end == std::string::npos ? end : end - start);
        if (!part.empty())
            out.push_back(part);
        if (end == std::string::npos)
            break;
        start = end + 1;
    }
    return out;
}

Options parse_options(int argc, char** argv) {
    Options o;
    auto value = [&](int& i) -> std::string {
        if (i + 1 >= argc)
            usage_error(fmt::format("{} needs a value", argv[i]));
        return argv[++i];
    };
    for (int i = 1; i < argc; ++i) {
        const std::string a = argv[i];
        if (a == "--help" || a == "-h") {
            std::fputs(kUsage, stdout);
            std::exit(0);
        } else if (a == "--out") {
            o.out = value(i);
            o.out_given = true;
        } else if (a == "--data") {
            o.data = value(i);
        } else if (a == "--size") {
            const std::string v = value(i);
            const auto parts = split(v, 'x');
            if (parts.size() != 2)
                usage_error("--size must be WxH, such as 512x512");
            o.width = parse_int(parts[0], "--size width", 1);
            o.height = parse_int(parts[1], "--size height", 1);
            if (o.width > tc::protocol::kMaxViewportSide ||
                o.height > tc::protocol::kMaxViewportSide)
                usage_error("--size: at most 4096 per side");
        } else if (a == "--views") {
            o.views = parse_int(value(i), "--views", 1);
        } else if (a == "--error-views") {
            o.error_views = parse_int(value(i), "--error-views", 0);
        } else if (a == "--repeats") {
            o.repeats = parse_int(value(i), "--repeats", 1);
        } else if (a == "--feature-views") {
            o.feature_views = parse_int(value(i), "--feature-views", 1);
        } else if (a == "--feature-repeats") {
            o.feature_repeats = parse_int(value(i), "--feature-repeats", 1);
        } else if (a == "--threads") {
            o.threads = parse_int(value(i), "--threads", 0);
        } else if (a == "--datasets") {
            o.datasets = split(value(i), ',');
            for (const auto& d : o.datasets)
                if (d != "phantom" && d != "philips_dwi")
                    usage_error(fmt::format("unknown dataset '{}' (phantom, philips_dwi)", d));
        } else if (a == "--skip-quality") {
            o.skip_quality = true;
        } else if (a == "--skip-features") {
            o.skip_features = true;
        } else if (a == "--skip-scaling") {
            o.skip_scaling = true;
        } else if (a == "--feature-errors") {
            o.feature_errors = true;
        } else if (a == "--plot") {
            o.plot = true;
        } else if (a == "--no-plot") {
            o.plot = false;
        } else if (a == "--smoke") {
            o.smoke = true;
            o.width = o.height = 64;
            o.views = 2;
            o.error_views = 1;
            o.repeats = 1;
            o.feature_views = 2;
            o.feature_repeats = 1;
            o.datasets = {"phantom"};
            o.plot = false;
        } else {
            usage_error(fmt::format("unknown option '{}'", a));
        }
    }
    o.error_views = std::min(o.error_views, o.views);
    if (!o.out_given)
        o.out = o.smoke ? fs::temp_directory_path() / "tensorcast_quality_smoke"
                        : fs::path(TENSORCAST_SOURCE_DIR) / "tests" / "bench" / "results";
    return o;
}

// ---- statistics and image errors -----------------------------------------------------------

double median(std::vector<double> v) {
    if (v.empty())
        return std::nan("");
    std::sort(v.begin(), v.end());
    const std::size_t n = v.size();
    return n % 2 ? v[n / 2] : 0.5 * (v[n / 2 - 1] + v[n / 2]);
}

/// Nearest-rank percentile.
double percentile(std::vector<double> v, double p) {
    if (v.empty())
        return std::nan("");
    std::sort(v.begin(), v.end());
    const auto rank =
        static_cast<std::size_t>(std::ceil(p / 100.0 * static_cast<double>(v.size())));
    return v[std::clamp<std::size_t>(rank, 1, v.size()) - 1];
}

struct Lab {
    double l, a, b;
};

/// 8-bit sRGB -> linear -> XYZ (D65) -> CIELAB, per RGB triple (a 2^24-entry table would be
/// 400 MB; the per-channel linearisation is tabulated instead).
class LabConverter {
  public:
    LabConverter() {
        for (int i = 0; i < 256; ++i) {
            const double c = i / 255.0;
            linear_[static_cast<std::size_t>(i)] =
                c <= 0.04045 ? c / 12.92 : std::pow((c + 0.055) / 1.055, 2.4);
        }
    }
    Lab operator()(const std::uint8_t* rgb) const {
        const double r = linear_[rgb[0]], g = linear_[rgb[1]], b = linear_[rgb[2]];
        const double x = 0.4124564 * r + 0.3575761 * g + 0.1804375 * b;
        const double y = 0.2126729 * r + 0.7151522 * g + 0.0721750 * b;
        const double z = 0.0193339 * r + 0.1191920 * g + 0.9503041 * b;
        const double fx = f(x / 0.95047), fy = f(y / 1.0), fz = f(z / 1.08883);
        return {116.0 * fy - 16.0, 500.0 * (fx - fy), 200.0 * (fy - fz)};
    }

  private:
    static double f(double t) {
        constexpr double d = 6.0 / 29.0;
        return t > d * d * d ? std::cbrt(t) : t / (3.0 * d * d) + 4.0 / 29.0;
    }
    std::array<double, 256> linear_{};
};

struct ImageError {
    double rmse = 0, psnr_db = 0, max_abs_err = 0, pct_de_gt_2 = 0;
};

ImageError compare(const tc::Image& a, const tc::Image& b) {
    static const LabConverter lab;
    ImageError e;
    if (a.width != b.width || a.height != b.height || a.rgba.size() != b.rgba.size()) {
        std::fprintf(stderr, "quality_bench: compared images differ in size\n");
        std::exit(1);
    }
    const std::size_t n = static_cast<std::size_t>(a.width) * static_cast<std::size_t>(a.height);
    double sq = 0;
    int worst = 0;
    std::size_t over = 0;
    for (std::size_t p = 0; p < n; ++p) {
        const std::uint8_t* pa = &a.rgba[p * 4];
        const std::uint8_t* pb = &b.rgba[p * 4];
        for (int c = 0; c < 3; ++c) {
            const int d = static_cast<int>(pa[c]) - static_cast<int>(pb[c]);
            sq += static_cast<double>(d) * d;
            worst = std::max(worst, std::abs(d));
        }
        if (pa[0] == pb[0] && pa[1] == pb[1] && pa[2] == pb[2])
            continue;
        const Lab la = lab(pa), lb = lab(pb);
        const double de = std::sqrt((la.l - lb.l) * (la.l - lb.l) + (la.a - lb.a) * (la.a - lb.a) +
                                    (la.b - lb.b) * (la.b - lb.b));
        if (de > 2.0)
            ++over;
    }
    e.rmse = std::sqrt(sq / (3.0 * static_cast<double>(n)));
    e.psnr_db = e.rmse > 0 ? 20.0 * std::log10(255.0 / e.rmse) : INFINITY;
    e.max_abs_err = worst;
    e.pct_de_gt_2 = 100.0 * static_cast<double>(over) / static_cast<double>(n);
    return e;
}

ImageError mean_error(const std::vector<ImageError>& v) {
    ImageError m;
    if (v.empty()) {
        m.rmse = m.psnr_db = m.max_abs_err = m.pct_de_gt_2 = std::nan("");
        return m;
    }
    for (const ImageError& e : v) {
        m.rmse += e.rmse;
        m.psnr_db += e.psnr_db;
        m.max_abs_err += e.max_abs_err;
        m.pct_de_gt_2 += e.pct_de_gt_2;
    }
    const double k = static_cast<double>(v.size());
    m.rmse /= k;
    m.psnr_db /= k;
    m.max_abs_err /= k;
    m.pct_de_gt_2 /= k;
    return m;
}

std::string num(double v, int decimals) {
    if (std::isnan(v))
        return "nan";
    if (std::isinf(v))
        return v > 0 ? "inf" : "-inf";
    return fmt::format("{:.{}f}", v, decimals);
}

// ---- the GL side ---------------------------------------------------------------------------

/// The orbit: `views` cameras on a circle around the default camera's target at its distance
/// and elevation (view 0 is the default camera's azimuth), up = world +z.
std::vector<tc::protocol::Camera> orbit(const tc::protocol::Camera& base, int views) {
    const glm::dvec3 target(base.target);
    const glm::dvec3 d = glm::dvec3(base.eye) - target;
    const double dist = std::sqrt(d.x * d.x + d.y * d.y + d.z * d.z);
    const double elevation = std::asin(std::clamp(d.z / dist, -0.95, 0.95));
    const double azimuth0 = std::atan2(d.y, d.x);
    std::vector<tc::protocol::Camera> out;
    for (int v = 0; v < views; ++v) {
        const double az = azimuth0 + 2.0 * std::numbers::pi * v / views;
        tc::protocol::Camera c = base;
        c.eye = glm::vec3(target + dist * glm::dvec3(std::cos(elevation) * std::cos(az),
                                                     std::cos(elevation) * std::sin(az),
                                                     std::sin(elevation)));
        c.up = {0.0f, 0.0f, 1.0f};
        out.push_back(c);
    }
    return out;
}

std::vector<int> error_view_indices(int views, int error_views) {
    std::vector<int> out;
    for (int k = 0; k < error_views; ++k)
        out.push_back(k * views / error_views);
    return out;
}

[[noreturn]] void fail(const std::string& what) {
    std::fprintf(stderr, "quality_bench: %s\n", what.c_str());
    std::exit(1);
}

Scene scene_from(const json& patch, int width, int height, const Quality& quality) {
    auto p = tc::protocol::apply_scene_patch(tc::protocol::default_scene_json(), patch);
    if (!p)
        fail(fmt::format("bad scene patch {}: {}: {}", patch.dump(), p.error().field,
                         p.error().message));
    Scene s = p->scene;
    s.viewport = {width, height};
    s.quality = quality;
    return s;
}

/// CPU time of the whole process (every thread: llvmpipe's rasteriser threads included), ms.
double process_cpu_ms() {
    timespec ts{};
    clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &ts);
    return 1e3 * static_cast<double>(ts.tv_sec) + 1e-6 * static_cast<double>(ts.tv_nsec);
}

struct Frame {
    double ms = 0;      // render + readback, wall clock
    double cpu_ms = 0;  // process CPU time of the whole render call
    tc::Image image;
};

Frame render(tc::gl::Renderer& r, tc::gl::GpuDataset& d, const Scene& s,
             const tc::protocol::Camera& c) {
    tc::gl::FrameTimings t;
    const double cpu0 = process_cpu_ms();
    auto img = r.render(d, s, c, &t);
    const double cpu = process_cpu_ms() - cpu0;
    if (!img)
        fail("render: " + img.error());
    return {t.render_ms + t.readback_ms, cpu, std::move(*img)};
}

/// One measured configuration: a scene over an orbit of a dataset.
struct Job {
    std::string label;  // for progress
    tc::gl::GpuDataset* gpu = nullptr;
    const std::vector<tc::protocol::Camera>* cams = nullptr;
    Scene scene;
    std::vector<double> ms, cpu_ms;
    std::map<int, tc::Image> images;  // of the views asked for, from the last round
};

Job make_job(std::string label, tc::gl::GpuDataset* gpu,
             const std::vector<tc::protocol::Camera>* cams, Scene scene) {
    Job j;
    j.label = std::move(label);
    j.gpu = gpu;
    j.cams = cams;
    j.scene = std::move(scene);
    return j;
}

/// One warm-up frame per job (view 0, not counted), then `repeats` rounds in each of which every
/// job renders its whole orbit once: the jobs are interleaved, so load changes on a shared
/// machine spread over all of them alike and their ratios stay meaningful.
void run_interleaved(tc::gl::Renderer& r, std::vector<Job>& jobs, int repeats,
                     const std::vector<int>& keep, const std::string& what) {
    for (Job& j : jobs)
        (void)render(r, *j.gpu, j.scene, j.cams->front());
    for (int rep = 0; rep < repeats; ++rep) {
        std::fprintf(stderr, "[%s] round %d/%d: %zu configurations\n", what.c_str(), rep + 1,
                     repeats, jobs.size());
        for (Job& j : jobs) {
            for (int v = 0; v < static_cast<int>(j.cams->size()); ++v) {
                Frame f = render(r, *j.gpu, j.scene, (*j.cams)[static_cast<std::size_t>(v)]);
                j.ms.push_back(f.ms);
                j.cpu_ms.push_back(f.cpu_ms);
                if (rep == repeats - 1 && std::find(keep.begin(), keep.end(), v) != keep.end())
                    j.images[v] = std::move(f.image);
            }
        }
    }
}

struct LoadedDataset {
    std::string name;
    std::shared_ptr<tc::Dataset> data;
    std::optional<tc::gl::GpuDataset> gpu;
    std::vector<tc::protocol::Camera> cams;
    std::map<std::tuple<int, int, int>, tc::Image> references;  // (view, width, height)
};

std::string dims_of(const tc::Grid& g) {
    return fmt::format("{}x{}x{}", g.dims.x, g.dims.y, g.dims.z);
}

std::optional<tc::DatasetEntry> entry_for(const std::string& name, const Options& o) {
    if (name == "phantom")
        return tc::builtin_phantom_entry();
    const fs::path d = o.data / "philips_dwi";
    if (!fs::exists(d / "dwi.nii.gz") || !fs::exists(d / "dwi.bval") ||
        !fs::exists(d / "dwi.bvec")) {
        const std::string msg = fmt::format(
            "philips_dwi: skipped, the shared test data is absent ({} has no "
            "dwi.nii.gz, dwi.bval and dwi.bvec; see --data)",
            d.string());
        std::fprintf(stderr, "%s\n", msg.c_str());
        std::printf("# %s\n", msg.c_str());
        return std::nullopt;
    }
    tc::DatasetEntry e;
    e.id = "philips_dwi";
    e.title = "Philips DWI 112x112x32x17 (WLS fit on load)";
    e.kind = tc::DatasetEntry::Kind::files;
    e.tensors.dwi = (d / "dwi.nii.gz").string();
    e.tensors.bval = (d / "dwi.bval").string();
    e.tensors.bvec = (d / "dwi.bvec").string();
    e.data_root = fs::canonical(d).string();
    return e;
}

std::shared_ptr<tc::Dataset> build(const tc::DatasetEntry& e) {
    std::fprintf(stderr, "loading %s ...\n", e.id.c_str());
    auto d = tc::build_dataset(e);
    if (!d)
        fail(fmt::format("building dataset {}: {}", e.id, d.error()));
    return *d;
}

tc::gl::GpuDataset upload(tc::gl::Renderer& r, const tc::Dataset& d) {
    auto g = r.upload(d.dti.get(), d.mri.get(), tc::protocol::Precision::fp16,
                      tc::gl::MriFormat::unorm16);
    if (!g)
        fail(fmt::format("uploading {}: {}", d.id, g.error()));
    return std::move(*g);
}

class CsvFile {
  public:
    CsvFile(const fs::path& path, const std::string& header) : path_(path), out_(path) {
        if (!out_)
            fail("cannot write " + path.string());
        out_ << header << '\n';
        out_.flush();
    }
    void row(const std::string& line) {
        out_ << line << '\n';
        out_.flush();  // partial results survive an interrupted run
    }
    const fs::path& path() const { return path_; }

  private:
    fs::path path_;
    std::ofstream out_;
};

// ---- the quality rows ----------------------------------------------------------------------

struct QualityRow {
    std::string dataset, preset, knob, value;
    int width = 0, height = 0;
    double ms_median = 0, ms_p95 = 0;
    ImageError err;
    double cpu_ms_median = 0;
};

struct Variation {
    std::string preset, knob, value;
    Quality quality;
};

std::vector<Variation> quality_variations() {
    std::vector<Variation> v;
    for (Preset p : {Preset::interactive, Preset::balanced, Preset::refined, Preset::reference}) {
        const std::string name(tc::protocol::to_string(p));
        v.push_back({name, "preset", name, tc::protocol::preset_quality(p)});
    }
    const Quality base = tc::protocol::preset_quality(Preset::balanced);
    auto add = [&](const std::string& knob, const std::string& value,
                   const std::function<void(Quality&)>& set) {
        Quality q = base;
        set(q);
        v.push_back({"balanced", knob, value, q});
    };
    for (float spv : {0.5f, 1.0f, 2.0f, 4.0f, 8.0f})
        add("samples_per_voxel", fmt::format("{}", spv),
            [=](Quality& q) { q.samples_per_voxel = spv; });
    for (float rs : {0.25f, 0.5f, 0.75f, 1.0f})
        add("resolution_scale", fmt::format("{}", rs),
            [=](Quality& q) { q.resolution_scale = rs; });
    for (auto s :
         {tc::protocol::Solver::robust, tc::protocol::Solver::hasan, tc::protocol::Solver::fast})
        add("solver", std::string(tc::protocol::to_string(s)), [=](Quality& q) { q.solver = s; });
    for (auto p : {tc::protocol::Precision::fp16, tc::protocol::Precision::fp32})
        add("precision", std::string(tc::protocol::to_string(p)),
            [=](Quality& q) { q.precision = p; });
    for (float t : {0.9f, 0.95f, 0.98f, 0.99f, 1.0f})
        add("termination", fmt::format("{}", t), [=](Quality& q) { q.termination = t; });
    for (bool j : {false, true})
        add("jitter", j ? "true" : "false", [=](Quality& q) { q.jitter = j; });
    for (bool e : {false, true})
        add("empty_space_skipping", e ? "true" : "false",
            [=](Quality& q) { q.empty_space_skipping = e; });
    return v;
}

const tc::Image& reference_image(LoadedDataset& ds, const Scene& scene, int view,
                                 const Options& o) {
    const auto key = std::make_tuple(view, scene.viewport.width, scene.viewport.height);
    if (auto it = ds.references.find(key); it != ds.references.end())
        return it->second;
    Scene ref = scene;
    ref.quality = tc::protocol::preset_quality(Preset::reference);
    const auto t0 = std::chrono::steady_clock::now();
    tc::Image img = tc::render_reference(*ds.data->dti, ds.data->mri.get(), ref,
                                         ds.cams[static_cast<std::size_t>(view)],
                                         tc::ReferenceOptions{o.threads});
    const double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    std::fprintf(stderr, "  CPU reference %s view %d %dx%d: %.1f s\n", ds.name.c_str(), view,
                 scene.viewport.width, scene.viewport.height, s);
    return ds.references.emplace(key, std::move(img)).first->second;
}

/// The rows on the Pareto front of (ms_median, error) per dataset: no other row of the dataset
/// is at least as fast and strictly more accurate, or faster and at least as accurate.
void write_pareto_front(const std::vector<QualityRow>& rows, const fs::path& path) {
    CsvFile f(path, "dataset,metric,ms_median,error,preset,knob,value");
    std::vector<std::string> datasets;
    for (const auto& r : rows)
        if (std::find(datasets.begin(), datasets.end(), r.dataset) == datasets.end())
            datasets.push_back(r.dataset);
    for (const std::string_view metric : {"pct_pixels_de_gt_2", "rmse"}) {
        for (const auto& ds : datasets) {
            std::vector<std::pair<double, const QualityRow*>> pts;
            for (const auto& r : rows) {
                const double e = metric == "rmse" ? r.err.rmse : r.err.pct_de_gt_2;
                if (r.dataset == ds && std::isfinite(e) && std::isfinite(r.ms_median))
                    pts.push_back({e, &r});
            }
            std::sort(pts.begin(), pts.end(), [](const auto& a, const auto& b) {
                return a.second->ms_median != b.second->ms_median
                           ? a.second->ms_median < b.second->ms_median
                           : a.first < b.first;
            });
            double best = INFINITY;
            for (const auto& [e, r] : pts) {
                if (e < best) {
                    best = e;
                    f.row(fmt::format("{},{},{},{},{},{},{}", ds, metric, num(r->ms_median, 2),
                                      num(e, 4), r->preset, r->knob, r->value));
                }
            }
        }
    }
}

void run_quality(tc::gl::Renderer& renderer, std::vector<LoadedDataset>& datasets,
                 const Options& o) {
    CsvFile csv(o.out / "quality.csv",
                "dataset,preset,knob,value,width,height,ms_median,ms_p95,rmse,psnr_db,"
                "max_abs_err,pct_pixels_de_gt_2,cpu_ms_median");
    std::printf(
        "\n# quality: %dx%d, %d views x %d repeats (all rows interleaved), errors over %d views "
        "against the CPU reference (reference knobs)\n",
        o.width, o.height, o.views, o.repeats, o.error_views);
    std::printf("%-12s %-10s %-22s %-8s %9s %9s %8s %8s %6s %8s %9s\n", "dataset", "preset", "knob",
                "value", "ms_median", "ms_p95", "rmse", "psnr_db", "max", "%dE>2", "cpu_ms");
    std::fflush(stdout);
    const std::vector<int> keep = error_view_indices(o.views, o.error_views);
    std::vector<QualityRow> rows;
    const auto variations = quality_variations();
    for (LoadedDataset& ds : datasets) {
        std::vector<Job> jobs;
        for (const Variation& var : variations)
            jobs.push_back(make_job(fmt::format("{}={}", var.knob, var.value), &*ds.gpu, &ds.cams,
                                    scene_from(json::object(), o.width, o.height, var.quality)));
        run_interleaved(renderer, jobs, o.repeats, keep, "quality " + ds.name);
        for (std::size_t i = 0; i < variations.size(); ++i) {
            const Variation& var = variations[i];
            const Job& job = jobs[i];
            std::vector<ImageError> errs;
            for (int v : keep)
                errs.push_back(compare(job.images.at(v), reference_image(ds, job.scene, v, o)));
            QualityRow r{
                ds.name,          var.preset,        var.knob,       var.value,
                o.width,          o.height,          median(job.ms), percentile(job.ms, 95),
                mean_error(errs), median(job.cpu_ms)};
            rows.push_back(r);
            csv.row(fmt::format("{},{},{},{},{},{},{},{},{},{},{},{},{}", r.dataset, r.preset,
                                r.knob, r.value, r.width, r.height, num(r.ms_median, 2),
                                num(r.ms_p95, 2), num(r.err.rmse, 4), num(r.err.psnr_db, 3),
                                num(r.err.max_abs_err, 2), num(r.err.pct_de_gt_2, 4),
                                num(r.cpu_ms_median, 2)));
            std::printf("%-12s %-10s %-22s %-8s %9.2f %9.2f %8.4f %8.3f %6.1f %8.4f %9.2f\n",
                        r.dataset.c_str(), r.preset.c_str(), r.knob.c_str(), r.value.c_str(),
                        r.ms_median, r.ms_p95, r.err.rmse, r.err.psnr_db, r.err.max_abs_err,
                        r.err.pct_de_gt_2, r.cpu_ms_median);
            std::fflush(stdout);
        }
    }
    write_pareto_front(rows, o.out / "pareto_front.csv");
}

// ---- feature costs -------------------------------------------------------------------------

struct Feature {
    std::string name;
    json with, without;
    std::optional<bool> ess_with, ess_without;  // quality.empty_space_skipping overrides
};

std::vector<Feature> features() {
    const json mri = {{"mri", {{"enabled", true}}}};
    const json base = json::object();
    auto merged = [](json a, const json& b) {
        a.merge_patch(b);
        return a;
    };
    const json filter_z = {{"direction", {0, 0, 1}},
                           {"cutoff_deg", 25},
                           {"sharpness", 0.4},
                           {"kind", "degree9"},
                           {"mirrored", true}};
    const json filter_y = {{"direction", {0, 1, 0}}, {"cutoff_deg", 30}};
    const json filter_x_hide = {{"direction", {1, 0, 0}}, {"cutoff_deg", 20}, {"hide", true}};
    const json filter_xy_hide = {{"direction", {1, 1, 0}}, {"cutoff_deg", 15}, {"hide", true}};
    json planes = json::array();
    for (const auto& [n, off] :
         std::vector<std::pair<std::array<int, 3>, double>>{{{1, 0, 0}, 60.0},
                                                            {{-1, 0, 0}, 60.0},
                                                            {{0, 1, 0}, 75.0},
                                                            {{0, -1, 0}, 75.0},
                                                            {{0, 0, 1}, 50.0},
                                                            {{0, 0, -1}, 50.0}})
        planes.push_back({{"normal", {n[0], n[1], n[2]}}, {"offset_mm", off}});
    const json tf2d_fa = {
        {"x", {0.3, 0.8}}, {"y", {0.0, 0.4}}, {"opacity", {{0, 0.08}, {0, 0.02}}}};
    const json tf2d_grad = {
        {"x", {0.3, 0.8}}, {"y", {0.0, 0.2}}, {"opacity", {{0, 0.02}, {0, 0.12}}}};
    std::vector<Feature> f{
        // The same scene (with the MRI, the slow case) on both sides: shows the noise of the
        // paired measurement (the renderers and GPU datasets are distinct but equal).
        {"control_same_scene", mri, mri, {}, {}},
        {"mri_layer", mri, base, {}, {}},
        {"mri_shading", merged(mri, {{"mri", {{"shading", {{"enabled", true}}}}}}), mri, {}, {}},
        {"tf2d_value_fa",
         merged(mri, {{"mri", {{"kind", "value_fa"}, {"transfer2d", tf2d_fa}}}}),
         mri,
         {},
         {}},
        {"tf2d_value_gradient",
         merged(mri, {{"mri", {{"kind", "value_gradient"}, {"transfer2d", tf2d_grad}}}}),
         mri,
         {},
         {}},
        {"lens_weights", merged(mri, {{"lens", {{"enabled", true}}}}), mri, {}, {}},
        {"lens_contour",
         merged(mri, {{"lens", {{"enabled", true}, {"model", "contour"}, {"mri_weight", 1}}}}),
         mri,
         {},
         {}},
        {"filters_1",
         {{"dti", {{"filters", json::array({filter_z})}, {"context", 0.1}}}},
         base,
         {},
         {}},
        {"filters_4",
         {{"dti",
           {{"filters", json::array({filter_z, filter_y, filter_x_hide, filter_xy_hide})},
            {"context", 0.1}}}},
         base,
         {},
         {}},
        {"clip_planes_6", {{"clip_planes", planes}}, base, {}, {}},
        {"fa_clip_0.3", {{"dti", {{"fa_clip", 0.3}}}}, base, {}, {}},
        {"importance_two_pass", merged(mri, {{"compositing", "importance"}}), mri, {}, {}},
        {"brightness",
         {{"dti", {{"transfer", {{"brightness", {{0.2, 0.6}, {0.8, 1.4}}}}}}}},
         base,
         {},
         {}},
        {"measure_cl", {{"dti", {{"measure", "cl"}}}}, base, {}, {}},
        {"empty_space_skipping", base, base, true, false},
    };
    for (double r : {0.05, 0.2, 0.45})
        f.push_back({fmt::format("lens_radius_{}", r),
                     merged(mri, {{"lens", {{"enabled", true}, {"radius", r}}}}),
                     mri,
                     {},
                     {}});
    return f;
}

void run_features(tc::gl::Renderer& ra, tc::gl::Renderer& rb, LoadedDataset& ds,
                  tc::gl::GpuDataset& gpu_b, const Options& o) {
    CsvFile csv(o.out / "features.csv",
                "dataset,feature,width,height,ms_with,ms_without,cost_ms,cpu_ms_with,"
                "cpu_ms_without,cpu_cost_ms");
    std::printf(
        "\n# features: %s %dx%d balanced, %d views x %d repeats, with/without "
        "alternating; cost = median of the paired differences\n",
        ds.name.c_str(), o.width, o.height, o.feature_views, o.feature_repeats);
    std::printf("%-22s %9s %11s %9s %11s %14s %12s\n", "feature", "ms_with", "ms_without",
                "cost_ms", "cpu_ms_with", "cpu_ms_without", "cpu_cost_ms");
    const auto cams = orbit(ds.data->default_camera, o.feature_views);
    std::fflush(stdout);
    const Quality balanced = tc::protocol::preset_quality(Preset::balanced);
    const auto list = features();
    for (std::size_t i = 0; i < list.size(); ++i) {
        const Feature& f = list[i];
        std::fprintf(stderr, "[features %zu/%zu] %s\n", i + 1, list.size(), f.name.c_str());
        Scene with = scene_from(f.with, o.width, o.height, balanced);
        Scene without = scene_from(f.without, o.width, o.height, balanced);
        if (f.ess_with)
            with.quality.empty_space_skipping = *f.ess_with;
        if (f.ess_without)
            without.quality.empty_space_skipping = *f.ess_without;
        // Each scene keeps its own renderer and GPU dataset, so alternating them rebuilds no
        // tables or occupancy grids; one warm-up frame each.
        (void)render(ra, *ds.gpu, with, cams.front());
        (void)render(rb, gpu_b, without, cams.front());
        std::vector<double> mw, mo, diff, cw, co, cdiff;
        int k = 0;
        for (int rep = 0; rep < o.feature_repeats; ++rep) {
            for (const auto& cam : cams) {
                Frame a, b;
                if (k++ % 2 == 0) {
                    a = render(ra, *ds.gpu, with, cam);
                    b = render(rb, gpu_b, without, cam);
                } else {
                    b = render(rb, gpu_b, without, cam);
                    a = render(ra, *ds.gpu, with, cam);
                }
                mw.push_back(a.ms);
                mo.push_back(b.ms);
                diff.push_back(a.ms - b.ms);
                cw.push_back(a.cpu_ms);
                co.push_back(b.cpu_ms);
                cdiff.push_back(a.cpu_ms - b.cpu_ms);
            }
        }
        if (o.feature_errors) {
            for (const auto& [label, r, g, s] : {std::tuple{"with", &ra, &*ds.gpu, &with},
                                                 std::tuple{"without", &rb, &gpu_b, &without}}) {
                Scene ref = *s;
                ref.quality = tc::protocol::preset_quality(Preset::reference);
                const tc::Image cpu =
                    tc::render_reference(*ds.data->dti, ds.data->mri.get(), ref, cams.front(),
                                         tc::ReferenceOptions{o.threads});
                const ImageError e = compare(render(*r, *g, *s, cams.front()).image, cpu);
                std::printf("  error %-8s rmse %8.4f  max %5.1f  %%dE>2 %8.4f\n", label, e.rmse,
                            e.max_abs_err, e.pct_de_gt_2);
            }
        }
        const double w = median(mw), wo = median(mo), cost = median(diff);
        const double c_w = median(cw), c_wo = median(co), c_cost = median(cdiff);
        csv.row(fmt::format("{},{},{},{},{},{},{},{},{},{}", ds.name, f.name, o.width, o.height,
                            num(w, 2), num(wo, 2), num(cost, 2), num(c_w, 2), num(c_wo, 2),
                            num(c_cost, 2)));
        std::printf("%-22s %9.2f %11.2f %9.2f %11.2f %14.2f %12.2f\n", f.name.c_str(), w, wo, cost,
                    c_w, c_wo, c_cost);
        std::fflush(stdout);
    }
}

// ---- scaling -------------------------------------------------------------------------------

void run_scaling(tc::gl::Renderer& renderer, LoadedDataset& phantom, const Options& o) {
    CsvFile csv(o.out / "scaling.csv", "dataset,dims,width,height,ms_median,ms_p95,cpu_ms_median");
    std::printf("\n# scaling: balanced, %d views x %d repeats, all configurations interleaved\n",
                o.views, o.repeats);
    std::printf("%-14s %-12s %6s %6s %9s %9s %9s\n", "dataset", "dims", "width", "height",
                "ms_median", "ms_p95", "cpu_ms");
    std::fflush(stdout);
    const Quality balanced = tc::protocol::preset_quality(Preset::balanced);
    // The tensor grid: N^3 over the same 192 mm cube (the phantom's head is the same in mm),
    // the MRI on the same grid (DTI-only scenes do not read it).
    const std::vector<int> grid_sides = o.smoke ? std::vector<int>{64} : std::vector{64, 128, 256};
    std::vector<LoadedDataset> grids(grid_sides.size());
    std::vector<Job> jobs;
    std::vector<std::string> names;
    for (std::size_t k = 0; k < grid_sides.size(); ++k) {
        const int n = grid_sides[k];
        tc::DatasetEntry e;
        e.id = fmt::format("phantom{}", n);
        e.kind = tc::DatasetEntry::Kind::phantom;
        e.phantom.dims = {n, n, n};
        e.phantom.spacing_mm = 192.0 / n;
        e.phantom.mri_factor = 1;
        LoadedDataset& g = grids[k];
        g.name = e.id;
        g.data = build(e);
        g.gpu = upload(renderer, *g.data);
        g.cams = orbit(g.data->default_camera, o.views);
    }
    for (LoadedDataset& g : grids) {
        jobs.push_back(make_job(g.name, &*g.gpu, &g.cams,
                                scene_from(json::object(), o.width, o.height, balanced)));
        names.push_back(g.name);
    }
    // The image size, default phantom.
    const std::vector<std::pair<int, int>> sizes =
        o.smoke
            ? std::vector<std::pair<int, int>>{{64, 64}, {128, 96}}
            : std::vector<std::pair<int, int>>{{256, 256}, {512, 512}, {1024, 768}, {1920, 1080}};
    for (const auto& [w, h] : sizes) {
        jobs.push_back(make_job(fmt::format("{}x{}", w, h), &*phantom.gpu, &phantom.cams,
                                scene_from(json::object(), w, h, balanced)));
        names.push_back(phantom.name);
    }
    run_interleaved(renderer, jobs, o.repeats, {}, "scaling");
    for (std::size_t k = 0; k < jobs.size(); ++k) {
        const Job& j = jobs[k];
        const std::string dims =
            dims_of(k < grids.size() ? grids[k].data->dti->grid : phantom.data->dti->grid);
        const int w = j.scene.viewport.width, h = j.scene.viewport.height;
        const double med = median(j.ms), p95 = percentile(j.ms, 95), cpu = median(j.cpu_ms);
        csv.row(fmt::format("{},{},{},{},{},{},{}", names[k], dims, w, h, num(med, 2), num(p95, 2),
                            num(cpu, 2)));
        std::printf("%-14s %-12s %6d %6d %9.2f %9.2f %9.2f\n", names[k].c_str(), dims.c_str(), w, h,
                    med, p95, cpu);
        std::fflush(stdout);
    }
}

// ---- the plot ------------------------------------------------------------------------------

void plot(const Options& o, const std::vector<std::string>& datasets) {
    const fs::path script = fs::path(TENSORCAST_SOURCE_DIR) / "tests" / "bench" / "plot_pareto.gp";
    const std::string out = o.out.string();
    std::string names;
    for (const auto& d : datasets)
        names += (names.empty() ? "" : " ") + d;
    for (const std::string& s : {out, script.string()}) {
        if (s.find_first_of("'\"\\$`") != std::string::npos) {
            std::fprintf(stderr, "quality_bench: not plotting: path %s has quotes in it\n",
                         s.c_str());
            return;
        }
    }
    const std::string cmd =
        fmt::format("gnuplot -e \"dir='{}'; datasets='{}'\" '{}'", out, names, script.string());
    std::fprintf(stderr, "plotting: %s\n", cmd.c_str());
    const int rc = std::system(cmd.c_str());
    if (rc != 0)
        std::fprintf(stderr,
                     "quality_bench: gnuplot failed (exit %d); install gnuplot-nox "
                     "(deploy/setup.sh) and rerun the command above\n",
                     rc);
    else
        std::printf("\n# plot: %s\n", (o.out / "pareto.png").string().c_str());
}

}  // namespace

int main(int argc, char** argv) {
    const Options o = parse_options(argc, argv);
    std::error_code ec;
    fs::create_directories(o.out, ec);
    if (ec)
        fail(fmt::format("cannot create {}: {}", o.out.string(), ec.message()));

    auto platform = tc::gl::EglPlatform::create(tc::gl::EglPlatform::options_from_environment());
    if (!platform)
        fail("no OpenGL context: " + platform.error());
    auto ra = tc::gl::Renderer::create(tc::ShaderLibrary::embedded());
    auto rb = tc::gl::Renderer::create(tc::ShaderLibrary::embedded());
    if (!ra || !rb)
        fail("renderer: " + (ra ? rb.error() : ra.error()));
    std::printf("# quality_bench: GL_RENDERER %s (%s), %u hardware threads\n",
                platform->renderer().c_str(), platform->description().c_str(),
                std::thread::hardware_concurrency());
    std::printf("# output: %s\n", o.out.string().c_str());
    std::fflush(stdout);
    {
        std::ofstream run(o.out / "run.txt");
        std::string args;
        for (int i = 1; i < argc; ++i)
            args += std::string(" ") + argv[i];
        const std::time_t now = std::time(nullptr);
        char when[64];
        std::strftime(when, sizeof when, "%Y-%m-%d %H:%M:%S UTC", std::gmtime(&now));
        run << "command: quality_bench" << args << "\n"
            << "date: " << when << "\n"
            << "GL_RENDERER: " << platform->renderer() << " (" << platform->description() << ")\n"
            << "hardware threads: " << std::thread::hardware_concurrency() << "\n"
            << "size: " << o.width << "x" << o.height << ", views: " << o.views
            << ", error views: " << o.error_views << ", repeats: " << o.repeats
            << ", feature views: " << o.feature_views << ", feature repeats: " << o.feature_repeats
            << "\n"
            << "ms: FrameTimings render_ms + readback_ms, wall clock (preparation excluded); "
               "cpu_ms: process CPU time of the render call; one warm-up frame per "
               "configuration not counted; compared configurations interleaved\n";
    }

    std::vector<LoadedDataset> datasets;
    for (const std::string& name : o.datasets) {
        auto e = entry_for(name, o);
        if (!e)
            continue;
        LoadedDataset ds;
        ds.name = name;
        ds.data = build(*e);
        ds.gpu = upload(*ra, *ds.data);
        ds.cams = orbit(ds.data->default_camera, o.views);
        std::printf("# dataset %s: tensors %s%s\n", name.c_str(),
                    dims_of(ds.data->dti->grid).c_str(),
                    ds.data->mri ? (", MRI " + dims_of(ds.data->mri->grid)).c_str() : "");
        datasets.push_back(std::move(ds));
    }
    if (datasets.empty())
        fail("no dataset to measure");

    std::vector<std::string> measured;
    for (const auto& d : datasets)
        measured.push_back(d.name);
    if (!o.skip_quality) {
        run_quality(*ra, datasets, o);
        if (o.plot)
            plot(o, measured);
    }
    LoadedDataset* phantom = nullptr;
    for (auto& d : datasets)
        if (d.name == "phantom")
            phantom = &d;
    if ((!o.skip_features || !o.skip_scaling) && !phantom)
        std::fprintf(stderr, "feature costs and scaling need the phantom: skipped\n");
    if (phantom && !o.skip_features) {
        tc::gl::GpuDataset gpu_b = upload(*rb, *phantom->data);
        run_features(*ra, *rb, *phantom, gpu_b, o);
    }
    if (phantom && !o.skip_scaling)
        run_scaling(*ra, *phantom, o);
    std::fprintf(stderr, "done: %s\n", o.out.string().c_str());
    return 0;
}
