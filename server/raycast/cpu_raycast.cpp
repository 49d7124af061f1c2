#include "raycast/cpu_raycast.hpp"

#include "raycast/tensor_solvers.hpp"

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstddef>
#include <limits>
#include <numbers>
#include <thread>
#include <vector>

#include <glm/geometric.hpp>
#include <glm/mat3x3.hpp>
#include <glm/matrix.hpp>
#include <glm/vec4.hpp>

namespace tc {
namespace {

/// The eight texels GL_LINEAR with clamp-to-edge reads at `tex`, and their weights.
struct Corners {
    std::size_t index[8];
    double weight[8];
};

Corners trilinear_corners(const Grid& grid, const glm::dvec3& tex) {
    const glm::ivec3 n = grid.dims;
    std::size_t lo[3], hi[3];
    double w1[3];
    for (int a = 0; a < 3; ++a) {
        // Clamped first so that any coordinate converts to int; the result is the same.
        const double p = std::clamp(tex[a] * n[a] - 0.5, -1.0, static_cast<double>(n[a]));
        const double f = std::floor(p);
        w1[a] = p - f;
        const int b = static_cast<int>(f);
        lo[a] = static_cast<std::size_t>(std::clamp(b, 0, n[a] - 1));
        hi[a] = static_cast<std::size_t>(std::clamp(b + 1, 0, n[a] - 1));
    }
    const std::size_t nx = static_cast<std::size_t>(n.x), ny = static_cast<std::size_t>(n.y);
    Corners c;
    for (int k = 0; k < 8; ++k) {
        const std::size_t i = k & 1 ? hi[0] : lo[0];
        const std::size_t j = k & 2 ? hi[1] : lo[1];
        const std::size_t z = k & 4 ? hi[2] : lo[2];
        c.index[k] = (z * ny + j) * nx + i;
        c.weight[k] = (k & 1 ? w1[0] : 1.0 - w1[0]) * (k & 2 ? w1[1] : 1.0 - w1[1]) *
                      (k & 4 ? w1[2] : 1.0 - w1[2]);
    }
    return c;
}

Tensor6<double> tensor_at(const TensorVolume& v, const Corners& c) {
    double acc[6] = {0, 0, 0, 0, 0, 0};
    for (int k = 0; k < 8; ++k) {
        const float* comp = &v.components[c.index[k] * 6];
        if (!(std::isfinite(comp[0]) && std::isfinite(comp[1]) && std::isfinite(comp[2]) &&
              std::isfinite(comp[3]) && std::isfinite(comp[4]) && std::isfinite(comp[5]))) {
            continue;  // a non-finite voxel is the zero tensor
        }
        const double wt = c.weight[k];
        for (int i = 0; i < 6; ++i)
            acc[i] += wt * static_cast<double>(comp[i]);
    }
    return {acc[0], acc[1], acc[2], acc[3], acc[4], acc[5]};
}

bool inside_unit_box(const glm::dvec3& t) {
    return t.x >= 0.0 && t.x <= 1.0 && t.y >= 0.0 && t.y <= 1.0 && t.z >= 0.0 && t.z <= 1.0;
}

/// mix(a, b, l), exactly a for l = 0 and exactly b for l = 1.
double mixd(double a, double b, double l) {
    if (l <= 0.0)
        return a;
    if (l >= 1.0)
        return b;
    return a + (b - a) * l;
}

double smoothstep_edges(double e0, double e1, double x) {
    if (!(e1 > e0))
        return x < e1 ? 0.0 : 1.0;
    return smoothstep_cubic((x - e0) / (e1 - e0));
}

double min_spacing(const Grid& g) {
    const glm::dvec3 s = g.spacing();
    return std::min({s.x, s.y, s.z});
}

double safe_finite(double x) {
    return std::isfinite(x) ? x : 0.0;
}

/// One directional filter, prepared: unit direction (and its mirror), cos of the cut-off and
/// the transition width, exactly as direction_weight computes them.
struct PreparedFilter {
    glm::dvec3 v{1.0, 0.0, 0.0};
    glm::dvec3 mirror{-1.0, 0.0, 0.0};
    double cut = 0.0;
    double width = 1.0;
    bool degree9 = false;
    bool hide = false;
    bool mirrored = false;

