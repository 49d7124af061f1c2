#include "raycast/occupancy.hpp"

#include <algorithm>
#include <cmath>

#include <glm/mat3x3.hpp>

#include "raycast/tensor_solvers.hpp"

namespace tc {
namespace {

constexpr float kMeasureMargin = 0.01f;  // FA etc. from fp16 tensors, in float

/// Per-voxel (lo, hi, fa_hi) candidates; the block bound is the min of lo and the max of hi
/// over its footprint.
struct VoxelBound {
    float lo, hi, fa_hi;
};

VoxelBound voxel_bound(const float* c, protocol::Measure m) {
    using protocol::Measure;
    bool finite = true;
    for (int k = 0; k < 6; ++k)
        finite = finite && std::isfinite(c[k]);
    if (!finite)
        return {0.0f, 0.0f, 0.0f};  // the zero tensor
    const Tensor6<double> t{c[0], c[1], c[2], c[3], c[4], c[5]};
    const double scale = max_abs_component(t);
    if (!(scale > 0.0))
        return {0.0f, 0.0f, 0.0f};  // zero: every measure is 0
    const Tensor6<double> u{t.xx / scale, t.xy / scale, t.xz / scale,
                            t.yy / scale, t.yz / scale, t.zz / scale};
    const double tr = u.trace();
    const double mean = tr / 3.0;
    const double dev2 = (u.xx - mean) * (u.xx - mean) + (u.yy - mean) * (u.yy - mean) +
                        (u.zz - mean) * (u.zz - mean) +
                        2.0 * (u.xy * u.xy + u.xz * u.xz + u.yz * u.yz);
    const double dev = std::sqrt(dev2);
    const float fa_hi =
        tr > 0.0 ? static_cast<float>(std::min(1.0, std::sqrt(4.5) * dev / tr)) : 1.0f;
    if (m == Measure::fa)
        return {0.0f, fa_hi, fa_hi};
    if (m == Measure::md) {
        const float md = static_cast<float>(t.trace() / 3.0);
        return {md, md, fa_hi};
    }
    const auto e = eigen_robust(u);
    const double l1 = e.values.x, l3 = e.values.z;
    if (!e.valid || l3 < 0.0 || !(tr > 0.0))
        return {-kUnbounded, kUnbounded, fa_hi};  // indefinite: no bound
    switch (m) {
        case Measure::ra:
            return {0.0f, static_cast<float>(std::sqrt(3.0) * dev / tr), fa_hi};
        case Measure::cl:
            return {0.0f, static_cast<float>((l1 - l3) / tr), fa_hi};
        case Measure::cp:
            return {0.0f, static_cast<float>(std::min(1.0, 2.0 * (l1 - l3) / tr)), fa_hi};
        case Measure::cs:
            return {static_cast<float>(3.0 * l3 / tr), 1.0f, fa_hi};
        default:
            return {-kUnbounded, kUnbounded, fa_hi};
    }
}

glm::ivec3 block_count(const glm::ivec3& dims, int block) {
    return (dims + block - 1) / block;
}

/// Reduces per-voxel (lo, hi, a, b) candidates over each block's footprint (the block and one
/// voxel around it): min of channels 0 and 2, max of channels 1 and 3.
template <class Voxel>
BlockBounds reduce(const Grid& grid, int block, Voxel&& voxel) {
    BlockBounds out;
    out.blocks = block_count(grid.dims, block);
    const glm::ivec3 n = grid.dims;
    out.values.assign(static_cast<std::size_t>(out.blocks.x) * out.blocks.y * out.blocks.z * 4,
                      0.0f);
    // Per-voxel candidates first (each voxel is in up to 8 footprints).
    std::vector<glm::vec4> per(grid.voxel_count());
    for (std::size_t i = 0; i < per.size(); ++i)
        per[i] = voxel(i);
    for (int bz = 0; bz < out.blocks.z; ++bz) {
        for (int by = 0; by < out.blocks.y; ++by) {
            for (int bx = 0; bx < out.blocks.x; ++bx) {
                const glm::ivec3 b(bx, by, bz);
                const glm::ivec3 lo = glm::max(b * block - 1, glm::ivec3(0));
                const glm::ivec3 hi = glm::min(b * block + block, n - 1);
                glm::vec4 acc(kUnbounded, -kUnbounded, kUnbounded, -kUnbounded);
                for (int k = lo.z; k <= hi.z; ++k) {
                    for (int j = lo.y; j <= hi.y; ++j) {
                        for (int i = lo.x; i <= hi.x; ++i) {
                            const glm::vec4& v = per[grid.index(i, j, k)];
                            acc.x = std::min(acc.x, v.x);
                            acc.y = std::max(acc.y, v.y);
                            acc.z = std::min(acc.z, v.z);
                            acc.w = std::max(acc.w, v.w);
                        }
                    }
                }
                float* o =
                    &out.values[((static_cast<std::size_t>(bz) * out.blocks.y + by) * out.blocks.x +
                                 bx) *
                                4];
                o[0] = acc.x;
                o[1] = acc.y;
                o[2] = acc.z;
                o[3] = acc.w;
            }
        }
    }
    return out;
}

}  // namespace

BlockBounds dti_block_bounds(const TensorVolume& v, protocol::Measure m, int block) {
    BlockBounds b = reduce(v.grid, block, [&](std::size_t i) {
        const VoxelBound vb = voxel_bound(&v.components[i * 6], m);
        // channel 2 is min-reduced: store -fa_hi there and flip back below
        return glm::vec4(vb.lo, vb.hi, -vb.fa_hi, 0.0f);
    });
    for (std::size_t i = 0; i < b.values.size(); i += 4) {
        float& lo = b.values[i];
        float& hi = b.values[i + 1];
        if (m == protocol::Measure::md) {
            const float margin = kMeasureMargin * std::max(std::abs(lo), std::abs(hi));
            lo -= margin;
            hi += margin;
        } else if (lo > -kUnbounded) {
            lo -= kMeasureMargin;
            hi += kMeasureMargin;
        }
        b.values[i + 2] = -b.values[i + 2] + kMeasureMargin;
        b.values[i + 3] = 0.0f;
    }
    return b;
}

void mri_value_range(const ScalarVolume& v, float& min_value, float& range) {
    float lo = 0.0f, hi = 0.0f;
    bool any = false;
    for (float x : v.values) {
        if (!std::isfinite(x))
            continue;
        lo = any ? std::min(lo, x) : x;
        hi = any ? std::max(hi, x) : x;
        any = true;
    }
    min_value = lo;
    range = hi > lo ? hi - lo : 1.0f;
}

std::vector<float> mri_gradients(const ScalarVolume& v) {
    const glm::ivec3 d = v.grid.dims;
    const std::size_t n = v.grid.voxel_count();
    float lo = 0.0f, range = 1.0f;
    mri_value_range(v, lo, range);
    const glm::dmat3 to_world = glm::transpose(glm::inverse(glm::dmat3(v.grid.voxel_to_world)));
    std::vector<float> out(n * 4, 0.0f);
    auto at = [&](int i, int j, int k) -> double {
        const float x = v.values[v.grid.index(i, j, k)];
        return (std::isfinite(x) ? x : lo) - lo;
    };
    for (int k = 0; k < d.z; ++k) {
        for (int j = 0; j < d.y; ++j) {
            for (int i = 0; i < d.x; ++i) {
                auto diff = [&](int axis) -> double {
                    glm::ivec3 a(i, j, k), b(i, j, k);
                    a[axis] = std::max(0, a[axis] - 1);
                    b[axis] = std::min(d[axis] - 1, b[axis] + 1);
                    if (b[axis] == a[axis])
                        return 0.0;
                    return (at(b.x, b.y, b.z) - at(a.x, a.y, a.z)) /
                           static_cast<double>(b[axis] - a[axis]);
                };
                const glm::dvec3 gw =
                    to_world * glm::dvec3(diff(0), diff(1), diff(2)) / static_cast<double>(range);
                float* o = &out[v.grid.index(i, j, k) * 4];
                for (int c = 0; c < 3; ++c)
                    o[c] = static_cast<float>(gw[c]);
                o[3] = static_cast<float>(glm::length(gw));
            }
        }
    }
    return out;
}

BlockBounds mri_block_bounds(const ScalarVolume& v, int block) {
    float lo = 0.0f, range = 1.0f;
    mri_value_range(v, lo, range);
    const std::vector<float> g = mri_gradients(v);
    BlockBounds b = reduce(v.grid, block, [&](std::size_t i) {
        const float x = std::isfinite(v.values[i]) ? v.values[i] : lo;
        const float nv = (x - lo) / range;
        return glm::vec4(nv, nv, g[i * 4 + 3], g[i * 4 + 3]);
    });
    // Margins: 8-bit quantisation of the intensity, fp16 storage of the gradient length.
    for (std::size_t i = 0; i < b.values.size(); i += 4) {
        b.values[i] -= 2.0f / 255.0f;
        b.values[i + 1] += 2.0f / 255.0f;
        b.values[i + 2] = b.values[i + 2] * 0.99f - 1e-4f;
        b.values[i + 3] = b.values[i + 3] * 1.01f + 1e-4f;
    }
    return b;
}

}  // namespace tc
