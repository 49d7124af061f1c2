#pragma once
// NIfTI-1 and NIfTI-2 (.nii, .nii.gz) through nifticlib: read any of the usual data types
// as float with scl_slope/scl_inter applied, and write float volumes. Errors name the file.

#include <array>
#include <cstdint>
#include <expected>
#include <string>
#include <vector>

#include <glm/mat4x4.hpp>

namespace tc {

struct NiftiVolume {
    std::array<std::int64_t, 4> dims{1, 1, 1, 1};  // x, y, z, volumes
    glm::dvec3 voxel_mm{1.0};
    /// Voxel indices to world mm: the sform when its code is set, else the qform, else the
    /// voxel sizes alone (the NIfTI standard's precedence).
    glm::dmat4 voxel_to_world{1.0};
    int sform_code = 0, qform_code = 0;
    std::vector<float> data;  // x fastest, then y, z, volume

    std::size_t voxels_per_volume() const {
        return static_cast<std::size_t>(dims[0] * dims[1] * dims[2]);
    }
};

std::expected<NiftiVolume, std::string> read_nifti(const std::string& path);

/// Writes `volume` as float32 (gzip when the name ends in .gz). `like` supplies the header
/// geometry (sform, qform, voxel sizes) when given.
std::expected<void, std::string> write_nifti(const std::string& path, const NiftiVolume& volume,
                                             const std::string& like = {});

}  // namespace tc