    double weight_for(const glm::dvec3& e1, const glm::dvec3& dir) const {
        const double c = std::clamp(std::abs(glm::dot(e1, dir)), 0.0, 1.0);
        const double x = width > 0.0 ? (c - cut) / width : (c >= cut ? 1.0 : 0.0);
        return degree9 ? smoothstep_9(x) : smoothstep_cubic(x);
    }
    double weight(const glm::dvec3& e1) const {
        const double w = weight_for(e1, v);
        return mirrored ? std::max(w, weight_for(e1, mirror)) : w;
    }
};

PreparedFilter prepare_filter(const protocol::DirectionFilter& f) {
    PreparedFilter p;
    const glm::dvec3 d(f.direction);
    const double len = glm::length(d);
    if (len > 0.0 && std::isfinite(len))
        p.v = d / len;
    p.mirror = mirror_sagittal(p.v);
    p.cut = std::cos(static_cast<double>(f.cutoff_deg) * std::numbers::pi / 180.0);
    p.width = std::max(static_cast<double>(f.sharpness), 1e-6) * (1.0 - p.cut);
    p.degree9 = f.kind == protocol::SmoothStepKind::degree9;
    p.hide = f.hide;
    p.mirrored = f.mirrored;
    return p;
}

struct PreparedFilters {
    std::vector<PreparedFilter> filters;
    double context = 0.0;

    double factor(const glm::dvec3& e1) const {
        if (filters.empty())
            return 1.0;
        bool any_keep = false;
        double keep = 0.0, s_hide = 1.0;
        for (const PreparedFilter& f : filters) {
            const double w = f.weight(e1);
            if (f.hide) {
                s_hide *= 1.0 - w;
            } else {
                keep = any_keep ? std::max(keep, w) : w;
                any_keep = true;
            }
        }
        const double s = (any_keep ? keep : 1.0) * s_hide;
        return context + (1.0 - context) * s;
    }
};

PreparedFilters prepare_filters(const protocol::DtiLayer& layer) {
    PreparedFilters p;
    p.context = std::clamp(static_cast<double>(layer.context), 0.0, 1.0);
    for (const protocol::DirectionFilter& f : layer.filters)
        p.filters.push_back(prepare_filter(f));
    return p;
}

/// The measure, reusing an eigen-decomposition the caller may need later.
double measure_of(const Tensor6<double>& t, protocol::Measure measure, EigenResult<double>& eig,
                  bool& have_eig) {
    switch (measure) {
        case protocol::Measure::fa:
            return fractional_anisotropy(t);
        case protocol::Measure::md:
            return safe_finite(t.trace() / 3.0);
        default:
            break;
    }
    if (!have_eig) {
        eig = eigen_robust(t);
        have_eig = true;
    }
    if (!eig.valid)
        return 0.0;
    const Anisotropy<double> a = anisotropy(eig.values);
    switch (measure) {
        case protocol::Measure::ra:
            return safe_finite(a.ra);
        case protocol::Measure::cl:
            return safe_finite(a.cl);
        case protocol::Measure::cp:
            return safe_finite(a.cp);
        case protocol::Measure::cs:
            return safe_finite(a.cs);
        default:
            return 0.0;
    }
}

/// Runs f(i) for i in [0, count) on `threads` workers (inline for one).
template <class F>
void parallel_for(int count, int threads, const F& f) {
    threads = std::clamp(threads, 1, std::max(count, 1));
    if (threads == 1) {
        for (int i = 0; i < count; ++i)
            f(i);
        return;
    }
    std::atomic<int> next{0};
    auto worker = [&] {
        for (int i = next.fetch_add(1); i < count; i = next.fetch_add(1))
            f(i);
    };
    std::vector<std::jthread> pool;
    pool.reserve(static_cast<std::size_t>(threads - 1));
    for (int t = 1; t < threads; ++t)
        pool.emplace_back(worker);
    worker();
}

struct LayerSample {
    double a = 0.0;
    glm::dvec3 c{0.0};
};

/// Everything a render needs, prepared once per call.
class ReferenceRenderer {
  public:
    ReferenceRenderer(const TensorVolume& dti, const ScalarVolume* mri,
                      const protocol::Scene& scene, const protocol::Camera& camera, int threads)
        : dti_(dti), mri_(mri), s_(scene), threads_(threads) {
        width_ = std::max(scene.viewport.width, 0);
        height_ = std::max(scene.viewport.height, 0);
        if (width_ > 0 && height_ > 0)
            cam_ = make_camera(camera, width_, height_);
        tensor_valid_ = dti.grid.voxel_count() > 0 &&
                        dti.components.size() == dti.grid.voxel_count() * 6 &&
                        min_spacing(dti.grid) > 0.0;
        dti_active_ = scene.dti.enabled && tensor_valid_;
        mri_active_ = scene.mri.enabled && mri != nullptr && mri->grid.voxel_count() > 0 &&
                      mri->values.size() == mri->grid.voxel_count() && min_spacing(mri->grid) > 0.0;
        if (tensor_valid_)
            dti_w2t_ = dti.grid.world_to_texture();
        if (mri_active_)
            mri_w2t_ = mri->grid.world_to_texture();

        // The step follows the tensor grid when the DTI layer is active, else the MRI grid.
        double smallest = std::numeric_limits<double>::infinity();
        if (dti_active_)
            smallest = min_spacing(dti.grid);
        else if (mri_active_)
            smallest = min_spacing(mri->grid);
        const double spv = scene.quality.samples_per_voxel > 0.0f
                               ? static_cast<double>(scene.quality.samples_per_voxel)
                               : 1.0;
        step_ = smallest / spv;
        const double ref = tensor_valid_ ? min_spacing(dti.grid) : smallest;
        exponent_ = ref > 0.0 && std::isfinite(ref) && std::isfinite(step_) ? step_ / ref : 1.0;
        if (!(step_ > 0.0) || !std::isfinite(step_))
            dti_active_ = mri_active_ = false;

        termination_ = static_cast<double>(scene.quality.termination);
        importance_ = scene.compositing == protocol::Compositing::importance;
        importance_strength_ = std::clamp(static_cast<double>(scene.importance_strength), 0.0, 1.0);
        filters_ = prepare_filters(scene.dti);
        for (const protocol::ClipPlane& p : scene.clip_planes) {
            glm::dvec3 n(p.normal);
            const double len = glm::length(n);
            if (len > 0.0 && std::isfinite(len))
                n /= len;
            planes_.emplace_back(n, static_cast<double>(p.offset_mm));
        }
        const auto& bg = scene.background;
        bg_ = glm::dvec4(bg[0], bg[1], bg[2], bg[3]);

        contour_ = scene.lens.enabled && scene.lens.model == protocol::LensModel::contour;
        if (tensor_valid_ && protocol::scene_needs(scene, mri_active_).tensors)
            prepare_zero_mask();
        if (mri_active_)
            prepare_mri();
    }

