#pragma once
// Symmetric 3x3 tensors (FSL order), construction helpers, FA from the invariants and the
// direction colour. The eigen-solvers are in raycast/tensor_solvers.hpp; shaders/tensor.glsl
// mirrors both for the GPU.

#include <algorithm>
#include <cmath>
#include <limits>
#include <numbers>

#include <glm/geometric.hpp>
#include <glm/vec3.hpp>

namespace tc {

/// Components in FSL order: xx xy xz yy yz zz.
template <class T>
struct Tensor6 {
    T xx{}, xy{}, xz{}, yy{}, yz{}, zz{};

    T trace() const { return xx + yy + zz; }
    Tensor6 operator+(const Tensor6& o) const {
        return {xx + o.xx, xy + o.xy, xz + o.xz, yy + o.yy, yz + o.yz, zz + o.zz};
    }
    Tensor6 operator*(T s) const { return {xx * s, xy * s, xz * s, yy * s, yz * s, zz * s}; }
    glm::vec<3, T> apply(const glm::vec<3, T>& v) const {
        return {xx * v.x + xy * v.y + xz * v.z, xy * v.x + yy * v.y + yz * v.z,
                xz * v.x + yz * v.y + zz * v.z};
    }
};

/// lambda_perp * I + (lambda_par - lambda_perp) * d d^T for a unit direction d.
template <class T>
Tensor6<T> prolate_tensor(const glm::vec<3, T>& d, T lambda_par, T lambda_perp) {
    const T k = lambda_par - lambda_perp;
    return {lambda_perp + k * d.x * d.x, k * d.x * d.y, k * d.x * d.z,
            lambda_perp + k * d.y * d.y, k * d.y * d.z, lambda_perp + k * d.z * d.z};
}

template <class T>
Tensor6<T> isotropic_tensor(T lambda) {
    return {lambda, 0, 0, lambda, 0, lambda};
}

/// Fractional anisotropy from the invariants, sqrt(3/2) |D - tr(D)/3 I|_F / |D|_F, in [0, 1];
/// 0 for the zero tensor and for non-finite input; holds from 1e-30 to 1e30 (when the norm is
/// out of the safe range the tensor is brought to unit scale first). Needs no
/// eigen-decomposition. Mirrored by tensor_fa in shaders/tensor.glsl.
template <class T>
T fractional_anisotropy(const Tensor6<T>& t) {
    auto invariants = [](const Tensor6<T>& d, T& norm) {
        const T m = d.trace() / T(3);
        const T off = d.xy * d.xy + d.xz * d.xz + d.yz * d.yz;
        norm = d.xx * d.xx + d.yy * d.yy + d.zz * d.zz + T(2) * off;
        return (d.xx - m) * (d.xx - m) + (d.yy - m) * (d.yy - m) + (d.zz - m) * (d.zz - m) +
               T(2) * off;
    };
    T norm = 0;
    T dev = invariants(t, norm);
    if (!(norm > T(1e-30) && norm < T(1e30))) {
        const T scale = std::max({std::abs(t.xx), std::abs(t.xy), std::abs(t.xz), std::abs(t.yy),
                                  std::abs(t.yz), std::abs(t.zz)});
        if (!(scale > T(0)) || !(scale <= std::numeric_limits<T>::max())) {
            return T(0);  // zero, NaN or Inf
        }
        dev = invariants(Tensor6<T>{t.xx / scale, t.xy / scale, t.xz / scale, t.yy / scale,
                                    t.yz / scale, t.zz / scale},
                         norm);
        if (!(norm > T(0)))
            return T(0);
    }
    return std::clamp(std::sqrt(T(1.5) * dev / norm), T(0), T(1));
}

/// The clinical colour convention: RGB = |e1|.
template <class T>
glm::vec<3, T> direction_colour(const glm::vec<3, T>& e1) {
    return glm::abs(e1);
}

}  // namespace tc
