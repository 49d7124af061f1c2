#pragma once
// The CPU reference renderer: the same ray casting as shaders/raycast.frag, in double
// precision, for image tests (and as a GL-free backend for protocol tests).

#include "core/camera.hpp"
#include "core/image.hpp"
#include "core/volume.hpp"
#include "tensorcast/protocol/scene.hpp"

namespace tc {

/// Early ray termination threshold of the accumulated opacity (same as the shader's).
inline constexpr double kEarlyTermination = 0.99;

/// Trilinear interpolation of the six components at normalised texture coordinates, as
/// GL_LINEAR with GL_CLAMP_TO_EDGE does.
Tensor6<double> sample_tensor(const TensorVolume& volume, const glm::dvec3& tex);

/// Renders `volume` for `scene` (viewport, FA ramp, step, background) seen by `camera`.
Image render_reference(const TensorVolume& volume, const protocol::Scene& scene,
                       const protocol::Camera& camera);

/// Opacity of one sample before step correction.
double fa_ramp_opacity(double fa, const protocol::FaRamp& ramp);

}  // namespace tc
