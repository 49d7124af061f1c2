#pragma once
// Small pieces the loopback benchmarks (latency_bench, session_bench) share: interpolated
// quantiles, means, number formatting, and the camera orbit's vector maths.

#include <algorithm>
#include <chrono>
#include <cmath>
#include <string>
#include <vector>

#include <fmt/format.h>
#include <nlohmann/json.hpp>

namespace tc::bench {

inline double ms_between(std::chrono::steady_clock::time_point a,
                         std::chrono::steady_clock::time_point b) {
    return std::chrono::duration<double, std::milli>(b - a).count();
}

// ---- statistics ----

/// Linearly interpolated quantile, q in [0, 1]; NaN for no values.
inline double quantile(std::vector<double> v, double q) {
    if (v.empty())
        return NAN;
    std::sort(v.begin(), v.end());
    const double pos = q * static_cast<double>(v.size() - 1);
    const auto i = static_cast<std::size_t>(pos);
    const double f = pos - static_cast<double>(i);
    return i + 1 < v.size() ? v[i] * (1 - f) + v[i + 1] * f : v[i];
}
inline double median(const std::vector<double>& v) {
    return quantile(v, 0.5);
}
inline double mean(const std::vector<double>& v) {
    if (v.empty())
        return NAN;
    double s = 0;
    for (double x : v)
        s += x;
    return s / static_cast<double>(v.size());
}
inline double max_of(const std::vector<double>& v) {
    return v.empty() ? NAN : *std::max_element(v.begin(), v.end());
}
/// A table cell: "-" for NaN.
inline std::string fmt_num(double v, int prec = 1) {
    return std::isnan(v) ? std::string("-") : fmt::format("{:.{}f}", v, prec);
}

// ---- the camera orbit ----

struct Vec3 {
    double x = 0, y = 0, z = 0;
};
inline Vec3 vec3(const nlohmann::json& j) {
    return {j.at(0).get<double>(), j.at(1).get<double>(), j.at(2).get<double>()};
}
inline nlohmann::json to_json(const Vec3& v) {
    return nlohmann::json::array({v.x, v.y, v.z});
}

/// Rotates v about the unit axis k by angle a (Rodrigues).
inline Vec3 rotate(const Vec3& v, Vec3 k, double a) {
    const double n = std::sqrt(k.x * k.x + k.y * k.y + k.z * k.z);
    k = {k.x / n, k.y / n, k.z / n};
    const double c = std::cos(a), s = std::sin(a);
    const double d = k.x * v.x + k.y * v.y + k.z * v.z;
    const Vec3 cr{k.y * v.z - k.z * v.y, k.z * v.x - k.x * v.z, k.x * v.y - k.y * v.x};
    return {v.x * c + cr.x * s + k.x * d * (1 - c), v.y * c + cr.y * s + k.y * d * (1 - c),
            v.z * c + cr.z * s + k.z * d * (1 - c)};
}

}  // namespace tc::bench
