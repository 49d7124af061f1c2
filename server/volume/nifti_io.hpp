#pragma once
// NIfTI-1 and NIfTI-2 (.nii, .nii.gz, .hdr/.img) through nifticlib. Reading goes through
// read_nifti_header / read_nifti_volume (volume_file.hpp): the header is checked before any data
// is allocated. read_nifti is the 4-D convenience form the `fit` command uses.

#include <array>
#include <cstdint>
#include <expected>
#include <optional>
#include <string>
#include <vector>

#include <glm/mat4x4.hpp>

#include "volume/volume_file.hpp"

namespace tc {

struct NiftiVolume {
    std::array<std::int64_t, 4> dims{1, 1, 1, 1};  // x, y, z, volumes
    glm::dvec3 voxel_mm{1.0};
    /// Voxel indices to world mm: the sform when its code is set, else the qform, else the
    /// voxel sizes alone (the NIfTI standard's precedence).
    glm::dmat4 voxel_to_world{1.0};
    std::vector<float> data;  // x fastest, then y, z, volume

    std::size_t voxels_per_volume() const {
        return static_cast<std::size_t>(dims[0] * dims[1] * dims[2]);
    }
};

std::expected<NiftiVolume, std::string> read_nifti(const std::string& path,
                                                   const ReadLimits& limits = {});

/// Writes `volume` as float32 (gzip when the name ends in .gz). `like` supplies the header
/// geometry (sform, qform, voxel sizes) when given.
std::expected<void, std::string> write_nifti(const std::string& path, const NiftiVolume& volume,
                                             const std::string& like = {});

/// Everything a test or tool needs to write any NIfTI the readers accept (or refuse).
struct NiftiWriteOptions {
    int datatype = 16;       // DT_FLOAT32; also 2 (uint8), 4 (int16), 512 (uint16), 8 (int32),
                             // 64 (float64), 256 (int8), 768 (uint32)
    double scl_slope = 0.0;  // stored = (value - scl_inter) / scl_slope when slope != 0
    double scl_inter = 0.0;
    int intent_code = 0;                  // 1005: SYMMATRIX (components on the 5th axis)
    bool components_on_5th_axis = false;  // else on the 4th (a series)
    int sform_code = 1;                   // the sform gets header.voxel_to_world
    int qform_code = 1;                   // the qform too, unless qform_to_world is set
    std::optional<glm::dmat4> qform_to_world;
    bool nifti2 = false;
    bool analyze = false;  // an ANALYZE 7.5 pair (no magic, no sform or qform); needs .hdr/.img
    std::string description;
};
std::expected<void, std::string> write_nifti_volume(const std::string& path,
                                                    const RawVolume& volume,
                                                    const NiftiWriteOptions& options = {});

}  // namespace tc
