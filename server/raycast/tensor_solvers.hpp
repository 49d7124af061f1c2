#pragma once
// Eigen-solvers for symmetric 3x3 tensors and the measures derived from them:
//   - eigen_hasan:  the closed form of Hasan et al. 2001, as the rendering paper uses it
//                   (kept for comparison; it breaks near isotropy and at extreme scales);
//   - eigen_robust: a closed form hardened for the renderer (scaled, shifted, clamped,
//                   explicit isotropic and repeated-root handling, best-conditioned
//                   eigenvector with an orthonormal completion);
//   - eigen_jacobi: cyclic Jacobi in double precision, the reference the others are judged by.
// All take Tensor6 (FSL order) and return eigenvalues in descending order with the major
// eigenvector. Non-finite input gives a result with valid == false (the renderer treats it as
// empty space); no finite input gives NaN or Inf out of eigen_robust or eigen_jacobi.

#include <algorithm>
#include <cmath>
#include <limits>
#include <numbers>

#include <glm/geometric.hpp>
#include <glm/vec3.hpp>

#include "raycast/tensor_math.hpp"

namespace tc {

template <class T>
struct EigenResult {
    glm::vec<3, T> values{0};  // descending
    glm::vec<3, T> e1{1, 0, 0};
    bool valid = true;  // false for non-finite input (and for a Hasan failure)
};

template <class T>
bool all_finite(const Tensor6<T>& d) {
    return std::isfinite(d.xx) && std::isfinite(d.xy) && std::isfinite(d.xz) &&
           std::isfinite(d.yy) && std::isfinite(d.yz) && std::isfinite(d.zz);
}

template <class T>
T max_abs_component(const Tensor6<T>& d) {
    return std::max({std::abs(d.xx), std::abs(d.xy), std::abs(d.xz), std::abs(d.yy), std::abs(d.yz),
                     std::abs(d.zz)});
}

namespace detail {

/// A unit vector orthogonal to unit `n`, built from the axis least aligned with it.
template <class T>
glm::vec<3, T> any_orthogonal(const glm::vec<3, T>& n) {
    const glm::vec<3, T> a = glm::abs(n);
    const glm::vec<3, T> axis = a.x <= a.y && a.x <= a.z ? glm::vec<3, T>(1, 0, 0)
                                : a.y <= a.z             ? glm::vec<3, T>(0, 1, 0)
                                                         : glm::vec<3, T>(0, 0, 1);
    return glm::normalize(glm::cross(n, axis));
}

/// The largest cross product of two rows of (A - l I), normalised; false when all vanish
/// relative to p (then l is a repeated root of A).
template <class T>
bool null_vector(const Tensor6<T>& a, T l, T p, glm::vec<3, T>& out) {
    const glm::vec<3, T> r0{a.xx - l, a.xy, a.xz};
    const glm::vec<3, T> r1{a.xy, a.yy - l, a.yz};
    const glm::vec<3, T> r2{a.xz, a.yz, a.zz - l};
    const glm::vec<3, T> c01 = glm::cross(r0, r1), c02 = glm::cross(r0, r2),
                         c12 = glm::cross(r1, r2);
    const T n01 = glm::dot(c01, c01), n02 = glm::dot(c02, c02), n12 = glm::dot(c12, c12);
    glm::vec<3, T> best = c01;
    T bn = n01;
    if (n02 > bn) {
        best = c02;
        bn = n02;
    }
    if (n12 > bn) {
        best = c12;
        bn = n12;
    }
    if (!(bn > T(64) * std::numeric_limits<T>::epsilon() * p * p * p * p))
        return false;
    out = best / std::sqrt(bn);
    return true;
}

}  // namespace detail

/// Hasan, Basser, Parker, Alexander (2001), "Analytical computation of the eigenvalues and
/// eigenvectors in DT-MRI", J. Magn. Reson. 152: eigenvalues from the invariants I1, I2, I3
/// and eigenvectors from the product formula. No safeguards beyond the paper's: at isotropy
/// (v = 0) and for diagonal tensors (the eigenvector products vanish) it fails, reported as
/// valid == false with the raw (possibly NaN) numbers left in place for measurement.
template <class T>
EigenResult<T> eigen_hasan(const Tensor6<T>& d) {
    EigenResult<T> r;
    const T i1 = d.xx + d.yy + d.zz;
    const T i2 =
        d.xx * d.yy + d.xx * d.zz + d.yy * d.zz - (d.xy * d.xy + d.xz * d.xz + d.yz * d.yz);
    const T i3 = d.xx * d.yy * d.zz + T(2) * d.xy * d.xz * d.yz -
                 (d.zz * d.xy * d.xy + d.yy * d.xz * d.xz + d.xx * d.yz * d.yz);
    const T v = (i1 / T(3)) * (i1 / T(3)) - i2 / T(3);
    const T s = (i1 / T(3)) * (i1 / T(3)) * (i1 / T(3)) - i1 * i2 / T(6) + i3 / T(2);
    const T phi = std::acos((s / v) * std::sqrt(T(1) / v)) / T(3);
    const T sv = T(2) * std::sqrt(v);
    const T third_pi = std::numbers::pi_v<T> / T(3);
    r.values = {i1 / T(3) + sv * std::cos(phi), i1 / T(3) - sv * std::cos(third_pi + phi),
                i1 / T(3) - sv * std::cos(third_pi - phi)};
    const T a = d.xx - r.values.x, b = d.yy - r.values.x, c = d.zz - r.values.x;
    glm::vec<3, T> e{(d.xy * d.yz - b * d.xz) * (d.xz * d.yz - c * d.xy),
                     (d.xz * d.yz - c * d.xy) * (d.xz * d.xy - a * d.yz),
                     (d.xy * d.yz - b * d.xz) * (d.xz * d.xy - a * d.yz)};
    const T n = glm::length(e);
    r.e1 = e / n;
    r.valid = std::isfinite(r.values.x) && std::isfinite(r.values.y) && std::isfinite(r.values.z) &&
              std::isfinite(r.e1.x) && std::isfinite(r.e1.y) && std::isfinite(r.e1.z);
    return r;
}

/// The renderer's solver. Steps: reject non-finite input; divide by the largest |component|
/// (so 1e-30 and 1e30 tensors, and denormals, are computed at unit scale); shift by the mean
/// eigenvalue; treat a deviatoric norm below a few ulps as isotropic (e1 = +x); the
/// trigonometric closed form with the acos argument clamped, used only for the root farthest
/// from the other two; its eigenvector from the best-conditioned cross product of rows of
/// (A - l I); the remaining pair from the 2x2 problem on the orthogonal completion of that
/// vector, whose major eigenvector is e1 when the pair holds the largest eigenvalue. When the
/// pair is degenerate (oblate), e1 is a defined unit vector orthogonal to the minor one.
template <class T>
EigenResult<T> eigen_robust(const Tensor6<T>& d) {
    EigenResult<T> r;
    if (!all_finite(d)) {
        r.valid = false;
        return r;
    }
    const T scale = max_abs_component(d);
    if (!(scale > T(0))) {
        return r;  // the zero tensor: values 0, e1 = +x
    }
    // Dividing (rather than multiplying by 1/scale) keeps denormal scales finite.
    const Tensor6<T> a{d.xx / scale, d.xy / scale, d.xz / scale,
                       d.yy / scale, d.yz / scale, d.zz / scale};
    const T m = (a.xx + a.yy + a.zz) / T(3);
    const T bxx = a.xx - m, byy = a.yy - m, bzz = a.zz - m;
    const T off = a.xy * a.xy + a.xz * a.xz + a.yz * a.yz;
    const T p = std::sqrt((bxx * bxx + byy * byy + bzz * bzz + T(2) * off) / T(6));
    constexpr T eps = std::numeric_limits<T>::epsilon();
    if (!(p > T(8) * eps)) {  // isotropic to working precision
        r.values = glm::vec<3, T>(m * scale);
        return r;
    }
    const T cxx = bxx / p, cyy = byy / p, czz = bzz / p;
    const T cxy = a.xy / p, cxz = a.xz / p, cyz = a.yz / p;
    const T det = cxx * (cyy * czz - cyz * cyz) - cxy * (cxy * czz - cyz * cxz) +
                  cxz * (cxy * cyz - cyy * cxz);
    const T q = std::clamp(det / T(2), T(-1), T(1));
    const T phi = std::acos(q) / T(3);
    // Only the root farthest from the other two is well conditioned here (near a repeated
    // root, rounding of q costs sqrt(eps) in acos): l1 when q >= 0, else l3.
    const bool simple_is_major = q >= T(0);
    // x = (l - m) / p solves x^3 - 3x - 2q = 0. For the separated root |x| >= sqrt(3), so
    // f' = 3x^2 - 3 >= 6: one Newton step removes the error of acos/cos (which matters on
    // GPUs, whose transcendental functions are approximations).
    T x = simple_is_major ? T(2) * std::cos(phi)
                          : T(2) * std::cos(phi + T(2) * std::numbers::pi_v<T> / T(3));
    x -= (x * x * x - T(3) * x - det) / (T(3) * x * x - T(3));
    const T ls = m + p * x;
    // Its eigenvector: the best row cross product of (A - ls I), which has rank 2 here.
    glm::vec<3, T> vs(1, 0, 0);
    detail::null_vector(a, ls, p, vs);
    // The other two from the 2x2 problem on the orthogonal complement (u, w) of vs, with the
    // stable symmetric 2x2 formula: accurate to eps even when they coincide.
    const glm::vec<3, T> u = detail::any_orthogonal(vs);
    const glm::vec<3, T> w = glm::cross(vs, u);
    const glm::vec<3, T> au = a.apply(u), aw = a.apply(w);
    const T muu = glm::dot(u, au), mww = glm::dot(w, aw), muw = glm::dot(u, aw);
    const T mean = (muu + mww) / T(2);
    const T half = std::hypot((muu - mww) / T(2), muw);
    const T hi = mean + half, lo = mean - half;
    // Major eigenvector of the pair: angle theta in the (u, w) plane (atan2(0, 0) = 0 gives u,
    // a defined vector, when the pair is degenerate).
    const T theta = std::atan2(T(2) * muw, muu - mww) / T(2);
    const glm::vec<3, T> pair_major = std::cos(theta) * u + std::sin(theta) * w;
    if (simple_is_major) {
        r.values = glm::vec<3, T>(ls, std::min(hi, ls), std::min(lo, ls)) * scale;
        r.e1 = vs;
    } else {
        r.values = glm::vec<3, T>(std::max(hi, ls), std::max(lo, ls), ls) * scale;
        r.e1 = glm::normalize(pair_major);
    }
    return r;
}

/// Only the major eigenvector, as the ray caster needs for colour: cheaper than eigen_robust
/// (no eigenvalue pair, no Newton step, no atan). When q >= 0 the major root is the separated
/// one and its vector comes from row cross products; when q < 0 the same is tried, and if l1 is
/// a repeated root (oblate) the separated minor vector is completed orthogonally. Isotropic,
/// zero and non-finite input give +x. Mirrored by tensor_major_vector in shaders/tensor.glsl.
template <class T>
glm::vec<3, T> major_eigenvector(const Tensor6<T>& d) {
    const glm::vec<3, T> x_axis(1, 0, 0);
    auto spread = [](const Tensor6<T>& a, T& m) {
        m = (a.xx + a.yy + a.zz) / T(3);
        const T bxx = a.xx - m, byy = a.yy - m, bzz = a.zz - m;
        return std::sqrt(
            (bxx * bxx + byy * byy + bzz * bzz + T(2) * (a.xy * a.xy + a.xz * a.xz + a.yz * a.yz)) /
            T(6));
    };
    Tensor6<T> a = d;
    T m = 0;
    T p = spread(a, m);
    if (!(p > T(1e-8) && p < T(1e8))) {  // extreme scale, zero or non-finite: unit scale
        if (!all_finite(d))
            return x_axis;
        const T scale = max_abs_component(d);
        if (!(scale > T(0)))
            return x_axis;
        a = {d.xx / scale, d.xy / scale, d.xz / scale, d.yy / scale, d.yz / scale, d.zz / scale};
        p = spread(a, m);
    }
    if (!(p > T(8) * std::numeric_limits<T>::epsilon() * std::max(std::abs(m), p))) {
        return x_axis;  // isotropic to working precision
    }
    const T cxx = (a.xx - m) / p, cyy = (a.yy - m) / p, czz = (a.zz - m) / p;
    const T cxy = a.xy / p, cxz = a.xz / p, cyz = a.yz / p;
    const T det = cxx * (cyy * czz - cyz * cyz) - cxy * (cxy * czz - cyz * cxz) +
                  cxz * (cxy * cyz - cyy * cxz);
    const T q = std::clamp(det / T(2), T(-1), T(1));
    const T phi = std::acos(q) / T(3);
    glm::vec<3, T> e;
    if (detail::null_vector(a, m + T(2) * p * std::cos(phi), p, e))
        return e;
    // l1 is (numerically) repeated: e1 is orthogonal to the separated minor eigenvector.
    const T l3 = m + T(2) * p * std::cos(phi + T(2) * std::numbers::pi_v<T> / T(3));
    if (detail::null_vector(a, l3, p, e))
        return detail::any_orthogonal(e);
    return x_axis;
}

struct JacobiResult {
    glm::dvec3 values{0.0};                                     // descending
    glm::dvec3 vectors[3] = {{1, 0, 0}, {0, 1, 0}, {0, 0, 1}};  // vectors[i] for values[i]
    bool valid = true;
    int sweeps = 0;
};

/// Cyclic Jacobi rotations in double precision until the off-diagonal part vanishes to
/// working precision (at most 64 sweeps). The reference of the numerics suite.
inline JacobiResult eigen_jacobi(const Tensor6<double>& d) {
    JacobiResult r;
    if (!all_finite(d)) {
        r.valid = false;
        return r;
    }
    const double scale = max_abs_component(d);
    if (!(scale > 0.0))
        return r;
    double a[3][3] = {{d.xx / scale, d.xy / scale, d.xz / scale},
                      {d.xy / scale, d.yy / scale, d.yz / scale},
                      {d.xz / scale, d.yz / scale, d.zz / scale}};
    double v[3][3] = {{1, 0, 0}, {0, 1, 0}, {0, 0, 1}};
    for (; r.sweeps < 64; ++r.sweeps) {
        const double offn = a[0][1] * a[0][1] + a[0][2] * a[0][2] + a[1][2] * a[1][2];
        const double diag = a[0][0] * a[0][0] + a[1][1] * a[1][1] + a[2][2] * a[2][2];
        if (offn <= 1e-34 * (diag + offn) || offn == 0.0)
            break;
        for (int p = 0; p < 2; ++p) {
            for (int q = p + 1; q < 3; ++q) {
                if (a[p][q] == 0.0)
                    continue;
                const double theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
                const double t =
                    (theta >= 0 ? 1.0 : -1.0) / (std::abs(theta) + std::sqrt(theta * theta + 1.0));
                const double c = 1.0 / std::sqrt(t * t + 1.0), s = t * c;
                for (int k = 0; k < 3; ++k) {  // A <- J^T A J
                    const double akp = a[k][p], akq = a[k][q];
                    a[k][p] = c * akp - s * akq;
                    a[k][q] = s * akp + c * akq;
                }
                for (int k = 0; k < 3; ++k) {
                    const double apk = a[p][k], aqk = a[q][k];
                    a[p][k] = c * apk - s * aqk;
                    a[q][k] = s * apk + c * aqk;
                }
                for (int k = 0; k < 3; ++k) {
                    const double vkp = v[k][p], vkq = v[k][q];
                    v[k][p] = c * vkp - s * vkq;
                    v[k][q] = s * vkp + c * vkq;
                }
            }
        }
    }
    int order[3] = {0, 1, 2};
    std::sort(order, order + 3, [&](int i, int j) { return a[i][i] > a[j][j]; });
    for (int i = 0; i < 3; ++i) {
        const int k = order[i];
        r.values[i] = a[k][k] * scale;
        r.vectors[i] = glm::normalize(glm::dvec3(v[0][k], v[1][k], v[2][k]));
    }
    return r;
}

/// Scalar measures of a tensor from its eigenvalues (descending). Negative eigenvalues (noise)
/// are clamped to 0 for FA, RA and Westin's measures, so those stay within their ranges; MD
/// is the plain mean. Conventions:
///   FA = sqrt(3/2) |l - MD| / |l|                                   in [0, 1]
///   RA = |l - MD| / (sqrt(3) MD)   (Basser & Pierpaoli 1996)       in [0, sqrt(2)]
///   cl = (l1 - l2) / tr, cp = 2 (l2 - l3) / tr, cs = 3 l3 / tr
///        (Westin et al. 2002, normalised by the trace; cl + cp + cs = 1)
/// All are 0 (cs = 1 by convention is not used: all 0) for the zero tensor.
template <class T>
struct Anisotropy {
    T fa = 0, ra = 0, cl = 0, cp = 0, cs = 0, md = 0;
};

template <class T>
Anisotropy<T> anisotropy(const glm::vec<3, T>& values) {
    Anisotropy<T> out;
    out.md = (values.x + values.y + values.z) / T(3);
    const glm::vec<3, T> l = glm::max(values, glm::vec<3, T>(0));
    const T scale = std::max({l.x, l.y, l.z});
    if (!(scale > T(0)) || !std::isfinite(scale))
        return out;
    const glm::vec<3, T> n = l / scale;  // unit scale: no overflow or underflow below
    const T mean = (n.x + n.y + n.z) / T(3);
    const glm::vec<3, T> dev = n - glm::vec<3, T>(mean);
    const T devn = glm::length(dev);
    out.fa = std::clamp(std::sqrt(T(1.5)) * devn / glm::length(n), T(0), T(1));
    out.ra = mean > T(0) ? devn / (std::sqrt(T(3)) * mean) : T(0);
    const T tr = n.x + n.y + n.z;
    out.cl = (n.x - n.y) / tr;
    out.cp = T(2) * (n.y - n.z) / tr;
    out.cs = T(3) * n.z / tr;
    return out;
}

/// The cubic smooth step 3x^2 - 2x^3 (GLSL smoothstep(0, 1, x)), x clamped to [0, 1].
template <class T>
T smoothstep_cubic(T x) {
    x = std::clamp(x, T(0), T(1));
    return x * x * (T(3) - T(2) * x);
}

/// The degree-9 smooth step 70x^9 - 315x^8 + 540x^7 - 420x^6 + 126x^5, x clamped to [0, 1]
/// (Horner form; C4-continuous at both ends).
template <class T>
T smoothstep_9(T x) {
    x = std::clamp(x, T(0), T(1));
    const T x5 = x * x * x * x * x;
    return x5 * (T(126) + x * (T(-420) + x * (T(540) + x * (T(-315) + x * T(70)))));
}

enum class SmoothStep { cubic, degree9 };

/// The directional filter weight f(|<e1, v>|) for a unit direction v: 1 when e1 is parallel to
/// v, falling smoothly to 0 at `cutoff_deg` from it. `sharpness` in (0, 1] is the fraction of
/// the cut-off cone over which the transition happens (1: from the axis to the cut-off; small:
/// a hard edge near the cut-off).
template <class T>
T direction_weight(const glm::vec<3, T>& e1, const glm::vec<3, T>& v, T cutoff_deg, T sharpness,
                   SmoothStep kind) {
    const T c = std::clamp(std::abs(glm::dot(e1, v)), T(0), T(1));
    const T cut = std::cos(cutoff_deg * std::numbers::pi_v<T> / T(180));
    const T width = std::max(sharpness, T(1e-6)) * (T(1) - cut);
    const T x = (c - cut) / width;  // 0 at the cut-off, 1 at the end of the transition
    return kind == SmoothStep::cubic ? smoothstep_cubic(x) : smoothstep_9(x);
}

/// Reflection of a direction at the mid-sagittal plane x = 0 (RAS world).
template <class T>
glm::vec<3, T> mirror_sagittal(const glm::vec<3, T>& v) {
    return {-v.x, v.y, v.z};
}

}  // namespace tc