    Image render(const std::optional<std::array<int, 4>>& region = std::nullopt) const {
        int x0 = 0, y0 = 0, w = width_, h = height_;
        if (region) {
            x0 = std::clamp((*region)[0], 0, width_);
            y0 = std::clamp((*region)[1], 0, height_);
            w = std::clamp((*region)[2], 0, width_ - x0);
            h = std::clamp((*region)[3], 0, height_ - y0);
        }
        Image img;
        img.width = w;
        img.height = h;
        img.rgba.assign(static_cast<std::size_t>(w) * static_cast<std::size_t>(h) * 4, 0);
        parallel_for(h, threads_, [&](int y) {
            for (int x = 0; x < w; ++x) {
                std::uint8_t* px =
                    &img.rgba[(static_cast<std::size_t>(y) * static_cast<std::size_t>(w) +
                               static_cast<std::size_t>(x)) *
                              4];
                shade_pixel(x0 + x, y0 + y, px);
            }
        });
        return img;
    }

  private:
    /// Marks the voxels holding a non-zero finite tensor, when the zero tensor is invisible in
    /// every use (DTI opacity with and without the lens, FA of value_fa = 0): samples whose
    /// eight texels are all unmarked are then skipped without changing the image.
    void prepare_zero_mask() {
        const protocol::Tf1d& tf = s_.dti.transfer;
        const protocol::Lens& lens = s_.lens;
        const bool invisible =
            !dti_active_ ||
            (tf.opacity.eval(0.0) == 0.0 &&
             (!lens.enabled || !lens.dti_transfer || lens.dti_transfer->opacity.eval(0.0) == 0.0));
        if (!invisible)
            return;
        const std::size_t n = dti_.grid.voxel_count();
        nonzero_.assign(n, 0);
        for (std::size_t i = 0; i < n; ++i) {
            const float* c = &dti_.components[i * 6];
            bool finite = true, zero = true;
            for (int k = 0; k < 6; ++k) {
                finite = finite && std::isfinite(c[k]);
                zero = zero && c[k] == 0.0f;
            }
            nonzero_[i] = finite && !zero;
        }
    }

