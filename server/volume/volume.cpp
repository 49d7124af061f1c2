#include "volume/volume.hpp"

#include <algorithm>
#include <limits>

#include <glm/gtc/matrix_transform.hpp>
#include <glm/matrix.hpp>

namespace tc {

glm::dvec3 Grid::spacing() const {
    return {glm::length(glm::dvec3(voxel_to_world[0])), glm::length(glm::dvec3(voxel_to_world[1])),
            glm::length(glm::dvec3(voxel_to_world[2]))};
}

void Grid::world_bounds(glm::dvec3& lo, glm::dvec3& hi) const {
    lo = glm::dvec3(std::numeric_limits<double>::max());
    hi = glm::dvec3(std::numeric_limits<double>::lowest());
    for (int c = 0; c < 8; ++c) {
        const glm::dvec3 ijk{(c & 1) ? dims.x - 0.5 : -0.5, (c & 2) ? dims.y - 0.5 : -0.5,
                             (c & 4) ? dims.z - 0.5 : -0.5};
        const glm::dvec3 w = world(ijk);
        lo = glm::min(lo, w);
        hi = glm::max(hi, w);
    }
}

glm::dmat4 Grid::world_to_texture() const {
    // texture = (ijk + 0.5) / dims
    const glm::dvec3 d(dims);
    glm::dmat4 m = glm::scale(glm::dmat4(1.0), 1.0 / d);
    m = glm::translate(m, glm::dvec3(0.5));
    return m * glm::inverse(voxel_to_world);
}

Grid centred_grid(const glm::ivec3& dims, double spacing_mm) {
    Grid g;
    g.dims = dims;
    g.voxel_to_world = glm::dmat4(spacing_mm);
    g.voxel_to_world[3] =
        glm::dvec4(-0.5 * (dims.x - 1) * spacing_mm, -0.5 * (dims.y - 1) * spacing_mm,
                   -0.5 * (dims.z - 1) * spacing_mm, 1.0);
    return g;
}

}  // namespace tc
