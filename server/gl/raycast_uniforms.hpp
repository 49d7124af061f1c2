#pragma once
// The ray-casting program's uniforms (shaders/raycast.frag), named once: each variant's
// locations are looked up when it is linked and kept with it in the program cache, not asked
// of the driver by name for every pass of every frame. A uniform a variant does not use has
// location -1, which glProgramUniform* ignores.

#include <array>
#include <cstddef>

#include "gl/gl.hpp"

namespace tc::gl {

#define TC_RAYCAST_UNIFORMS(X) \
    X(inv_view_proj)           \
    X(eye)                     \
    X(viewport)                \
    X(dti_world_to_tex)        \
    X(dti_blocks_per_tex)      \
    X(mri_world_to_tex)        \
    X(mri_norm)                \
    X(mri_blocks_per_tex)      \
    X(step_mm)                 \
    X(ref_step_mm)             \
    X(background)              \
    X(termination)             \
    X(tensor_scale)            \
    X(weights_out)             \
    X(weights_in)              \
    X(context)                 \
    X(fa_clip)                 \
    X(tf_domain)               \
    X(tf2d_domain)             \
    X(filter_dir)              \
    X(filter_par)              \
    X(clip)                    \
    X(lens)                    \
    X(contour_exponent)        \
    X(material)                \
    X(light_dir)               \
    X(headlight)               \
    X(importance_strength)

enum class RaycastUniform {
#define TC_X(name) name,
    TC_RAYCAST_UNIFORMS(TC_X)
#undef TC_X
        count
};

class RaycastUniforms {
  public:
    /// Every location is -1 (no program: nothing is set).
    RaycastUniforms() { at_.fill(-1); }
    /// The locations in a linked program (the GLSL names are "u_" and the enumerator's name).
    static RaycastUniforms of(GLuint program) {
        RaycastUniforms u;
        std::size_t i = 0;
#define TC_X(name) u.at_[i++] = glGetUniformLocation(program, "u_" #name);
        TC_RAYCAST_UNIFORMS(TC_X)
#undef TC_X
        return u;
    }
    GLint operator[](RaycastUniform u) const {
        return at_[static_cast<std::size_t>(u)];
    }

  private:
    std::array<GLint, static_cast<std::size_t>(RaycastUniform::count)> at_{};
};

}  // namespace tc::gl
