#pragma once
// The CPU reference renderer: protocol/RENDERING.md implemented literally, in double
// precision. It is the truth the GPU ray caster (shaders/raycast.frag) approximates: image
// tests compare the two and the accuracy benchmark measures every quality knob against it.
// It ignores quality.resolution_scale, solver, precision and empty_space_skipping (always full
// size, eigen_robust in double, the volumes' own values, every sample) and honours
// samples_per_voxel, termination and jitter.

#include <array>
#include <cstdint>
#include <optional>

#include <glm/vec3.hpp>

#include "codec/image.hpp"
#include "raycast/camera.hpp"
#include "tensorcast/protocol/scene.hpp"
#include "volume/volume.hpp"

namespace tc {

struct ReferenceOptions {
    int threads = 0;  // worker threads over rows; 0 = std::thread::hardware_concurrency()
    /// Only these pixels {x, y, width, height} (from the top-left corner) of the frame: the image
    /// is the region's size and holds exactly the frame's pixels there.
    std::optional<std::array<int, 4>> region = std::nullopt;
};

/// Renders the DTI layer of `dti` and, when `mri` is given, the MRI layer of `mri` for `scene`
/// seen by `camera`, at scene.viewport size. The image does not depend on options.threads.
Image render_reference(const TensorVolume& dti, const ScalarVolume* mri,
                       const protocol::Scene& scene, const protocol::Camera& camera,
                       const ReferenceOptions& options = {});

/// The same without an MRI (the MRI layer is inactive).
Image render_reference(const TensorVolume& dti, const protocol::Scene& scene,
                       const protocol::Camera& camera);

/// Trilinear interpolation of the six components at normalised texture coordinates, as
/// GL_LINEAR with GL_CLAMP_TO_EDGE does (voxel centres at texel centres). Voxels with any
/// non-finite component count as the zero tensor.
Tensor6<double> sample_tensor(const TensorVolume& volume, const glm::dvec3& tex);

/// The 32-bit PCG hash of RENDERING.md (unsigned 32-bit arithmetic).
std::uint32_t pcg_hash(std::uint32_t v);

/// The jitter j in [0, 1) of the integer pixel (px, py) of the rendered image (py counted from
/// the top row): (pcg(px + pcg(py)) >> 8) / 2^24.
double jitter_offset(int px, int py);

/// The magic lens's inside weight L in [0, 1] for the pixel centre (x, y) (in pixels from the
/// top-left corner) of a width x height image: 1 - smoothstep(radius - edge, radius, d) with
/// d = |q - centre (W, H)| / H (with edge 0: 1 for d < radius, else 0). 0 when the lens is
/// disabled.
double lens_weight(const protocol::Lens& lens, double px_centre_x, double px_centre_y, int width,
                   int height);

/// The directional filter factor F = context + (1 - context) s for the unit major eigenvector
/// e1 (s from the layer's keep and hide filters; exactly 1 without filters).
double filter_factor(const protocol::DtiLayer& layer, const glm::dvec3& e1);

/// The scalar measure m of a tensor: fa from the invariants, ra/cl/cp/cs from the eigenvalues
/// of eigen_robust (negative ones clamped to 0), md = trace / 3. 0 for non-finite input.
double dti_measure(const Tensor6<double>& t, protocol::Measure measure);

}  // namespace tc
