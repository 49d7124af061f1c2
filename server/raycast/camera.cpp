#include "raycast/camera.hpp"

#include <algorithm>
#include <cmath>
#include <limits>
#include <numbers>

#include <glm/gtc/matrix_transform.hpp>
#include <glm/matrix.hpp>

namespace tc {

CameraModel make_camera(const protocol::Camera& c, int width, int height) {
    CameraModel m;
    m.width = width;
    m.height = height;
    m.eye = glm::dvec3(c.eye);
    m.view = glm::lookAt(glm::dvec3(c.eye), glm::dvec3(c.target), glm::dvec3(c.up));
    const double aspect = static_cast<double>(width) / static_cast<double>(height);
    m.projection = glm::perspective(glm::radians(static_cast<double>(c.fov_deg)), aspect, 1.0, 1e5);
    m.inverse_view_projection = glm::inverse(m.projection * m.view);
    return m;
}

Ray pixel_ray(const CameraModel& cam, double x, double y) {
    const double ndc_x = (x + 0.5) / cam.width * 2.0 - 1.0;
    const double ndc_y = 1.0 - (y + 0.5) / cam.height * 2.0;
    glm::dvec4 far = cam.inverse_view_projection * glm::dvec4(ndc_x, ndc_y, 1.0, 1.0);
    far /= far.w;
    return {cam.eye, glm::normalize(glm::dvec3(far) - cam.eye)};
}

protocol::Camera frame_box(const glm::dvec3& lo, const glm::dvec3& hi, double aspect,
                           const glm::dvec3& view_from, const glm::dvec3& up, double fov_deg) {
    const glm::dvec3 centre = 0.5 * (lo + hi);
    const double radius = 0.5 * glm::length(hi - lo);
    const double half_v = 0.5 * fov_deg * std::numbers::pi / 180.0;
    const double half_h = std::atan(std::tan(half_v) * std::max(aspect, 1e-6));
    const double distance = radius / std::sin(std::min(half_v, half_h)) * 1.02;
    protocol::Camera c;
    c.target = glm::vec3(centre);
    c.eye = glm::vec3(centre + glm::normalize(view_from) * distance);
    c.up = glm::vec3(up);
    c.fov_deg = static_cast<float>(fov_deg);
    return c;
}

bool intersect_box(const Ray& ray, const glm::dvec3& lo, const glm::dvec3& hi, double& t0,
                   double& t1) {
    t0 = 0.0;
    t1 = std::numeric_limits<double>::max();
    for (int a = 0; a < 3; ++a) {
        if (std::abs(ray.direction[a]) < 1e-300) {
            if (ray.origin[a] < lo[a] || ray.origin[a] > hi[a])
                return false;
            continue;
        }
        double ta = (lo[a] - ray.origin[a]) / ray.direction[a];
        double tb = (hi[a] - ray.origin[a]) / ray.direction[a];
        if (ta > tb)
            std::swap(ta, tb);
        t0 = std::max(t0, ta);
        t1 = std::min(t1, tb);
    }
    return t0 < t1;
}

}  // namespace tc