    void prepare_mri() {
        const ScalarVolume& v = *mri_;
        bool any = false;
        double lo = 0.0, hi = 0.0;
        for (float x : v.values) {
            if (!std::isfinite(x))
                continue;
            lo = any ? std::min(lo, static_cast<double>(x)) : x;
            hi = any ? std::max(hi, static_cast<double>(x)) : x;
            any = true;
        }
        mri_lo_ = lo;
        mri_inv_range_ = hi > lo ? 1.0 / (hi - lo) : 1.0;

        need_gradient_ = protocol::scene_needs(s_, true).gradients;
        if (!need_gradient_)
            return;
        // Central differences of the normalised intensity along i, j, k (one-sided at the
        // faces), into world millimetres by A^-T; the vector and its length as four channels.
        const glm::ivec3 d = v.grid.dims;
        const glm::dmat3 to_world = glm::transpose(glm::inverse(glm::dmat3(v.grid.voxel_to_world)));
        gradient_.assign(v.grid.voxel_count() * 4, 0.0);
        parallel_for(d.z, threads_, [&](int k) {
            for (int j = 0; j < d.y; ++j) {
                for (int i = 0; i < d.x; ++i) {
                    auto diff = [&](int axis) -> double {
                        glm::ivec3 a(i, j, k), b(i, j, k);
                        a[axis] = std::max(0, a[axis] - 1);
                        b[axis] = std::min(d[axis] - 1, b[axis] + 1);
                        if (b[axis] == a[axis])
                            return 0.0;
                        return (normalised(v.grid.index(b.x, b.y, b.z)) -
                                normalised(v.grid.index(a.x, a.y, a.z))) /
                               static_cast<double>(b[axis] - a[axis]);
                    };
                    glm::dvec3 g = to_world * glm::dvec3(diff(0), diff(1), diff(2));
                    if (!(std::isfinite(g.x) && std::isfinite(g.y) && std::isfinite(g.z)))
                        g = glm::dvec3(0.0);
                    double* o = &gradient_[v.grid.index(i, j, k) * 4];
                    o[0] = g.x;
                    o[1] = g.y;
                    o[2] = g.z;
                    o[3] = glm::length(g);
                }
            }
        });
    }

    /// The normalised intensity of one voxel (non-finite = the minimum).
    double normalised(std::size_t i) const {
        const float x = mri_->values[i];
        return std::isfinite(x) ? (static_cast<double>(x) - mri_lo_) * mri_inv_range_ : 0.0;
    }

    bool clipped(const glm::dvec3& p) const {
        for (const auto& [n, offset] : planes_) {
            if (glm::dot(n, p) > offset)
                return true;
        }
        return false;
    }

    LayerSample dti_sample(const Tensor6<double>& t, double lens) const {
        const protocol::DtiLayer& layer = s_.dti;
        const protocol::Lens& lz = s_.lens;
        LayerSample out;
        const double w = mixd(layer.weight, lz.dti_weight, lens);
        if (!(w > 0.0))
            return out;
        EigenResult<double> eig;
        bool have_eig = false;
        const double m = measure_of(t, layer.measure, eig, have_eig);
        const double tf_out = layer.transfer.opacity.eval(m);
        const double tf =
            lens > 0.0
                ? mixd(tf_out, lz.dti_transfer ? lz.dti_transfer->opacity.eval(m) : tf_out, lens)
                : tf_out;
        const double a0 = w * tf;
        if (!(a0 > 0.0))
            return out;
        if (layer.fa_clip > 0.0f) {
            const double fa = layer.measure == protocol::Measure::fa ? m : fractional_anisotropy(t);
            if (fa < static_cast<double>(layer.fa_clip))
                return out;
        }
        if (!have_eig)
            eig = eigen_robust(t);
        const glm::dvec3 e1 = eig.valid ? eig.e1 : glm::dvec3(1.0, 0.0, 0.0);
        const double a = std::clamp(safe_finite(a0 * filters_.factor(e1)), 0.0, 1.0);
        if (!(a > 0.0))
            return out;
        out.a = a;
        const double brightness =
            layer.transfer.brightness ? safe_finite(layer.transfer.brightness->eval(m)) : 1.0;
        out.c = glm::abs(e1) * brightness;
        return out;
    }

