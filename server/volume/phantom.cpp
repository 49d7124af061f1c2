#include "volume/phantom.hpp"

#include <algorithm>
#include <array>
#include <cmath>
#include <numbers>
#include <stdexcept>
#include <thread>

namespace tc {
namespace {

/// 1 inside, 0 outside, a smooth (cubic) edge of width 2*edge centred on `radius`.
double tube_weight(double distance, double radius, double edge) {
    const double t = std::clamp((distance - (radius - edge)) / (2.0 * edge), 0.0, 1.0);
    return 1.0 - t * t * (3.0 - 2.0 * t);
}

/// Weight along a tube's length: 1 inside [lo, hi], smooth falloff of width 2*edge at the ends.
double span_weight(double s, double lo, double hi, double edge) {
    const double half = 0.5 * (hi - lo);
    return tube_weight(std::abs(s - 0.5 * (lo + hi)), half, edge);
}

double ellipsoid_radius(const glm::dvec3& p, const glm::dvec3& semi) {
    return glm::length(p / semi);
}

/// Approximate signed distance (mm) to an ellipsoid surface, along the ray from its centre.
double ellipsoid_distance(const glm::dvec3& p, const glm::dvec3& semi) {
    const double s = ellipsoid_radius(p, semi);
    const double r = glm::length(p);
    if (s <= 0.0) {
        return -std::min({semi.x, semi.y, semi.z});
    }
    return r * (1.0 - 1.0 / s);
}

struct Contribution {
    Bundle bundle;
    double weight;
    glm::dvec3 dir;
};

}  // namespace

PhantomSample sample_phantom(const PhantomGeometry& g, const glm::dvec3& p) {
    PhantomSample out;
    if (ellipsoid_radius(p, g.brain_semi_axes) > 1.0) {
        return out;  // zero tensor, outside
    }
    // Work on the right hemisphere and mirror: exact symmetry by construction of |x|.
    const double ax = std::abs(p.x);
    const double sx = p.x < 0.0 ? -1.0 : 1.0;
    std::array<Contribution, 3> c{};
    int n = 0;

    {  // corpus callosum, a U-shaped arc in x-z below its centre
        const double dx = ax, dz = p.z - g.cc_centre_z;
        const double rho = std::hypot(dx, dz);
        const double theta = std::atan2(dx, -dz);  // 0 = straight below the centre
        const double max_theta = g.cc_max_deg * std::numbers::pi / 180.0;
        // Arc-length coordinate of the point's angle; the falloff happens past the ends.
        const double w = tube_weight(std::abs(rho - g.cc_radius), g.cc_tube, g.edge) *
                         span_weight(theta * g.cc_radius, -max_theta * g.cc_radius,
                                     max_theta * g.cc_radius, g.edge) *
                         span_weight(p.y, -g.cc_half_length, g.cc_half_length, g.edge);
        if (w > 0.0) {
            // Tangent of the arc, pointing to increasing x: (cos theta, 0, sin theta).
            c[n++] = {Bundle::corpus_callosum, w,
                      glm::dvec3(std::cos(theta), 0.0, sx * std::sin(theta))};
        }
    }
    {  // corticospinal tract
        const double d = std::hypot(ax - g.cst_x, p.y - g.cst_y);
        const double w =
            tube_weight(d, g.cst_tube, g.edge) * span_weight(p.z, g.cst_z0, g.cst_z1, g.edge);
        if (w > 0.0) {
            c[n++] = {p.x < 0.0 ? Bundle::cst_left : Bundle::cst_right, w,
                      glm::dvec3(0.0, 0.0, 1.0)};
        }
    }
    {  // cingulum
        const double d = std::hypot(ax - g.cing_x, p.z - g.cing_z);
        const double w = tube_weight(d, g.cing_tube, g.edge) *
                         span_weight(p.y, -g.cing_half, g.cing_half, g.edge);
        if (w > 0.0) {
            c[n++] = {p.x < 0.0 ? Bundle::cingulum_left : Bundle::cingulum_right, w,
                      glm::dvec3(0.0, 1.0, 0.0)};
        }
    }
    std::sort(c.begin(), c.begin() + n,
              [](const Contribution& a, const Contribution& b) { return a.weight > b.weight; });

    const glm::dvec3 vp(ax - g.vent_x, p.y, p.z - g.vent_z);
    const double vent = tube_weight(ellipsoid_distance(vp, g.vent_semi_axes), 0.0, g.edge);

    double total = 0.0;
    Tensor6<double> fibres{};
    for (int i = 0; i < n; ++i) {
        fibres = fibres + prolate_tensor(c[i].dir, g.fibre_par, g.fibre_perp) * c[i].weight;
        total += c[i].weight;
    }
    const double rest = std::max(0.0, 1.0 - total - vent);
    Tensor6<double> d = fibres + isotropic_tensor(g.csf) * vent + isotropic_tensor(g.tissue) * rest;
    const double sum = total + vent + rest;
    if (sum > 1.0) {
        d = d * (1.0 / sum);
    }
    out.tensor = d;

    VoxelTruth& t = out.truth;
    if (n >= 1) {
        t.primary = c[0].bundle;
        t.primary_weight = static_cast<float>(c[0].weight / std::max(1.0, sum));
        t.primary_dir = glm::vec3(c[0].dir);
    }
    if (n >= 2) {
        t.secondary = c[1].bundle;
        t.secondary_weight = static_cast<float>(c[1].weight / std::max(1.0, sum));
        t.secondary_dir = glm::vec3(c[1].dir);
    }
    if (n >= 2 && c[1].weight > 0.25) {
        t.label = TissueLabel::crossing;
    } else if (n >= 1 && c[0].weight >= 0.5) {
        t.label = TissueLabel::bundle;
    } else if (vent >= 0.5) {
        t.label = TissueLabel::ventricle;
    } else {
        t.label = TissueLabel::tissue;
    }
    return out;
}

double sample_phantom_t1(const PhantomGeometry& g, const glm::dvec3& p) {
    const glm::dvec3 mp(std::abs(p.x), p.y, p.z);
    const double d = ellipsoid_distance(mp, g.brain_semi_axes);  // > 0 outside the brain
    if (d > g.scalp_shell)
        return 0.0;
    if (d > g.skull_shell)
        return g.t1_scalp;
    if (d > g.csf_shell)
        return g.t1_skull;
    if (d > 0.0)
        return g.t1_csf;
    const glm::dvec3 vp(mp.x - g.vent_x, mp.y, mp.z - g.vent_z);
    if (ellipsoid_distance(vp, g.vent_semi_axes) < 0.0)
        return g.t1_csf;
    if (d > -g.cortex_thickness)
        return g.t1_grey;
    return g.t1_white;
}

Phantom make_phantom(const PhantomParams& params, const PhantomGeometry& geometry) {
    if (params.dims.x < 2 || params.dims.y < 2 || params.dims.z < 2 || params.spacing_mm <= 0.0 ||
        params.mri_factor < 1 || params.dims.x > 1024 || params.dims.y > 1024 ||
        params.dims.z > 1024) {
        throw std::invalid_argument("phantom: dims must be in [2, 1024] and spacing positive");
    }
    Phantom ph;
    ph.params = params;
    ph.geometry = geometry;
    ph.dti.grid = centred_grid(params.dims, params.spacing_mm);
    ph.dti.components.assign(ph.dti.grid.voxel_count() * 6, 0.0f);
    ph.truth.assign(ph.dti.grid.voxel_count(), VoxelTruth{});

    const glm::ivec3 mdims = params.dims * params.mri_factor;
    const double mspacing = params.spacing_mm / params.mri_factor;
    ph.t1.grid = centred_grid(mdims, mspacing);
    ph.t1.values.assign(ph.t1.grid.voxel_count(), 0.0f);

    // Coordinates as (i - (n-1)/2) * s: exact negation under i -> n-1-i, so symmetry is exact.
    auto coord = [](int i, int n, double s) { return (i - 0.5 * (n - 1)) * s; };
    auto fill_slices = [&](int z0, int z1) {
        for (int k = z0; k < z1; ++k) {
            for (int j = 0; j < params.dims.y; ++j) {
                for (int i = 0; i < params.dims.x; ++i) {
                    const glm::dvec3 p{coord(i, params.dims.x, params.spacing_mm),
                                       coord(j, params.dims.y, params.spacing_mm),
                                       coord(k, params.dims.z, params.spacing_mm)};
                    const PhantomSample s = sample_phantom(geometry, p);
                    const std::size_t v = ph.dti.grid.index(i, j, k);
                    const auto& t = s.tensor;
                    ph.dti.set(v, {static_cast<float>(t.xx), static_cast<float>(t.xy),
                                   static_cast<float>(t.xz), static_cast<float>(t.yy),
                                   static_cast<float>(t.yz), static_cast<float>(t.zz)});
                    ph.truth[v] = s.truth;
                }
            }
            for (int mk = k * params.mri_factor; mk < (k + 1) * params.mri_factor; ++mk) {
                for (int j = 0; j < mdims.y; ++j) {
                    for (int i = 0; i < mdims.x; ++i) {
                        const glm::dvec3 p{coord(i, mdims.x, mspacing), coord(j, mdims.y, mspacing),
                                           coord(mk, mdims.z, mspacing)};
                        ph.t1.values[ph.t1.grid.index(i, j, mk)] =
                            static_cast<float>(sample_phantom_t1(geometry, p));
                    }
                }
            }
        }
    };
    const int workers = static_cast<int>(std::clamp(std::thread::hardware_concurrency(), 1u, 8u));
    {
        std::vector<std::jthread> pool;  // joined at the end of this block, before returning
        const int per = (params.dims.z + workers - 1) / workers;
        for (int w = 0; w < workers; ++w) {
            const int z0 = w * per, z1 = std::min(params.dims.z, z0 + per);
            if (z0 < z1)
                pool.emplace_back(fill_slices, z0, z1);
        }
    }
    return ph;
}

}  // namespace tc
