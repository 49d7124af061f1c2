#pragma once
// Symmetric 3x3 tensor math shared by the phantom, the CPU reference renderer and the tests.
// shaders/tensor.glsl implements the same closed form for the GPU. (The numerics issue adds the
// Hasan form, the Jacobi reference and the extreme-case suite.)

#include <algorithm>
#include <cmath>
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

/// Fractional anisotropy from the invariants: sqrt(3/2) |D - tr(D)/3 I|_F / |D|_F, in [0, 1];
/// 0 for the zero tensor.
template <class T>
T fractional_anisotropy(const Tensor6<T>& d) {
    const T m = d.trace() / T(3);
    const T off = d.xy * d.xy + d.xz * d.xz + d.yz * d.yz;
    const T dev =
        (d.xx - m) * (d.xx - m) + (d.yy - m) * (d.yy - m) + (d.zz - m) * (d.zz - m) + T(2) * off;
    const T norm = d.xx * d.xx + d.yy * d.yy + d.zz * d.zz + T(2) * off;
    if (!(norm > T(0))) {
        return T(0);
    }
    return std::clamp(std::sqrt(T(1.5) * dev / norm), T(0), T(1));
}

template <class T>
struct Eigen3 {
    glm::vec<3, T> values{};  // descending
    glm::vec<3, T> e1{1, 0, 0};
};

/// Closed-form eigenvalues (trigonometric, shifted by trace/3 and scaled) and the major
/// eigenvector from the best-conditioned cross product of rows of (D - l1 I).
/// Isotropic input returns e1 = +x (any direction is an eigenvector).
template <class T>
Eigen3<T> eigen_closed_form(const Tensor6<T>& d) {
    Eigen3<T> r;
    const T m = d.trace() / T(3);
    const T p1 = d.xy * d.xy + d.xz * d.xz + d.yz * d.yz;
    const T axx = d.xx - m, ayy = d.yy - m, azz = d.zz - m;
    const T p2 = axx * axx + ayy * ayy + azz * azz + T(2) * p1;
    const T p = std::sqrt(p2 / T(6));
    const T scale = std::max({std::abs(d.xx), std::abs(d.yy), std::abs(d.zz), std::abs(d.xy),
                              std::abs(d.xz), std::abs(d.yz)});
    if (!(p > scale * T(1e-6))) {  // isotropic (or zero)
        r.values = {m, m, m};
        return r;
    }
    const T ip = T(1) / p;
    const T bxx = axx * ip, byy = ayy * ip, bzz = azz * ip;
    const T bxy = d.xy * ip, bxz = d.xz * ip, byz = d.yz * ip;
    const T det = bxx * (byy * bzz - byz * byz) - bxy * (bxy * bzz - byz * bxz) +
                  bxz * (bxy * byz - byy * bxz);
    const T rr = std::clamp(det / T(2), T(-1), T(1));
    const T phi = std::acos(rr) / T(3);
    const T l1 = m + T(2) * p * std::cos(phi);
    const T l3 = m + T(2) * p * std::cos(phi + T(2) * std::numbers::pi_v<T> / T(3));
    const T l2 = T(3) * m - l1 - l3;
    r.values = {l1, l2, l3};
    const glm::vec<3, T> r0{d.xx - l1, d.xy, d.xz};
    const glm::vec<3, T> r1{d.xy, d.yy - l1, d.yz};
    const glm::vec<3, T> r2{d.xz, d.yz, d.zz - l1};
    const glm::vec<3, T> c01 = glm::cross(r0, r1);
    const glm::vec<3, T> c02 = glm::cross(r0, r2);
    const glm::vec<3, T> c12 = glm::cross(r1, r2);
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
    if (bn > T(0)) {
        r.e1 = best / std::sqrt(bn);
    }
    return r;
}

/// The clinical colour convention: RGB = |e1|.
template <class T>
glm::vec<3, T> direction_colour(const glm::vec<3, T>& e1) {
    return glm::abs(e1);
}

}  // namespace tc
