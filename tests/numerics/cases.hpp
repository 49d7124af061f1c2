#pragma once
// The extreme-case tensors of the numerics suite, shared by the CPU and GPU tests.

#include <cmath>
#include <random>
#include <string>
#include <vector>

#include <glm/gtc/quaternion.hpp>

#include "raycast/tensor_math.hpp"

namespace tc {

struct Case {
    std::string klass;
    Tensor6<double> tensor;
};

inline Tensor6<double> compose(const glm::dmat3& r, const glm::dvec3& l) {
    const glm::dmat3 d = r * glm::dmat3(l.x, 0, 0, 0, l.y, 0, 0, 0, l.z) * glm::transpose(r);
    return {d[0][0], d[1][0], d[2][0], d[1][1], d[2][1], d[2][2]};
}

inline Tensor6<double> scaled(const Tensor6<double>& t, double s) {
    return t * s;
}

/// Every extreme class of the issue, each under random rotations (and the identity).
inline std::vector<Case> make_cases() {
    std::mt19937 rng(20261212);
    std::normal_distribution<double> n(0.0, 1.0);
    std::vector<glm::dmat3> rotations{glm::dmat3(1.0)};
    for (int i = 0; i < 24; ++i) {
        rotations.push_back(
            glm::mat3_cast(glm::normalize(glm::dquat(n(rng), n(rng), n(rng), n(rng)))));
    }
    const std::vector<std::pair<std::string, glm::dvec3>> spectra{
        {"isotropic", {1.0, 1.0, 1.0}},
        {"prolate", {1.7, 0.3, 0.3}},
        {"oblate", {1.2, 1.2, 0.2}},
        {"general", {1.7, 0.6, 0.2}},
        {"spread 1e-3", {1.0 + 1e-3, 1.0, 1.0 - 1e-3}},
        {"spread 1e-6", {1.0 + 1e-6, 1.0, 1.0 - 1e-6}},
        {"spread 1e-9", {1.0 + 1e-9, 1.0, 1.0 - 1e-9}},
        {"one negative", {1.5, 0.5, -0.2}},
        {"two negative", {0.8, -0.3, -0.9}},
        {"three negative", {-0.1, -0.5, -1.2}},
    };
    std::vector<Case> out;
    for (const auto& [name, l] : spectra) {
        for (const auto& r : rotations) {
            for (double s : {1e-3, 1.0})
                out.push_back({name, compose(r, l * s)});
        }
    }
    out.push_back({"zero", {}});
    for (int i = 0; i < 50; ++i) {
        out.push_back({"diagonal only", {n(rng), 0, 0, n(rng), 0, n(rng)}});
        out.push_back({"off-diagonal only", {0, n(rng), n(rng), 0, n(rng), 0}});
    }
    // Whole-tensor scales; and the same tensor in mm^2/s and m^2/s.
    const Tensor6<double> base = compose(rotations[3], {1.7e-3, 0.5e-3, 0.2e-3});
    for (double e = -30; e <= 30; e += 5) {
        out.push_back({"scale 1e" + std::to_string(static_cast<int>(e)),
                       scaled(base, std::pow(10.0, e) / 1.7e-3)});
    }
    out.push_back({"m^2/s", scaled(base, 1e-6)});
    return out;
}

template <class T>
Tensor6<T> cast_tensor(const Tensor6<double>& d) {
    return {static_cast<T>(d.xx), static_cast<T>(d.xy), static_cast<T>(d.xz),
            static_cast<T>(d.yy), static_cast<T>(d.yz), static_cast<T>(d.zz)};
}

/// The cases' tensors rounded to float: the input of the float and GPU solvers.
inline std::vector<Tensor6<float>> float_inputs(const std::vector<Case>& cases) {
    std::vector<Tensor6<float>> in;
    for (const auto& c : cases)
        in.push_back(cast_tensor<float>(c.tensor));
    return in;
}
}  // namespace tc
