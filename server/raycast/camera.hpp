#pragma once
// Camera math shared by the GL renderer and the CPU reference renderer, so both cast the same
// rays. Pixel (0, 0) is the top-left pixel of the delivered image.

#include <glm/mat4x4.hpp>
#include <glm/vec3.hpp>

#include "tensorcast/protocol/scene.hpp"

namespace tc {

struct CameraModel {
    glm::dmat4 view{1.0};
    glm::dmat4 projection{1.0};
    glm::dmat4 inverse_view_projection{1.0};
    glm::dvec3 eye{0.0};
    int width = 1;
    int height = 1;
};

CameraModel make_camera(const protocol::Camera& camera, int width, int height);

struct Ray {
    glm::dvec3 origin;
    glm::dvec3 direction;  // unit length
};

/// The ray through the centre of pixel (x, y), y counted from the top.
Ray pixel_ray(const CameraModel& cam, double x, double y);

/// A camera that looks at the centre of the box [lo, hi] from the given direction (pointing
/// from the target to the eye) and fits the whole box's bounding sphere in a viewport of the
/// given aspect ratio (width / height), horizontally and vertically.
protocol::Camera frame_box(const glm::dvec3& lo, const glm::dvec3& hi, double aspect = 1.0,
                           const glm::dvec3& view_from = {0.45, 0.75, 0.5},
                           const glm::dvec3& up = {0.0, 0.0, 1.0}, double fov_deg = 35.0);

/// Slab test: entry/exit distances along `ray` through the box; false when it misses.
bool intersect_box(const Ray& ray, const glm::dvec3& lo, const glm::dvec3& hi, double& t0,
                   double& t1);

}  // namespace tc