    /// FA of the interpolated tensor at `tex` of the tensor grid, 0 outside it.
    double fa_at(const glm::dvec3& tex) const {
        if (!tensor_valid_ || !inside_unit_box(tex))
            return 0.0;
        const Corners c = trilinear_corners(dti_.grid, tex);
        return all_zero(c) ? 0.0 : fractional_anisotropy(tensor_at(dti_, c));
    }

    /// Whether all eight texels are zero (or non-finite) tensors: the sample is the zero tensor.
    bool all_zero(const Corners& c) const {
        if (nonzero_.empty())
            return false;
        for (int k = 0; k < 8; ++k) {
            if (nonzero_[c.index[k]])
                return false;
        }
        return true;
    }

    LayerSample mri_sample(const glm::dvec3& tex, const glm::dvec3& dti_tex, const glm::dvec3& view,
                           double lens) const {
        const protocol::MriLayer& layer = s_.mri;
        const protocol::Lens& lz = s_.lens;
        LayerSample out;
        const double w = mixd(layer.weight, lz.mri_weight, lens);
        if (!(w > 0.0))
            return out;
        const Corners c = trilinear_corners(mri_->grid, tex);
        double v = 0.0;
        for (int k = 0; k < 8; ++k)
            v += c.weight[k] * normalised(c.index[k]);
        glm::dvec4 g(0.0);
        bool have_g = false;
        auto gradient = [&] {
            if (!have_g && need_gradient_) {
                for (int k = 0; k < 8; ++k) {
                    const double* o = &gradient_[c.index[k] * 4];
                    g += c.weight[k] * glm::dvec4(o[0], o[1], o[2], o[3]);
                }
            }
            have_g = true;
        };
        double tf = 0.0;
        switch (layer.kind) {
            case protocol::MriTransferKind::value: {
                const double out_tf = layer.transfer.opacity.eval(v);
                tf = lens > 0.0
                         ? mixd(out_tf, lz.mri_transfer ? lz.mri_transfer->opacity.eval(v) : out_tf,
                                lens)
                         : out_tf;
                break;
            }
            case protocol::MriTransferKind::value_fa:
            case protocol::MriTransferKind::value_gradient: {
                if (layer.kind == protocol::MriTransferKind::value_gradient)
                    gradient();
                const double y =
                    layer.kind == protocol::MriTransferKind::value_fa ? fa_at(dti_tex) : g.w;
                const double out_tf = layer.transfer2d.eval(v, y);
                tf = lens > 0.0
                         ? mixd(out_tf, lz.mri_transfer2d ? lz.mri_transfer2d->eval(v, y) : out_tf,
                                lens)
                         : out_tf;
                break;
            }
        }
        double a = std::clamp(safe_finite(w * tf), 0.0, 1.0);
        if (!(a > 0.0))
            return out;
        gradient();
        const glm::dvec3 gv(g);
        const double glen = glm::length(gv);
        const bool has_normal = glen > 1e-5 && std::isfinite(glen);
        const glm::dvec3 n = has_normal ? gv / glen : glm::dvec3(0.0);
        if (contour_ && lens > 0.0 && has_normal) {
            const double edge = std::clamp(1.0 - std::abs(glm::dot(n, view)), 0.0, 1.0);
            a *= mixd(1.0, std::pow(edge, static_cast<double>(lz.contour_exponent)), lens);
            a = std::clamp(safe_finite(a), 0.0, 1.0);
            if (!(a > 0.0))
                return out;
        }
        out.a = a;
        double colour = v;
        const protocol::Shading& sh = layer.shading;
        if (sh.enabled) {
            const double ambient = sh.ambient, diffuse = sh.diffuse;
            if (has_normal) {
                glm::dvec3 light = view;
                if (!sh.headlight) {
                    const glm::dvec3 ld(sh.light_dir);
                    const double len = glm::length(ld);
                    if (len > 0.0 && std::isfinite(len))
                        light = ld / len;
                }
                const glm::dvec3 h_sum = light + view;
                const double h_len = glm::length(h_sum);
                const glm::dvec3 half = h_len > 1e-12 ? h_sum / h_len : glm::dvec3(0.0);
                const double nl = std::min(std::abs(glm::dot(n, light)), 1.0);
                const double nh = std::min(std::abs(glm::dot(n, half)), 1.0);
                colour = v * (ambient + diffuse * nl) +
                         static_cast<double>(sh.specular) *
                             std::pow(nh, static_cast<double>(sh.shininess));
            } else {
                colour = v * (ambient + diffuse);
            }
        }
        out.c = glm::dvec3(safe_finite(colour));
        return out;
    }

