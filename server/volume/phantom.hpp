#pragma once
// A deterministic, brain-like synthetic dataset generated in code: the default dataset of the
// server and the ground truth of many tests.
//
// World frame: RAS millimetres (+x right, +y anterior, +z superior), origin at the centre of
// the brain; the mid-sagittal plane is x = 0 and the phantom is mirror-symmetric across it.
//
// Tensor field (mm^2/s): a brain ellipsoid of isotropic tissue (zero outside) holding
//   - the corpus callosum: a left-right U-shaped arc in the coronal plane, extruded along y
//     (red where it runs left-right),
//   - a corticospinal tract on each side: vertical tubes (blue),
//   - a cingulum on each side: anterior-posterior tubes above the callosum (green),
//   - a crossing of the callosal arc with each corticospinal tract (about 60 degrees),
//   - two isotropic, fluid-filled lateral ventricles (3e-3 mm^2/s).
// The scalar T1-like MRI covers the same head on a grid `mri_factor` times finer: scalp, skull,
// CSF, a cortical grey-matter shell (the cortex boundary), white matter, dark ventricles.

#include <cstdint>
#include <vector>

#include <glm/vec3.hpp>

#include "volume/volume.hpp"

namespace tc {

struct PhantomParams {
    glm::ivec3 dims{80, 96, 72};  // tensor grid
    double spacing_mm = 2.0;      // tensor voxel size
    int mri_factor = 2;           // the MRI grid is this many times finer
};

/// Analytic geometry of the phantom (mm). Shared with tests that need to know where things are.
struct PhantomGeometry {
    glm::dvec3 brain_semi_axes{66.0, 84.0, 58.0};
    // Corpus callosum: arc of radius cc_radius around (0, y, cc_centre_z), |theta| <= cc_max_deg
    // from straight down, tube radius cc_tube, extruded over |y| <= cc_half_length.
    double cc_centre_z = 44.0;
    double cc_radius = 44.0;
    double cc_max_deg = 40.0;
    double cc_tube = 4.5;
    double cc_half_length = 30.0;
    // Corticospinal tracts: vertical tubes at x = +-cst_x, y = cst_y, z in [cst_z0, cst_z1].
    double cst_x = 22.0;
    double cst_y = -12.0;
    double cst_z0 = -50.0;
    double cst_z1 = 45.0;
    double cst_tube = 4.5;
    // Cingula: anterior-posterior tubes at x = +-cing_x, z = cing_z, y in [-cing_half, cing_half].
    double cing_x = 10.0;
    double cing_z = 14.0;
    double cing_half = 40.0;
    double cing_tube = 3.5;
    // Lateral ventricles: ellipsoids at (+-vent_x, 0, vent_z).
    double vent_x = 8.0;
    double vent_z = -12.0;
    glm::dvec3 vent_semi_axes{4.5, 18.0, 5.5};
    // Partial-volume edge width (mm) of every tube and of the ventricles.
    double edge = 1.0;
    // Diffusivities (mm^2/s).
    double fibre_par = 1.7e-3;
    double fibre_perp = 0.3e-3;
    double tissue = 0.8e-3;
    double csf = 3.0e-3;
    // T1-like intensities and shells (mm outside the brain surface).
    double cortex_thickness = 3.0;
    double csf_shell = 2.0;    // [0, csf_shell]
    double skull_shell = 5.0;  // [csf_shell, skull_shell]
    double scalp_shell = 8.0;  // [skull_shell, scalp_shell]
    double t1_white = 0.75, t1_grey = 0.45, t1_csf = 0.10, t1_skull = 0.05, t1_scalp = 0.60;
};

enum class TissueLabel : std::uint8_t { outside, tissue, ventricle, bundle, crossing };
enum class Bundle : std::uint8_t {
    none,
    corpus_callosum,
    cst_left,
    cst_right,
    cingulum_left,
    cingulum_right
};

/// What a voxel centre truly is. `primary` has the larger partial-volume weight.
struct VoxelTruth {
    TissueLabel label = TissueLabel::outside;
    Bundle primary = Bundle::none;
    Bundle secondary = Bundle::none;
    float primary_weight = 0.0f;
    float secondary_weight = 0.0f;
    glm::vec3 primary_dir{0.0f};
    glm::vec3 secondary_dir{0.0f};
};

struct Phantom {
    PhantomParams params;
    PhantomGeometry geometry;
    TensorVolume dti;
    std::vector<VoxelTruth> truth;  // one per tensor voxel
    ScalarVolume t1;
};

/// The analytic field at a world point (used by the generator; exposed for tests).
struct PhantomSample {
    Tensor6<double> tensor;
    VoxelTruth truth;
};
PhantomSample sample_phantom(const PhantomGeometry& g, const glm::dvec3& p);
double sample_phantom_t1(const PhantomGeometry& g, const glm::dvec3& p);

Phantom make_phantom(const PhantomParams& params = {}, const PhantomGeometry& geometry = {});

}  // namespace tc
