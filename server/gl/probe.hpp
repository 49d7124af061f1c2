#pragma once
// The GPU probe: runs the GLSL tensor functions (shaders/tensor.glsl) over a batch of tensors
// in a compute shader and reads the results back, so tests and benchmarks can judge the GPU
// code against the CPU reference on the real driver.

#include <expected>
#include <string>
#include <vector>

#include "gl/objects.hpp"
#include "raycast/tensor_math.hpp"

namespace tc::gl {

struct ProbeResult {
    glm::vec3 values{0.0f};  // descending
    bool valid = false;
    glm::vec3 e1{0.0f};
    float fa = 0, ra = 0, cl = 0, cp = 0, cs = 0, md = 0;
    /// direction_weight(e1, +z, 30 degrees, sharpness 0.5) with the cubic / degree-9 step.
    float weight_cubic = 0, weight_degree9 = 0;
};

enum class ProbeSolver { robust, hasan };

class EigenProbe {
  public:
    /// Needs a current context (4.3+: compute shaders).
    static std::expected<EigenProbe, std::string> create(ProbeSolver solver = ProbeSolver::robust);
    /// Runs the GLSL solver, measures and filter over `tensors`; `gpu_ms` receives the
    /// dispatch time.
    std::expected<std::vector<ProbeResult>, std::string> run(
        const std::vector<Tensor6<float>>& tensors, double* gpu_ms = nullptr) const;

  private:
    EigenProbe() = default;
    Program program_;
    GLint count_location_ = -1;
};

}  // namespace tc::gl
