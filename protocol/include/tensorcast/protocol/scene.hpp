#pragma once
// The scene document: the whole state a client controls. Clients send JSON merge patches
// (RFC 7396) of it; the server keeps the JSON document and a validated, typed copy.
//
// The rendering semantics below are the contract between the GPU ray caster
// (shaders/raycast.frag) and the CPU reference renderer (raycast/cpu_raycast.cpp); protocol/
// RENDERING.md spells them out for client authors. In short, per ray sample at world point p:
//
//   DTI layer (tensor grid, where p is inside it): the tensor is interpolated trilinearly as six
//     components (non-finite voxels are the zero tensor). m = the chosen measure of it.
//     a_d = w_d * tf_d(m) * filter_factor, 0 if FA < dti.fa_clip; colour c_d = |e1| *
//     brightness_d(m).
//   MRI layer (MRI grid, where p is inside it): v = the intensity normalised to [0, 1] over the
//     volume's finite range; a_m = w_m * tf_m(v[, FA or |grad v|]) (* lens contour factor);
//     colour c_m = v, shaded by the gradient when mri.shading.enabled.
//   Both opacities are corrected for the step (a' = 1 - (1 - a)^(step / tensor voxel)) and the
//   sample is alpha = 1 - (1 - a_d')(1 - a_m'), premultiplied colour
//   alpha * (a_d' c_d + a_m' c_m) / (a_d' + a_m'); samples are composited front to back.
//   Clip planes remove samples on the side their normal points to; the lens mixes the weights,
//   transfer functions and contour factor between outside and inside per pixel.

#include <array>
#include <expected>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include <glm/vec2.hpp>
#include <glm/vec3.hpp>
#include <nlohmann/json.hpp>

