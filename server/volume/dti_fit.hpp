#pragma once
// Diffusion tensor fitting from raw DWI: S_i = S0 exp(-b_i g_i^T D g_i), fitted log-linearly by
// ordinary least squares, or by weighted least squares with weights from the OLS prediction
// (the usual WLS of the log-linear model, weights S_hat^2). b0 volumes are those with
// b < b0_threshold (scanners write tiny non-zero b for them). Signal <= 0 is clamped to a small
// positive floor before the logarithm, so zero voxels never give NaN; voxels with no usable
// signal get the zero tensor.

#include <array>
#include <cstddef>
#include <expected>
#include <functional>
#include <string>
#include <vector>

#include <glm/vec3.hpp>

#include "raycast/tensor_math.hpp"

namespace tc {

struct GradientTable {
    std::vector<double> bvals;      // s/mm^2
    std::vector<glm::dvec3> bvecs;  // unit vectors (or zero for b0)
};

/// Parses FSL bval (one row of N numbers) and bvec (three rows of N numbers) texts.
std::expected<GradientTable, std::string> parse_fsl_gradients(const std::string& bval_text,
                                                              const std::string& bvec_text);

enum class FitMethod { ols, wls };

struct FitOptions {
    FitMethod method = FitMethod::wls;
    double b0_threshold = 50.0;  // s/mm^2
    int threads = 0;             // 0: hardware concurrency
    /// Called with the fraction done (0..1) from one thread at a time, at most ~100 times.
    std::function<void(double)> progress;
};

/// The fitting problem for one gradient table, prepared once (design matrix and its OLS
/// pseudo-inverse), then applied to any number of voxels.
class TensorFitter {
  public:
    /// Diffusion-weighted directions must have unit length within this.
    static constexpr double kUnitTolerance = 0.02;

    static std::expected<TensorFitter, std::string> create(const GradientTable& table,
                                                           const FitOptions& options);

    /// Fits one voxel's signal (one value per volume). Returns the tensor in the frame of the
    /// gradient vectors, in the inverse units of b (mm^2/s for s/mm^2).
    Tensor6<double> fit(const float* signal, std::size_t stride = 1) const;

    /// Fits every voxel of a volume stored volume-major (signal[v * voxels + i]); `mask` may be
    /// empty (all voxels) or hold one byte per voxel (0: skip, zero tensor).
    std::vector<Tensor6<float>> fit_volume(const std::vector<float>& signal, std::size_t voxels,
                                           const std::vector<unsigned char>& mask) const;

    std::size_t volumes() const { return bvals_.size(); }
    std::size_t b0_count() const { return b0_count_; }

  private:
    TensorFitter() = default;
    FitOptions options_;
    std::vector<double> bvals_;
    std::vector<std::array<double, 7>> rows_;  // [1, -b gx^2, -b gy^2, -b gz^2, -2b gxgy, ...]
    std::vector<std::array<double, 7>> pinv_;  // 7 x N, stored as N columns of 7
    std::size_t b0_count_ = 0;
};

}  // namespace tc
