#include "volume/volume_loader.hpp"

#include <fmt/format.h>
#include <algorithm>
#include <array>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <sstream>

#include <glm/matrix.hpp>

namespace tc {
namespace {

constexpr std::array<std::pair<TensorLayout, std::string_view>, 5> kLayouts{{
    {TensorLayout::automatic, "auto"},
    {TensorLayout::fsl, "fsl"},
    {TensorLayout::mrtrix, "mrtrix"},
    {TensorLayout::symmatrix, "symmatrix"},
    {TensorLayout::nrrd, "nrrd"},
}};
constexpr std::array<std::pair<TensorFrame, std::string_view>, 5> kFrames{{
    {TensorFrame::automatic, "auto"},
    {TensorFrame::world, "world"},
    {TensorFrame::voxel, "voxel"},
    {TensorFrame::fsl, "fsl"},
    {TensorFrame::measurement, "measurement"},
}};

Tensor6<double> rotate(const Tensor6<double>& t, const glm::dmat3& m) {
    // glm is column-major: d[c][r].
    const glm::dmat3 d(t.xx, t.xy, t.xz, t.xy, t.yy, t.yz, t.xz, t.yz, t.zz);
    const glm::dmat3 r = m * d * glm::transpose(m);
    return {r[0][0], r[1][0], r[2][0], r[1][1], r[2][1], r[2][2]};
}

bool is_identity(const glm::dmat3& m) {
    for (int c = 0; c < 3; ++c) {
        for (int r = 0; r < 3; ++r) {
            if (m[c][r] != (c == r ? 1.0 : 0.0))
                return false;
        }
    }
    return true;
}

/// The reader's warnings about a file (no orientation, fields it had to assume), passed on.
void take_warnings(const VolumeHeader& h, LoadReport& report) {
    report.warnings.insert(report.warnings.end(), h.warnings.begin(), h.warnings.end());
}

Grid grid_of(const VolumeHeader& h) {
    Grid g;
    g.dims = {static_cast<int>(h.dims[0]), static_cast<int>(h.dims[1]),
              static_cast<int>(h.dims[2])};
    g.voxel_to_world = h.voxel_to_world;
    return g;
}

std::expected<std::string, std::string> read_small_text(const std::string& path) {
    std::error_code ec;
    if (!std::filesystem::is_regular_file(path, ec))
        return std::unexpected(fmt::format("{}: no such file", path));
    const auto size = std::filesystem::file_size(path, ec);
    if (ec || size > (1u << 20)) {
        return std::unexpected(fmt::format(
            "{}: {} bytes is too large for a gradient file (1 MiB at most)", path, ec ? 0 : size));
    }
    std::ifstream in(path, std::ios::binary);
    std::ostringstream s;
    s << in.rdbuf();
    if (!in && !in.eof())
        return std::unexpected(fmt::format("{}: cannot read the file", path));
    return s.str();
}

/// Reports a fraction only when it has moved by a percent.
class Throttle {
  public:
    Throttle(const StageProgress& p, std::string_view stage) : p_(p), stage_(stage) {}
    /// May run on a fitting worker thread: nothing thrown by the listener may leave it.
    void operator()(double f) noexcept {
        if (p_ && (f >= last_ + 0.01 || f >= 1.0)) {
            last_ = f;
            try {
                p_(stage_, f);
            } catch (...) {  // a progress report is not worth a load
            }
        }
    }

