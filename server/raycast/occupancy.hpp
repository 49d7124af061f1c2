#pragma once
// Conservative per-block bounds for empty-space skipping. The ray caster reads trilinearly
// interpolated values, which are convex combinations of the 8 voxels around a sample; each
// bound below holds for every such combination of the voxels in a block's footprint (the block
// and one voxel around it), so a block whose bounds the transfer function maps to zero opacity
// is transparent at every sample inside it:
//   - fa <= max over voxels of sqrt(9/2) |dev T| / tr T   (|T| >= tr T / sqrt 3, tr > 0),
//   - ra <= max sqrt(3) |dev T| / tr T, cl <= max (l1 - l3) / tr, cp <= 2 max (l1 - l3) / tr,
//     cs >= min 3 l3 / tr (l1 is convex in T, l3 concave; these need T positive semi-definite,
//     so a block with an indefinite voxel is unbounded),
//   - md, the MRI intensity and the gradient-magnitude channel are linear: min and max.
// A small margin covers fp16 storage and single-precision arithmetic on the GPU.

#include <vector>

#include <glm/vec3.hpp>

#include "tensorcast/protocol/scene.hpp"
#include "volume/volume.hpp"

namespace tc {

struct BlockBounds {
    glm::ivec3 blocks{0};
    /// Four floats per block, blocks in x-fastest order. DTI: (measure lo, measure hi, FA upper
    /// bound, 0). MRI: (intensity lo, hi, gradient magnitude lo, hi), intensity normalised to
    /// [0, 1] over the finite range and gradients in normalised intensity per mm.
    std::vector<float> values;
};

inline constexpr float kUnbounded = 1e30f;

BlockBounds dti_block_bounds(const TensorVolume& volume, protocol::Measure measure, int block);
BlockBounds mri_block_bounds(const ScalarVolume& volume, int block);

/// The MRI's normalised intensity gradient per voxel (central differences along i, j, k,
/// one-sided at the faces, mapped to world mm by A^-T, divided by the finite value range) and
/// its length: four floats per voxel. Non-finite voxels count as the minimum.
std::vector<float> mri_gradients(const ScalarVolume& volume);

/// The finite minimum and range (max - min, 1 when constant or empty) of an MRI volume.
void mri_value_range(const ScalarVolume& volume, float& min_value, float& range);

}  // namespace tc