    double corrected(double a) const {
        if (!(a > 0.0))
            return 0.0;
        if (a >= 1.0)
            return 1.0;
        return 1.0 - std::pow(1.0 - a, exponent_);
    }

    void shade_pixel(int x, int y, std::uint8_t* px) const {
        glm::dvec3 colour(0.0);
        double alpha = 0.0;
        march(x, y, colour, alpha);
        colour += (1.0 - alpha) * bg_.w * glm::dvec3(bg_);
        alpha += (1.0 - alpha) * bg_.w;
        const glm::dvec4 out(alpha > 0.0 ? colour / alpha : glm::dvec3(0.0), alpha);
        for (int c = 0; c < 4; ++c) {
            const double v = std::isfinite(out[c]) ? std::clamp(out[c], 0.0, 1.0) : 0.0;
            px[c] = static_cast<std::uint8_t>(std::lround(v * 255.0));
        }
    }

    /// The premultiplied colour and opacity of the volume along pixel (x, y)'s ray.
    void march(int x, int y, glm::dvec3& colour, double& alpha) const {
        if (!dti_active_ && !mri_active_)
            return;
        const Ray ray = pixel_ray(cam_, x, y);
        if (!(std::isfinite(ray.direction.x) && std::isfinite(ray.direction.y) &&
              std::isfinite(ray.direction.z)))
            return;
        // Both grids' texture coordinates are affine in the world ray parameter t.
        Ray dti_ray{}, mri_ray{};
        if (tensor_valid_) {
            dti_ray = {glm::dvec3(dti_w2t_ * glm::dvec4(ray.origin, 1.0)),
                       glm::dvec3(dti_w2t_ * glm::dvec4(ray.direction, 0.0))};
        }
        if (mri_active_) {
            mri_ray = {glm::dvec3(mri_w2t_ * glm::dvec4(ray.origin, 1.0)),
                       glm::dvec3(mri_w2t_ * glm::dvec4(ray.direction, 0.0))};
        }
        bool hit = false;
        double t0 = 0.0, t1 = 0.0;
        auto unite = [&](const Ray& r) {
            double a = 0.0, b = 0.0;
            if (!intersect_box(r, glm::dvec3(0.0), glm::dvec3(1.0), a, b))
                return;
            t0 = hit ? std::min(t0, a) : a;
            t1 = hit ? std::max(t1, b) : b;
            hit = true;
        };
        if (dti_active_)
            unite(dti_ray);
        if (mri_active_)
            unite(mri_ray);
        if (!hit)
            return;

        const double lens = lens_weight(s_.lens, x + 0.5, y + 0.5, width_, height_);
        const double j = s_.quality.jitter ? jitter_offset(x, y) : 0.5;
        const double span = (t1 - t0) / step_;
        if (!(span >= 0.0 && span < 1e9))
            return;
        const long long n = static_cast<long long>(std::floor(span + 0.5));
        const glm::dvec3 view = -ray.direction;

        // single_pass uses (colour, alpha); importance marches the layers separately.
        glm::dvec3 cd(0.0), cm(0.0);
        double ad = 0.0, am = 0.0;
        bool dti_live = dti_active_, mri_live = mri_active_;
        for (long long i = 0; i < n; ++i) {
            const double t = t0 + (static_cast<double>(i) + j) * step_;
            const glm::dvec3 p = ray.origin + ray.direction * t;
            if (!planes_.empty() && clipped(p))
                continue;
            const glm::dvec3 dtex = dti_ray.origin + dti_ray.direction * t;
            LayerSample sd, sm;
            if (dti_live && inside_unit_box(dtex)) {
                const Corners c = trilinear_corners(dti_.grid, dtex);
                if (!all_zero(c))
                    sd = dti_sample(tensor_at(dti_, c), lens);
            }
            if (mri_live) {
                const glm::dvec3 mtex = mri_ray.origin + mri_ray.direction * t;
                if (inside_unit_box(mtex))
                    sm = mri_sample(mtex, dtex, view, lens);
            }
            const double a_d = corrected(sd.a), a_m = corrected(sm.a);
            if (!importance_) {
                const double sa = 1.0 - (1.0 - a_d) * (1.0 - a_m);
                if (!(sa > 0.0))
                    continue;
                const glm::dvec3 sc = sa * (a_d * sd.c + a_m * sm.c) / (a_d + a_m);
                colour += (1.0 - alpha) * sc;
                alpha += (1.0 - alpha) * sa;
                if (alpha >= termination_)
                    break;
            } else {
                if (dti_live && a_d > 0.0) {
                    cd += (1.0 - ad) * a_d * sd.c;
                    ad += (1.0 - ad) * a_d;
                    dti_live = ad < termination_;
                }
                if (mri_live && a_m > 0.0) {
                    cm += (1.0 - am) * a_m * sm.c;
                    am += (1.0 - am) * a_m;
                    mri_live = am < termination_;
                }
                if (!dti_live && !mri_live)
                    break;
            }
        }
        if (importance_) {
            const double k = 1.0 - importance_strength_ * ad;
            colour = k * cm + (1.0 - k * am) * cd;
            alpha = k * am + (1.0 - k * am) * ad;
        }
    }

