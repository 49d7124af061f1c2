#pragma once
// From files to the volumes the renderer uses: tensors in every layout in use, rotated into the
// RAS world frame; raw DWI fitted on load; scalar MRI; brain masks. Everything here runs on a
// loader thread and reports progress through a callback; every error names the file.
//
// Tensor layouts (component order in the file):
//   fsl        6 volumes xx xy xz yy yz zz (FSL dtifit), frame: fsl
//   mrtrix     6 volumes D11 D22 D33 D12 D13 D23 (MRtrix3 dwi2tensor), frame: world
//   symmatrix  NIfTI intent SYMMATRIX, 5-D, lower triangle xx yx yy zx zy zz, frame: world
//   nrrd       Teem: 7 components, confidence + xx xy xz yy yz zz (confidence < 0.5: masked),
//              or 6 without it; frame: the file's measurement frame, else world
// Frames (what the tensor's x, y, z axes are):
//   world  RAS world millimetres (scanner space)
//   voxel  the image axes i, j, k (the affine's rotation, its scaling and shear removed)
//   fsl    FSL's bvec frame: the voxel axes with x negated when the affine's determinant is
//          positive (what dtifit writes, and what FSL bvecs are in)

#include <cstdint>
#include <expected>
#include <functional>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include <glm/mat3x3.hpp>

#include "volume/dti_fit.hpp"
#include "volume/volume.hpp"
#include "volume/volume_file.hpp"

namespace tc {

enum class TensorLayout { automatic, fsl, mrtrix, symmatrix, nrrd };
enum class TensorFrame { automatic, world, voxel, fsl, measurement };

std::optional<TensorLayout> parse_tensor_layout(std::string_view name);
std::optional<TensorFrame> parse_tensor_frame(std::string_view name);
std::string_view to_string(TensorLayout layout);
std::string_view to_string(TensorFrame frame);

struct TensorSource {
    std::string tensor;           // a tensor volume, or
    std::string dwi, bval, bvec;  // raw DWI with FSL gradient files, fitted on load
    std::string mask;             // optional brain mask (non-zero inside) on the tensor grid
    TensorLayout layout = TensorLayout::automatic;
    TensorFrame frame = TensorFrame::automatic;
    FitMethod fit_method = FitMethod::wls;
};

/// What the loader decided for a tensor file, and why.
struct TensorInterpretation {
    TensorLayout layout = TensorLayout::automatic;
    TensorFrame frame = TensorFrame::automatic;
    std::string reason;
};

/// Decides the layout and frame of a tensor file from its header and the requested overrides.
/// Fails when the file is not a tensor volume of that layout (wrong number of components), or
/// when the header cannot tell (a plain 6-volume NIfTI is fsl or mrtrix: say which).
std::expected<TensorInterpretation, std::string> interpret_tensor_header(const VolumeHeader& header,
                                                                         TensorLayout layout,
                                                                         TensorFrame frame);

/// The orthogonal matrix taking vectors of `frame` on a grid with this affine to RAS world.
/// `measurement` is used for TensorFrame::measurement.
glm::dmat3 frame_to_world(const glm::dmat4& voxel_to_world, TensorFrame frame,
                          const glm::dmat3& measurement = glm::dmat3(1.0));

/// Nearest orthogonal matrix (polar decomposition) of a non-singular 3x3 matrix.
glm::dmat3 orthogonal_part(const glm::dmat3& m);

/// Progress of a named stage ("read", "fit", ...), fraction 0..1.
using StageProgress = std::function<void(std::string_view stage, double fraction)>;

struct LoadReport {
    std::vector<std::string> notes;       // what was decided (layout, frame, fit)
    std::vector<std::string> warnings;    // suspicious but loadable (the readers' included)
    std::uint64_t non_finite_voxels = 0;  // loaded, counted, made empty space
};

/// Loads tensors (a tensor file or fitted DWI), in mm^2/s-like units as stored, rotated into
/// RAS world, masked by `source.mask`. Non-finite voxels become the zero tensor (counted).
std::expected<TensorVolume, std::string> load_tensor_volume(const TensorSource& source,
                                                            const ReadLimits& limits,
                                                            const StageProgress& progress,
                                                            LoadReport& report);

/// Loads a 3-D scalar volume (MRI); non-finite voxels become 0 (counted).
std::expected<ScalarVolume, std::string> load_scalar_volume(const std::string& path,
                                                            const ReadLimits& limits,
                                                            const StageProgress& progress,
                                                            LoadReport& report);

/// Reads FSL bval/bvec files (each at most 1 MiB) and parses them.
std::expected<GradientTable, std::string> read_fsl_gradients(const std::string& bval_path,
                                                             const std::string& bvec_path);

/// Bytes of memory a load will need at its peak, from the headers alone (for budgets).
std::expected<std::uint64_t, std::string> estimate_tensor_bytes(const TensorSource& source,
                                                                const ReadLimits& limits);
std::expected<std::uint64_t, std::string> estimate_scalar_bytes(const std::string& path,
                                                                const ReadLimits& limits);

}  // namespace tc
