#include "volume/dti_fit.hpp"

#include <algorithm>
#include <atomic>
#include <cmath>
#include <mutex>
#include <sstream>
#include <thread>

#include <fmt/format.h>

namespace tc {
namespace {

using Row = std::array<double, 7>;

std::expected<std::vector<double>, std::string> parse_numbers(const std::string& line) {
    std::vector<double> out;
    std::istringstream in(line);
    std::string tok;
    while (in >> tok) {
        char* end = nullptr;
        const double v = std::strtod(tok.c_str(), &end);
        if (end == tok.c_str() || *end != '\0' || !std::isfinite(v)) {
            return std::unexpected(fmt::format("\"{}\" is not a finite number", tok));
        }
        out.push_back(v);
    }
    return out;
}

std::vector<std::string> nonempty_lines(const std::string& text) {
    std::vector<std::string> lines;
    std::istringstream in(text);
    for (std::string l; std::getline(in, l);) {
        if (l.find_first_not_of(" \t\r") != std::string::npos)
            lines.push_back(l);
    }
    return lines;
}

/// Solves the symmetric positive definite 7x7 system m x = r by Cholesky; false if not SPD.
bool cholesky_solve(std::array<std::array<double, 7>, 7> m, Row r, Row& x) {
    for (int j = 0; j < 7; ++j) {
        double d = m[j][j];
        for (int k = 0; k < j; ++k)
            d -= m[j][k] * m[j][k];
        if (!(d > 0.0))
            return false;
        m[j][j] = std::sqrt(d);
        for (int i = j + 1; i < 7; ++i) {
            double s = m[i][j];
            for (int k = 0; k < j; ++k)
                s -= m[i][k] * m[j][k];
            m[i][j] = s / m[j][j];
        }
    }
    for (int i = 0; i < 7; ++i) {  // L y = r
        double s = r[i];
        for (int k = 0; k < i; ++k)
            s -= m[i][k] * r[k];
        r[i] = s / m[i][i];
    }
    for (int i = 6; i >= 0; --i) {  // L^T x = y
        double s = r[i];
        for (int k = i + 1; k < 7; ++k)
            s -= m[k][i] * x[k];
        x[i] = s / m[i][i];
    }
    return true;
}

Tensor6<double> to_tensor(const Row& x) {
    return {x[1], x[4], x[5], x[2], x[6], x[3]};
}

}  // namespace

std::expected<GradientTable, std::string> parse_fsl_gradients(const std::string& bval_text,
                                                              const std::string& bvec_text) {
    const auto bl = nonempty_lines(bval_text);
    if (bl.size() != 1) {
        return std::unexpected(
            fmt::format("bval: expected one row of numbers, found {} rows", bl.size()));
    }
    auto b = parse_numbers(bl[0]);
    if (!b)
        return std::unexpected("bval: " + b.error());
    const auto vl = nonempty_lines(bvec_text);
    if (vl.size() != 3) {
        return std::unexpected(
            fmt::format("bvec: expected three rows (x, y, z), found {}", vl.size()));
    }
    GradientTable t;
    t.bvals = *b;
    t.bvecs.assign(t.bvals.size(), glm::dvec3(0.0));
    for (int axis = 0; axis < 3; ++axis) {
        auto row = parse_numbers(vl[static_cast<std::size_t>(axis)]);
        if (!row)
            return std::unexpected(fmt::format("bvec row {}: {}", axis + 1, row.error()));
        if (row->size() != t.bvals.size()) {
            return std::unexpected(fmt::format("bvec row {} has {} entries, bval has {}", axis + 1,
                                               row->size(), t.bvals.size()));
        }
        for (std::size_t i = 0; i < row->size(); ++i)
            t.bvecs[i][axis] = (*row)[i];
    }
    for (double v : t.bvals) {
        if (v < 0)
            return std::unexpected(fmt::format("bval: negative b-value {}", v));
    }
    return t;
}

std::expected<TensorFitter, std::string> TensorFitter::create(const GradientTable& table,
                                                              const FitOptions& options) {
    const std::size_t n = table.bvals.size();
    if (n == 0 || table.bvecs.size() != n) {
        return std::unexpected("the gradient table is empty or its bval/bvec counts differ");
    }
    TensorFitter f;
    f.options_ = options;
    f.bvals_ = table.bvals;
    for (std::size_t i = 0; i < n; ++i) {
        const double b = table.bvals[i];
        if (b < options.b0_threshold) {
            ++f.b0_count_;
            f.rows_.push_back({1, 0, 0, 0, 0, 0, 0});
            continue;
        }
        const double len = glm::length(table.bvecs[i]);
        if (!(len > 0.0)) {
            return std::unexpected(
                fmt::format("volume {}: b = {} s/mm^2 but the gradient direction is zero", i, b));
        }
        // Text files round to a few digits; anything further from unit length is an error in
        // the table (or b-value scaling by |g|^2, which this reader does not guess at).
        if (std::abs(len - 1.0) > kUnitTolerance) {
            return std::unexpected(fmt::format(
                "volume {}: b = {} s/mm^2 but the gradient direction ({:.4g}, {:.4g}, {:.4g}) "
                "has length {:.4g}, not 1 (within {})",
                i, b, table.bvecs[i].x, table.bvecs[i].y, table.bvecs[i].z, len, kUnitTolerance));
        }
        const glm::dvec3 g = table.bvecs[i] / len;
        f.rows_.push_back({1, -b * g.x * g.x, -b * g.y * g.y, -b * g.z * g.z, -2 * b * g.x * g.y,
                           -2 * b * g.x * g.z, -2 * b * g.y * g.z});
    }
    if (f.b0_count_ == 0) {
        return std::unexpected(fmt::format("no b0 volume (b < {} s/mm^2)", options.b0_threshold));
    }
    // OLS normal equations: pinv = (A^T A)^-1 A^T, column by column.
    std::array<std::array<double, 7>, 7> ata{};
    for (const Row& r : f.rows_) {
        for (int i = 0; i < 7; ++i) {
            for (int j = 0; j < 7; ++j)
                ata[i][j] += r[i] * r[j];
        }
    }
    f.pinv_.resize(n);
    for (std::size_t k = 0; k < n; ++k) {
        if (!cholesky_solve(ata, f.rows_[k], f.pinv_[k])) {
            return std::unexpected(
                "the gradient directions do not determine a tensor (need at least 6 "
                "non-collinear directions at b >= the b0 threshold)");
        }
    }
    return f;
}

Tensor6<double> TensorFitter::fit(const float* signal, std::size_t stride) const {
    const std::size_t n = rows_.size();
    double peak = 0.0;
    for (std::size_t i = 0; i < n; ++i) {
        const double s = signal[i * stride];
        if (!std::isfinite(s))
            return {};  // a broken voxel: empty
        peak = std::max(peak, s);
    }
    if (!(peak > 0.0))
        return {};                     // no signal (outside the head, or zero-filled)
    const double floor = peak * 1e-6;  // zero and negative samples: log of a small positive
    std::vector<double> y(n);
    for (std::size_t i = 0; i < n; ++i)
        y[i] = std::log(std::max<double>(signal[i * stride], floor));
    Row x{};
    for (std::size_t k = 0; k < n; ++k) {
        for (int i = 0; i < 7; ++i)
            x[i] += pinv_[k][i] * y[k];
    }
    if (options_.method == FitMethod::ols)
        return to_tensor(x);
    // WLS: weights are the squared OLS predictions (normalised to avoid overflow).
    std::vector<double> logw(n);
    double maxlog = -1e300;
    for (std::size_t k = 0; k < n; ++k) {
        double pred = 0.0;
        for (int i = 0; i < 7; ++i)
            pred += rows_[k][i] * x[i];
        logw[k] = 2.0 * pred;
        maxlog = std::max(maxlog, logw[k]);
    }
    std::array<std::array<double, 7>, 7> m{};
    Row r{};
    for (std::size_t k = 0; k < n; ++k) {
        const double w = std::exp(logw[k] - maxlog);
        for (int i = 0; i < 7; ++i) {
            r[i] += w * rows_[k][i] * y[k];
            for (int j = 0; j < 7; ++j)
                m[i][j] += w * rows_[k][i] * rows_[k][j];
        }
    }
    Row xw{};
    if (!cholesky_solve(m, r, xw))
        return to_tensor(x);  // degenerate weights: keep OLS
    return to_tensor(xw);
}

std::vector<Tensor6<float>> TensorFitter::fit_volume(const std::vector<float>& signal,
                                                     std::size_t voxels,
                                                     const std::vector<unsigned char>& mask) const {
    std::vector<Tensor6<float>> out(voxels);
    const std::size_t n = rows_.size();
    if (signal.size() < voxels * n)
        return out;
    const unsigned hw = std::max(1u, std::thread::hardware_concurrency());
    const unsigned threads = options_.threads > 0 ? static_cast<unsigned>(options_.threads) : hw;
    std::atomic<std::size_t> done{0};
    std::mutex progress_mutex;
    auto work = [&](std::size_t begin, std::size_t end, bool reports) {
        std::vector<float> s(n);
        for (std::size_t v = begin; v < end; ++v) {
            if (mask.empty() || mask[v] != 0) {
                for (std::size_t k = 0; k < n; ++k)
                    s[k] = signal[k * voxels + v];
                const Tensor6<double> d = fit(s.data());
                out[v] = {static_cast<float>(d.xx), static_cast<float>(d.xy),
                          static_cast<float>(d.xz), static_cast<float>(d.yy),
                          static_cast<float>(d.yz), static_cast<float>(d.zz)};
            }
            const std::size_t total = ++done;
            if (reports && options_.progress &&
                (total % std::max<std::size_t>(1, voxels / 100)) == 0) {
                std::lock_guard lock(progress_mutex);
                options_.progress(static_cast<double>(done.load()) / static_cast<double>(voxels));
            }
        }
    };
    {
        std::vector<std::jthread> pool;
        const std::size_t per = (voxels + threads - 1) / threads;
        for (unsigned t = 0; t < threads; ++t) {
            const std::size_t b = t * per, e = std::min(voxels, b + per);
            if (b < e)
                pool.emplace_back(work, b, e, t == 0);
        }
    }
    if (options_.progress)
        options_.progress(1.0);
    return out;
}

}  // namespace tc