namespace tc::protocol {

struct Viewport {
    int width = 512;
    int height = 512;
};

/// A perspective camera in world millimetres (RAS).
struct Camera {
    glm::vec3 eye{0.0f, 0.0f, 400.0f};
    glm::vec3 target{0.0f, 0.0f, 0.0f};
    glm::vec3 up{0.0f, 1.0f, 0.0f};
    float fov_deg = 35.0f;
};

/// A scalar measure of the (interpolated) tensor. fa, ra: fractional and relative anisotropy;
/// cl, cp, cs: Westin's linear, planar and spherical measures (normalised by the trace); md:
/// mean diffusivity in mm^2/s. All but md are computed with negative eigenvalues clamped to 0.
enum class Measure { fa, ra, cl, cp, cs, md };
std::string_view to_string(Measure m);
std::optional<Measure> parse_measure(std::string_view name);

/// A piecewise-linear function given by control points (x strictly increasing), constant
/// beyond the first and last point. JSON: [[x, y], ...], 1 to kMaxTfPoints points.
struct Curve {
    std::vector<glm::vec2> points;
    /// y at x (the exact piecewise-linear function; the GPU samples a baked table of it).
    double eval(double x) const;
    bool operator==(const Curve&) const = default;
};

/// A 1-D transfer function over one scalar: opacity (per tensor voxel of length, in [0, 1])
/// and an optional colour modulation `brightness` (multiplies the colour, in [0, 2]; absent = 1).
struct Tf1d {
    Curve opacity;
    std::optional<Curve> brightness;
    bool operator==(const Tf1d&) const = default;
};

/// A 2-D transfer function: opacity on a rectilinear grid of control points, bilinear between
/// them and constant beyond the edges. JSON: {"x": [...], "y": [...], "opacity": [[row for
/// y[0]], [row for y[1]], ...]}; x and y strictly increasing, 2 to kMaxTf2dPoints each.
struct Tf2d {
    std::vector<float> x, y;
    std::vector<float> opacity;  // y.size() rows of x.size() values, row-major
    double eval(double u, double v) const;
    bool operator==(const Tf2d&) const = default;
};

enum class SmoothStepKind { cubic, degree9 };

/// A directional filter on the major eigenvector e1: weight f(|<e1, v>|) is 1 along
/// `direction`, falls over the outer `sharpness` fraction of the cone, and is 0 beyond
/// `cutoff_deg`. `mirrored` also takes the direction mirrored at the mid-sagittal plane
/// (x -> -x) and uses the larger weight. `hide` removes what it selects instead of keeping it.
/// Keep filters combine as a union (the largest weight), hide filters multiply (1 - weight);
/// the resulting selection s in [0, 1] scales the DTI opacity by context + (1 - context) * s.
struct DirectionFilter {
    glm::vec3 direction{1.0f, 0.0f, 0.0f};  // world (RAS); normalised on validation
    float cutoff_deg = 30.0f;               // (0, 90]
    float sharpness = 0.5f;                 // (0, 1]
    SmoothStepKind kind = SmoothStepKind::cubic;
    bool hide = false;
    bool mirrored = false;
    bool operator==(const DirectionFilter&) const = default;
};

struct DtiLayer {
    bool enabled = true;
    Measure measure = Measure::fa;
    /// Default: the walking skeleton's FA ramp (0 below 0.25, 0.5 from 0.7 on).
    Tf1d transfer{Curve{{{0.25f, 0.0f}, {0.7f, 0.5f}}}, std::nullopt};
    float weight = 1.0f;  // [0, 1]
    std::vector<DirectionFilter> filters;
    /// The opacity that filtered-out regions keep: 0 = gone, 1 = unchanged.
    float context = 0.0f;
    /// Samples with FA below this are clipped (as fibre tracking does); 0 = off.
    float fa_clip = 0.0f;
    bool operator==(const DtiLayer&) const = default;
};

/// Which scalars the MRI transfer function reads: the normalised intensity alone (`tf1d`),
/// intensity x FA of the tensor field (`tf2d`, y = FA), or intensity x gradient magnitude
/// (`tf2d`, y = |grad v| in normalised intensity per mm).
enum class MriTransferKind { value, value_fa, value_gradient };

/// Blinn-Phong shading of the MRI by its gradient (two-sided). The light comes from the
/// viewer (`headlight`) or from `light_dir` (world, pointing towards the light).
struct Shading {
    bool enabled = false;
    bool headlight = true;
    glm::vec3 light_dir{0.0f, 0.0f, 1.0f};
    float ambient = 0.35f, diffuse = 0.65f, specular = 0.25f, shininess = 24.0f;
    bool operator==(const Shading&) const = default;
};

struct MriLayer {
    bool enabled = false;
    MriTransferKind kind = MriTransferKind::value;
    Tf1d transfer{Curve{{{0.3f, 0.0f}, {0.8f, 0.08f}}}, std::nullopt};  // kind value
    Tf2d transfer2d;  // kinds value_fa and value_gradient
    float weight = 1.0f;
    Shading shading;
    bool operator==(const MriLayer&) const = default;
};

/// single_pass: both layers in one ray march. importance: the DTI selection is rendered first;
/// its accumulated opacity I is the importance mask; the MRI is rendered second, its colour
/// and opacity scaled by (1 - strength * I), and composited over the DTI image.
enum class Compositing { single_pass, importance };

/// Inside the lens the MRI opacity of model `contour` is scaled by (1 - |n . view|)^exponent,
/// leaving only boundaries (n the MRI gradient direction); model `weights` changes only the
/// weights and transfer functions.
enum class LensModel { weights, contour };

/// A circular screen-space magic lens. centre: fraction of the viewport from its top-left
/// corner; radius and edge: fractions of the viewport height. The inside weight L is 1 within
/// radius - edge, 0 beyond radius, a cubic smoothstep between; every per-sample quantity the
/// lens changes is mix(outside, inside, L).
struct Lens {
    bool enabled = false;
    glm::vec2 centre{0.5f, 0.5f};
    float radius = 0.2f;
    float edge = 0.02f;
    LensModel model = LensModel::weights;
    float dti_weight = 1.0f;
    float mri_weight = 0.0f;
    std::optional<Tf1d> dti_transfer;    // absent: the DTI layer's
    std::optional<Tf1d> mri_transfer;    // absent: the MRI layer's (kind value)
    std::optional<Tf2d> mri_transfer2d;  // absent: the MRI layer's (2-D kinds)
    float contour_exponent = 2.0f;
    bool operator==(const Lens&) const = default;
};

/// Removes the half-space dot(normal, p) > offset_mm (world mm; normal normalised).
struct ClipPlane {
    glm::vec3 normal{1.0f, 0.0f, 0.0f};
    float offset_mm = 0.0f;
    bool operator==(const ClipPlane&) const = default;
};

/// The eigen-solver per sample: `robust` (the default, closed form with deflation), `hasan`
/// (the paper's closed form, Hasan et al. 2001), `fast` (interpolates eigenvectors and
/// eigenvalues precomputed per voxel: inaccurate where directions change, labelled so).
enum class Solver { robust, hasan, fast };
enum class Precision { fp32, fp16 };
enum class Preset { interactive, balanced, refined, reference };
std::string_view to_string(Solver s);
std::string_view to_string(Precision p);
std::string_view to_string(Preset p);
std::optional<Preset> parse_preset(std::string_view name);

/// Quality knobs. In JSON, `preset` sets them all and any knob given explicitly overrides it.
struct Quality {
    Preset preset = Preset::balanced;
    float samples_per_voxel = 2.0f;  // ray samples per tensor voxel (2 = half-voxel steps)
    float resolution_scale = 1.0f;   // render at this fraction of the viewport, then upscale
    Solver solver = Solver::robust;
    Precision precision = Precision::fp16;
    float termination = 0.99f;  // early ray termination at this accumulated opacity
    bool jitter = true;         // per-pixel ray offset against wood-grain artefacts
    bool empty_space_skipping = true;
    bool operator==(const Quality&) const = default;
};
/// The knobs of a preset.
Quality preset_quality(Preset p);

struct Scene {
    Viewport viewport;
    /// Absent: the server frames the loaded dataset (see `default_camera`).
    std::optional<Camera> camera;
    DtiLayer dti;
    MriLayer mri;
    Compositing compositing = Compositing::single_pass;
    float importance_strength = 1.0f;  // [0, 1]
    Lens lens;
    std::vector<ClipPlane> clip_planes;
    Quality quality;
    /// Background RGBA in [0, 1], composited behind the volume.
    std::array<float, 4> background{0.0f, 0.0f, 0.0f, 1.0f};
};

/// Limits enforced by validation (documented in PROTOCOL.md).
inline constexpr int kMaxViewportSide = 4096;
inline constexpr float kMinSamplesPerVoxel = 0.25f;
inline constexpr float kMaxSamplesPerVoxel = 16.0f;
inline constexpr float kMinResolutionScale = 0.125f;
inline constexpr std::size_t kMaxFilters = 8;
inline constexpr std::size_t kMaxClipPlanes = 6;
inline constexpr std::size_t kMaxTfPoints = 64;
inline constexpr std::size_t kMaxTf2dPoints = 32;

/// A validation failure: `field` is a dotted path into the scene ("camera.eye[2]").
struct FieldError {
    std::string field;
    std::string message;
};

/// The scene with every field at its default, as JSON (camera absent).
nlohmann::json default_scene_json();

/// Validates a complete scene document. Unknown fields are errors (they are usually typos).
std::expected<Scene, FieldError> scene_from_json(const nlohmann::json& doc);

/// The volumes a scene's frame reads, decided here once for the GPU and CPU renderers, the
/// shader variant and the texture budget: the MRI layer (enabled, and the dataset has an MRI),
/// the tensor field (the DTI layer, or the MRI layer coloured by FA) and the MRI's gradients
/// (its shading, the value-gradient transfer function, the contour lens).
struct SceneNeeds {
    bool mri = false;
    bool tensors = false;
    bool gradients = false;
};
SceneNeeds scene_needs(const Scene& scene, bool has_mri);

nlohmann::json scene_to_json(const Scene& scene);
nlohmann::json camera_to_json(const Camera& camera);

/// Applies a merge patch to `doc` and validates the result. On error `doc` is unchanged.
struct PatchedScene {
    nlohmann::json doc;
    Scene scene;
};
std::expected<PatchedScene, FieldError> apply_scene_patch(const nlohmann::json& doc,
                                                          const nlohmann::json& patch);

}  // namespace tc::protocol
