#pragma once
// The scene document: the whole state a client controls. Clients send JSON merge patches
// (RFC 7396) of it; the server keeps the JSON document and a validated, typed copy.

#include <array>
#include <expected>
#include <optional>
#include <string>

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

/// Opacity as a linear ramp over fractional anisotropy: 0 below `low`, `max_opacity` above
/// `high`, linear in between. Opacity is per unit length of one voxel (corrected for step size).
struct FaRamp {
    float low = 0.25f;
    float high = 0.7f;
    float max_opacity = 0.5f;
};

struct Scene {
    Viewport viewport;
    /// Absent: the server frames the loaded dataset (see `default_camera`).
    std::optional<Camera> camera;
    FaRamp fa_ramp;
    /// Ray samples per voxel of the tensor grid (2 = half-voxel steps).
    float samples_per_voxel = 2.0f;
    /// Background RGBA in [0, 1], composited behind the volume.
    std::array<float, 4> background{0.0f, 0.0f, 0.0f, 1.0f};
};

/// Limits enforced by validation (documented in PROTOCOL.md).
inline constexpr int kMaxViewportSide = 4096;
inline constexpr float kMinSamplesPerVoxel = 0.25f;
inline constexpr float kMaxSamplesPerVoxel = 16.0f;

/// A validation failure: `field` is a dotted path into the scene ("camera.eye[2]").
struct FieldError {
    std::string field;
    std::string message;
};

/// The scene with every field at its default, as JSON (camera absent).
nlohmann::json default_scene_json();

/// Validates a complete scene document. Unknown fields are errors (they are usually typos).
std::expected<Scene, FieldError> scene_from_json(const nlohmann::json& doc);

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