    const TensorVolume& dti_;
    const ScalarVolume* mri_;
    const protocol::Scene& s_;
    int threads_;
    int width_ = 0, height_ = 0;
    CameraModel cam_;
    bool tensor_valid_ = false, dti_active_ = false, mri_active_ = false;
    glm::dmat4 dti_w2t_{1.0}, mri_w2t_{1.0};
    double step_ = 1.0, exponent_ = 1.0, termination_ = 1.0;
    bool importance_ = false;
    double importance_strength_ = 1.0;
    PreparedFilters filters_;
    std::vector<std::pair<glm::dvec3, double>> planes_;
    glm::dvec4 bg_{0.0};
    bool contour_ = false;
    std::vector<std::uint8_t> nonzero_;  // per tensor voxel; empty: no skipping
    double mri_lo_ = 0.0, mri_inv_range_ = 1.0;
    bool need_gradient_ = false;
    std::vector<double> gradient_;  // 4 per MRI voxel: world gradient xyz, its length
};

}  // namespace

Tensor6<double> sample_tensor(const TensorVolume& v, const glm::dvec3& tex) {
    return tensor_at(v, trilinear_corners(v.grid, tex));
}

std::uint32_t pcg_hash(std::uint32_t v) {
    const std::uint32_t s = v * 747796405u + 2891336453u;
    const std::uint32_t w = ((s >> ((s >> 28u) + 4u)) ^ s) * 277803737u;
    return (w >> 22u) ^ w;
}

double jitter_offset(int px, int py) {
    const std::uint32_t h =
        pcg_hash(static_cast<std::uint32_t>(px) + pcg_hash(static_cast<std::uint32_t>(py)));
    return static_cast<double>(h >> 8u) / 16777216.0;
}

double lens_weight(const protocol::Lens& lens, double px_centre_x, double px_centre_y, int width,
                   int height) {
    if (!lens.enabled || width <= 0 || height <= 0)
        return 0.0;
    const double cx = static_cast<double>(lens.centre.x) * width;
    const double cy = static_cast<double>(lens.centre.y) * height;
    const double d = std::hypot(px_centre_x - cx, px_centre_y - cy) / height;
    const double r = lens.radius;
    const double l = 1.0 - smoothstep_edges(r - static_cast<double>(lens.edge), r, d);
    return std::isfinite(l) ? std::clamp(l, 0.0, 1.0) : 0.0;
}

double filter_factor(const protocol::DtiLayer& layer, const glm::dvec3& e1) {
    return prepare_filters(layer).factor(e1);
}

double dti_measure(const Tensor6<double>& t, protocol::Measure measure) {
    if (!all_finite(t))
        return 0.0;
    EigenResult<double> eig;
    bool have_eig = false;
    return measure_of(t, measure, eig, have_eig);
}

Image render_reference(const TensorVolume& dti, const ScalarVolume* mri,
                       const protocol::Scene& scene, const protocol::Camera& camera,
                       const ReferenceOptions& options) {
    const int threads = options.threads > 0
                            ? options.threads
                            : static_cast<int>(std::max(1u, std::thread::hardware_concurrency()));
    return ReferenceRenderer(dti, mri, scene, camera, threads).render(options.region);
}

Image render_reference(const TensorVolume& dti, const protocol::Scene& scene,
                       const protocol::Camera& camera) {
    return render_reference(dti, nullptr, scene, camera);
}

}  // namespace tc
