#pragma once
// Volume files as they are on disk, before any interpretation as tensors or MRI: NIfTI-1/2
// (nifticlib) and NRRD (Teem). Headers are read and checked first, so nothing is allocated
// from an untrusted size; the data then comes back as float with the file's scaling applied.
// Every error message starts with the file name.

#include <array>
#include <cstdint>
#include <expected>
#include <functional>
#include <optional>
#include <string>
#include <vector>

#include <glm/mat3x3.hpp>
#include <glm/mat4x4.hpp>
#include <glm/vec3.hpp>

namespace tc {

struct ReadLimits {
    /// Largest number of values (voxels x components) a file may hold: 2^30 floats = 4 GiB.
    std::uint64_t max_values = std::uint64_t{1} << 30;
    /// Largest extent of one spatial axis.
    std::int64_t max_axis = 4096;
    /// Where a file may refer to other files (a NRRD detached header's data files): they must
    /// resolve inside this folder. Empty: anywhere.
    std::string root;
};

/// Progress of one long step, 0..1, called from the reading thread.
using ProgressFn = std::function<void(double fraction)>;

struct VolumeHeader {
    std::string path;
    std::string format;    // "NIfTI-1", "NIfTI-2", "ANALYZE 7.5" (a .hdr/.img pair), "NRRD"
    std::string datatype;  // "uint8", "int16", "uint16", "int32", "float32", "float64", ...
    std::array<std::int64_t, 3> dims{1, 1, 1};  // spatial axes x y z (i j k)
    /// Values per voxel: NIfTI dims t*u (4-D series, 5-D vectors), NRRD's non-spatial axis.
    std::int64_t components = 1;
    /// Spatial dimensionality as written (2 for one slice, 3 for a volume).
    int spatial_ndim = 3;
    glm::dvec3 voxel_mm{1.0};
    /// Voxel indices (voxel centres at integers) to RAS world millimetres.
    glm::dmat4 voxel_to_world{1.0};
    std::string transform_source;  // human readable: "sform (scanner)", "qform (aligned)", ...
    int intent_code = 0;           // NIfTI intent (1005: SYMMATRIX), 0 for NRRD
    std::string intent_name;       // NIfTI intent string, or the NRRD kind of the component axis
    std::string description;       // NIfTI descrip (e.g. "MRtrix version: 3.0.4"), NRRD content
    /// NRRD: maps vectors of the component frame (the "measurement frame") to RAS world. For a
    /// multi-component NRRD with a space but no measurement frame, the space's own axes (the
    /// NRRD spec's default). Absent otherwise.
    std::optional<glm::dmat3> measurement_frame;
    double scl_slope = 1.0, scl_inter = 0.0;  // applied to the data (NIfTI; 1 and 0 for NRRD)
    /// The bytes of raw data the header promises (voxels x components x bytes per value).
    std::uint64_t data_bytes = 0;
    /// What the reader had to assume to place the volume (no orientation in the file, a field
    /// the standard says to read one way when it holds another, ...): loadable, but to be told.
    /// Each starts with the file name; the loader passes them on as load warnings.
    std::vector<std::string> warnings;

    std::uint64_t voxels() const {
        return static_cast<std::uint64_t>(dims[0]) * static_cast<std::uint64_t>(dims[1]) *
               static_cast<std::uint64_t>(dims[2]);
    }
};

struct RawVolume {
    VolumeHeader header;
    /// Component-major: data[c * voxels + i], voxel index i with x fastest, then y, then z.
    std::vector<float> data;
};

/// The format from the file name: ".nii", ".nii.gz", ".hdr"/".img" -> NIfTI; ".nrrd", ".nhdr" ->
/// NRRD. Reads and checks the header only.
std::expected<VolumeHeader, std::string> read_volume_header(const std::string& path,
                                                            const ReadLimits& limits = {});

/// Reads header and data. Checks the header first (dimensions, the value cap, the data size
/// against the file size where the file is not compressed), then allocates.
std::expected<RawVolume, std::string> read_volume(const std::string& path,
                                                  const ReadLimits& limits = {},
                                                  const ProgressFn& progress = {});

// Per-format entry points (read_volume_header / read_volume dispatch to these).
std::expected<VolumeHeader, std::string> read_nifti_header(const std::string& path,
                                                           const ReadLimits& limits);
std::expected<RawVolume, std::string> read_nifti_volume(const std::string& path,
                                                        const ReadLimits& limits);
std::expected<VolumeHeader, std::string> read_nrrd_header(const std::string& path,
                                                          const ReadLimits& limits);
std::expected<RawVolume, std::string> read_nrrd_volume(const std::string& path,
                                                       const ReadLimits& limits);

/// Writes float32 NRRD (tests and tools): `components` > 1 puts a component axis first in the
/// file, with kind "3D-masked-symmetric-matrix" when it is 7, else "list". `voxel_to_world` is
/// written as RAS space directions and origin; `measurement_frame` when given.
std::expected<void, std::string> write_nrrd(const std::string& path, const RawVolume& volume);

/// Value statistics for `info` and the catalogue log: finite min/max and the non-finite count.
struct ValueStats {
    double min = 0.0, max = 0.0;
    std::uint64_t non_finite = 0;
    std::uint64_t finite = 0;
};
ValueStats value_stats(const std::vector<float>& data);

}  // namespace tc