  private:
    const StageProgress& p_;
    std::string_view stage_;
    double last_ = -1.0;
};

/// Reads a mask on `grid`: one byte per voxel, 1 inside (non-zero and not NaN).
std::expected<std::vector<unsigned char>, std::string> read_mask(const std::string& path,
                                                                 const Grid& grid,
                                                                 const ReadLimits& limits,
                                                                 LoadReport& report) {
    auto m = read_volume(path, limits);
    if (!m)
        return std::unexpected(m.error());
    const auto& h = m->header;
    take_warnings(h, report);
    if (h.components != 1) {
        return std::unexpected(fmt::format("{}: a mask must be one 3-D volume, this has {} volumes",
                                           path, h.components));
    }
    if (h.dims[0] != grid.dims.x || h.dims[1] != grid.dims.y || h.dims[2] != grid.dims.z) {
        return std::unexpected(
            fmt::format("{}: the mask's grid {}x{}x{} is not the tensor grid {}x{}x{}", path,
                        h.dims[0], h.dims[1], h.dims[2], grid.dims.x, grid.dims.y, grid.dims.z));
    }
    double worst = 0.0;
    for (int c = 0; c < 4; ++c) {
        for (int r = 0; r < 3; ++r)
            worst = std::max(worst, std::abs(h.voxel_to_world[c][r] - grid.voxel_to_world[c][r]));
    }
    const glm::dvec3 sp = grid.spacing();
    if (worst > 0.01 * std::min({sp.x, sp.y, sp.z})) {
        report.warnings.push_back(fmt::format(
            "{}: the mask's affine differs from the tensors' by up to {:.3g} mm; applied voxel "
            "by voxel",
            path, worst));
    }
    std::vector<unsigned char> bytes(m->data.size());
    std::size_t inside = 0;
    for (std::size_t i = 0; i < m->data.size(); ++i) {
        bytes[i] = m->data[i] != 0.0f && !std::isnan(m->data[i]);
        inside += bytes[i];
    }
    report.notes.push_back(
        fmt::format("mask {}: {} of {} voxels inside", path, inside, m->data.size()));
    return bytes;
}

}  // namespace

std::optional<TensorLayout> parse_tensor_layout(std::string_view name) {
    for (const auto& [l, n] : kLayouts) {
        if (n == name)
            return l;
    }
    return std::nullopt;
}

std::optional<TensorFrame> parse_tensor_frame(std::string_view name) {
    for (const auto& [f, n] : kFrames) {
        if (n == name)
            return f;
    }
    return std::nullopt;
}

std::string_view to_string(TensorLayout layout) {
    for (const auto& [l, n] : kLayouts) {
        if (l == layout)
            return n;
    }
    return "?";
}

std::string_view to_string(TensorFrame frame) {
    for (const auto& [f, n] : kFrames) {
        if (f == frame)
            return n;
    }
    return "?";
}

glm::dmat3 orthogonal_part(const glm::dmat3& m) {
    // Newton iteration for the polar factor: X <- (X + X^-T) / 2, quadratic convergence.
    glm::dmat3 x = m;
    for (int i = 0; i < 50; ++i) {
        const glm::dmat3 next = 0.5 * (x + glm::transpose(glm::inverse(x)));
        double d = 0.0;
        for (int c = 0; c < 3; ++c) {
            for (int r = 0; r < 3; ++r)
                d = std::max(d, std::abs(next[c][r] - x[c][r]));
        }
        x = next;
        if (d < 1e-15)
            break;
    }
    return x;
}

glm::dmat3 frame_to_world(const glm::dmat4& voxel_to_world, TensorFrame frame,
                          const glm::dmat3& measurement) {
    const glm::dmat3 a(voxel_to_world);
    switch (frame) {
        case TensorFrame::voxel:
            return orthogonal_part(a);
        case TensorFrame::fsl: {
            glm::dmat3 flip(1.0);
            if (glm::determinant(a) > 0)
                flip[0][0] = -1.0;
            return orthogonal_part(a) * flip;
        }
        case TensorFrame::measurement:
            return measurement;
        case TensorFrame::world:
        case TensorFrame::automatic:
            break;
    }
    return glm::dmat3(1.0);
}

std::expected<TensorInterpretation, std::string> interpret_tensor_header(const VolumeHeader& h,
                                                                         TensorLayout layout,
                                                                         TensorFrame frame) {
    constexpr int kSymmatrix = 1005;  // NIFTI_INTENT_SYMMATRIX
    TensorInterpretation out;
    const bool nrrd = h.format == "NRRD";
    if (layout == TensorLayout::automatic) {
        if (nrrd) {
            out.layout = TensorLayout::nrrd;
            out.reason = fmt::format("NRRD with {} components ({})", h.components,
                                     h.intent_name.empty() ? "no kind" : h.intent_name);
        } else if (h.intent_code == kSymmatrix) {
            out.layout = TensorLayout::symmatrix;
            out.reason = "NIfTI intent SYMMATRIX";
        } else if (h.components == 6 && h.description.find("MRtrix") != std::string::npos) {
            out.layout = TensorLayout::mrtrix;
            out.reason = fmt::format("written by MRtrix3 (\"{}\")", h.description);
        } else if (h.components == 6) {
            return std::unexpected(fmt::format(
                "{}: 6 volumes with nothing in the header to say their order; set the layout: "
                "\"fsl\" (dtifit: xx xy xz yy yz zz) or \"mrtrix\" (D11 D22 D33 D12 D13 D23)",
                h.path));
        } else {
            return std::unexpected(fmt::format(
                "{}: not a tensor volume: it has {} component(s) per voxel, a tensor needs 6 "
                "(or 7 with confidence, in NRRD)",
                h.path, h.components));
        }
    } else {
        out.layout = layout;
        out.reason = "set in the catalogue";
    }
    const bool want7 = out.layout == TensorLayout::nrrd && h.components == 7;
    if (h.components != 6 && !want7) {
        return std::unexpected(
            fmt::format("{}: layout \"{}\" needs {} components per voxel, the file has {}", h.path,
                        to_string(out.layout), out.layout == TensorLayout::nrrd ? "7 (or 6)" : "6",
                        h.components));
    }
    if (!nrrd && out.layout == TensorLayout::nrrd) {
        return std::unexpected(
            fmt::format("{}: layout \"nrrd\" is for NRRD files; this is {}", h.path, h.format));
    }
    if (frame == TensorFrame::automatic) {
        switch (out.layout) {
            case TensorLayout::fsl:
                out.frame = TensorFrame::fsl;
                break;
            case TensorLayout::nrrd:
                out.frame = h.measurement_frame ? TensorFrame::measurement : TensorFrame::world;
                break;
            default:
                out.frame = TensorFrame::world;
                break;
        }
    } else {
        out.frame = frame;
    }
    if (out.frame == TensorFrame::measurement && !h.measurement_frame) {
        return std::unexpected(
            fmt::format("{}: frame \"measurement\" but the file has no measurement frame", h.path));
    }
    return out;
}

std::expected<GradientTable, std::string> read_fsl_gradients(const std::string& bval_path,
                                                             const std::string& bvec_path) {
    auto bval = read_small_text(bval_path);
    if (!bval)
        return std::unexpected(bval.error());
    auto bvec = read_small_text(bvec_path);
    if (!bvec)
        return std::unexpected(bvec.error());
    auto t = parse_fsl_gradients(*bval, *bvec);
    if (!t)
        return std::unexpected(fmt::format("{} / {}: {}", bval_path, bvec_path, t.error()));
    return t;
}

std::expected<TensorVolume, std::string> load_tensor_volume(const TensorSource& s,
                                                            const ReadLimits& limits,
                                                            const StageProgress& progress,
                                                            LoadReport& report) {
    if (s.tensor.empty() == s.dwi.empty()) {
        return std::unexpected(
            std::string("a tensor source needs either a tensor file or a DWI "
                        "series (with bval and bvec), not both"));
    }
    Throttle read_progress(progress, "read");
    TensorVolume out;
    if (!s.tensor.empty()) {
        auto header = read_volume_header(s.tensor, limits);
        if (!header)
            return std::unexpected(header.error());
        auto how = interpret_tensor_header(*header, s.layout, s.frame);
        if (!how)
            return std::unexpected(how.error());
        read_progress(0.0);
        auto raw = read_volume(s.tensor, limits);
        if (!raw)
            return std::unexpected(raw.error());
        read_progress(1.0);
        const auto& h = raw->header;
        // Decided again from the header the data came with (the file may have changed since).
        how = interpret_tensor_header(h, s.layout, s.frame);
        if (!how)
            return std::unexpected(how.error());
        take_warnings(h, report);
        out.grid = grid_of(h);
        const glm::dmat3 m = frame_to_world(h.voxel_to_world, how->frame,
                                            h.measurement_frame.value_or(glm::dmat3(1.0)));
        report.notes.push_back(fmt::format("{}: layout {} ({}), frame {}", s.tensor,
                                           to_string(how->layout), how->reason,
                                           to_string(how->frame)));
        const std::size_t n = out.grid.voxel_count();
        const bool conf = h.components == 7;
        const bool rotate_needed = !is_identity(m);
        out.components.assign(n * 6, 0.0f);
        const float* d = raw->data.data();
        auto c = [&](std::size_t comp, std::size_t i) {
            return static_cast<double>(d[comp * n + i]);
        };
        for (std::size_t i = 0; i < n; ++i) {
            Tensor6<double> t;
            switch (how->layout) {
                case TensorLayout::mrtrix:
                    t = {c(0, i), c(3, i), c(4, i), c(1, i), c(5, i), c(2, i)};
                    break;
                case TensorLayout::symmatrix:
                    t = {c(0, i), c(1, i), c(3, i), c(2, i), c(4, i), c(5, i)};
                    break;
                case TensorLayout::nrrd:
                    if (conf) {
                        if (!(c(0, i) >= 0.5))
                            continue;  // Teem's confidence: masked out
                        t = {c(1, i), c(2, i), c(3, i), c(4, i), c(5, i), c(6, i)};
                        break;
                    }
                    [[fallthrough]];
                default:
                    t = {c(0, i), c(1, i), c(2, i), c(3, i), c(4, i), c(5, i)};
                    break;
            }
            if (!std::isfinite(t.xx) || !std::isfinite(t.xy) || !std::isfinite(t.xz) ||
                !std::isfinite(t.yy) || !std::isfinite(t.yz) || !std::isfinite(t.zz)) {
                ++report.non_finite_voxels;
                continue;
            }
            if (rotate_needed)
                t = rotate(t, m);
            out.set(i,
                    {static_cast<float>(t.xx), static_cast<float>(t.xy), static_cast<float>(t.xz),
                     static_cast<float>(t.yy), static_cast<float>(t.yz), static_cast<float>(t.zz)});
        }
    } else {
        auto table = read_fsl_gradients(s.bval, s.bvec);
        if (!table)
            return std::unexpected(table.error());
        auto header = read_volume_header(s.dwi, limits);
        if (!header)
            return std::unexpected(header.error());
        if (static_cast<std::size_t>(header->components) != table->bvals.size()) {
            return std::unexpected(fmt::format("{}: {} volumes, but {} and {} list {} gradients",
                                               s.dwi, header->components, s.bval, s.bvec,
                                               table->bvals.size()));
        }
        FitOptions options;
        options.method = s.fit_method;
        Throttle fit_progress(progress, "fit");
        options.progress = [&](double f) { fit_progress(f); };
        auto fitter = TensorFitter::create(*table, options);
        if (!fitter)
            return std::unexpected(fmt::format("{} / {}: {}", s.bval, s.bvec, fitter.error()));
        read_progress(0.0);
        auto raw = read_volume(s.dwi, limits);
        if (!raw)
            return std::unexpected(raw.error());
        read_progress(1.0);
        const auto& h = raw->header;
        take_warnings(h, report);
        if (static_cast<std::size_t>(h.components) != table->bvals.size()) {
            return std::unexpected(fmt::format("{}: {} volumes, but {} and {} list {} gradients",
                                               s.dwi, h.components, s.bval, s.bvec,
                                               table->bvals.size()));
        }
        out.grid = grid_of(h);
        const std::size_t n = out.grid.voxel_count();
        for (std::size_t i = 0; i < n; ++i) {
            for (std::size_t v = 0; v < table->bvals.size(); ++v) {
                if (!std::isfinite(raw->data[v * n + i])) {
                    ++report.non_finite_voxels;  // the fit gives these the zero tensor
                    break;
                }
            }
        }
        // With a mask, only the voxels inside it are fitted; the rest keep the zero tensor.
        std::vector<unsigned char> inside;
        if (!s.mask.empty()) {
            auto m = read_mask(s.mask, out.grid, limits, report);
            if (!m)
                return std::unexpected(m.error());
            inside = std::move(*m);
        }
        const auto tensors = fitter->fit_volume(raw->data, n, inside);
        raw->data = {};
        const glm::dmat3 m = frame_to_world(h.voxel_to_world, TensorFrame::fsl);
        out.components.resize(n * 6);
        for (std::size_t i = 0; i < n; ++i) {
            const auto& f = tensors[i];
            const Tensor6<double> t = rotate({f.xx, f.xy, f.xz, f.yy, f.yz, f.zz}, m);
            out.set(i,
                    {static_cast<float>(t.xx), static_cast<float>(t.xy), static_cast<float>(t.xz),
                     static_cast<float>(t.yy), static_cast<float>(t.yz), static_cast<float>(t.zz)});
        }
        report.notes.push_back(
            fmt::format("{}: fitted by {} ({} volumes, {} b0), bvecs in the FSL frame", s.dwi,
                        s.fit_method == FitMethod::wls ? "WLS" : "OLS", table->bvals.size(),
                        fitter->b0_count()));
    }
    if (!s.mask.empty() && !s.tensor.empty()) {  // (a DWI fit honoured it already)
        auto m = read_mask(s.mask, out.grid, limits, report);
        if (!m)
            return std::unexpected(m.error());
        for (std::size_t i = 0; i < m->size(); ++i) {
            if (!(*m)[i])
                out.set(i, {});
        }
    }
    return out;
}

std::expected<ScalarVolume, std::string> load_scalar_volume(const std::string& path,
                                                            const ReadLimits& limits,
                                                            const StageProgress& progress,
                                                            LoadReport& report) {
    auto header = read_volume_header(path, limits);
    if (!header)
        return std::unexpected(header.error());
    if (header->components != 1) {
        return std::unexpected(fmt::format("{}: an MRI volume must be 3-D, this one has {} volumes",
                                           path, header->components));
    }
    Throttle read_progress(progress, "read");
    read_progress(0.0);
    auto raw = read_volume(path, limits);
    if (!raw)
        return std::unexpected(raw.error());
    read_progress(1.0);
    take_warnings(raw->header, report);
    ScalarVolume v;
    v.grid = grid_of(raw->header);
    v.values = std::move(raw->data);
    for (float& x : v.values) {
        if (!std::isfinite(x)) {
            x = 0.0f;
            ++report.non_finite_voxels;
        }
    }
    return v;
}

std::expected<std::uint64_t, std::string> estimate_tensor_bytes(const TensorSource& s,
                                                                const ReadLimits& limits) {
    const std::string& path = s.tensor.empty() ? s.dwi : s.tensor;
    auto h = read_volume_header(path, limits);
    if (!h)
        return std::unexpected(h.error());
    const std::uint64_t voxels = h->voxels();
    // The file's own buffer, its float copy, and the result.
    return h->data_bytes + voxels * static_cast<std::uint64_t>(h->components) * 4 + voxels * 24;
}

std::expected<std::uint64_t, std::string> estimate_scalar_bytes(const std::string& path,
                                                                const ReadLimits& limits) {
    auto h = read_volume_header(path, limits);
    if (!h)
        return std::unexpected(h.error());
    return h->data_bytes + h->voxels() * static_cast<std::uint64_t>(h->components) * 4;
}

}  // namespace tc
