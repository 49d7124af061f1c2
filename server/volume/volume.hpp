#pragma once
// Volumes on regular grids placed in one RAS world (millimetres) by a voxel-to-world affine.

#include <cstddef>
#include <vector>

#include <glm/mat4x4.hpp>
#include <glm/vec3.hpp>

#include "raycast/tensor_math.hpp"

namespace tc {

struct Grid {
    glm::ivec3 dims{0};
    /// Maps voxel indices (voxel centres at integers) to world millimetres.
    glm::dmat4 voxel_to_world{1.0};

    std::size_t voxel_count() const {
        return static_cast<std::size_t>(dims.x) * static_cast<std::size_t>(dims.y) *
               static_cast<std::size_t>(dims.z);
    }
    std::size_t index(int i, int j, int k) const {
        return (static_cast<std::size_t>(k) * static_cast<std::size_t>(dims.y) +
                static_cast<std::size_t>(j)) *
                   static_cast<std::size_t>(dims.x) +
               static_cast<std::size_t>(i);
    }
    glm::dvec3 world(const glm::dvec3& ijk) const {
        return glm::dvec3(voxel_to_world * glm::dvec4(ijk, 1.0));
    }
    /// Length of one voxel step along each index axis, in mm.
    glm::dvec3 spacing() const;
    /// Axis-aligned world bounds of the voxel cells (centres +- half a voxel).
    void world_bounds(glm::dvec3& lo, glm::dvec3& hi) const;
    /// World -> normalised texture coordinates, [0,1]^3 across the voxel cells.
    glm::dmat4 world_to_texture() const;
};

/// A grid centred on the world origin with isotropic voxels of `spacing_mm`, axes along RAS.
Grid centred_grid(const glm::ivec3& dims, double spacing_mm);

struct TensorVolume {
    Grid grid;
    /// Six floats per voxel in FSL order (xx xy xz yy yz zz), mm^2/s.
    std::vector<float> components;

    Tensor6<float> at(std::size_t voxel) const {
        const float* c = &components[voxel * 6];
        return {c[0], c[1], c[2], c[3], c[4], c[5]};
    }
    void set(std::size_t voxel, const Tensor6<float>& t) {
        float* c = &components[voxel * 6];
        c[0] = t.xx;
        c[1] = t.xy;
        c[2] = t.xz;
        c[3] = t.yy;
        c[4] = t.yz;
        c[5] = t.zz;
    }
};

struct ScalarVolume {
    Grid grid;
    std::vector<float> values;
};

}  // namespace tc
