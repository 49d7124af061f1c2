#pragma once
// The GPU ray caster: tensor volumes resident as two float textures (RGBA32F xx xy xz yy, and
// RG32F yz zz), one fragment-shader pass into an offscreen RGBA8 framebuffer, readback.
// The framebuffer holds the image top row first, so readback is a single copy.

#include <expected>
#include <map>
#include <string>

#include "core/camera.hpp"
#include "core/image.hpp"
#include "core/shader_source.hpp"
#include "core/volume.hpp"
#include "gl/objects.hpp"
#include "tensorcast/protocol/scene.hpp"

namespace tc::gl {

struct GpuTensorVolume {
    Grid grid;
    float scale = 1.0f;  // textures hold components / scale (largest finite |component|)
    std::size_t non_finite_voxels = 0;  // zeroed at upload
    Texture a;                          // xx xy xz yy
    Texture b;                          // yz zz
};

struct FrameTimings {
    double render_ms = 0.0;
    double readback_ms = 0.0;
};

class Renderer {
  public:
    /// Needs a current context; builds the ray-casting program.
    static std::expected<Renderer, std::string> create(const ShaderLibrary& library);

    std::expected<GpuTensorVolume, std::string> upload(const TensorVolume& volume) const;

    std::expected<Image, std::string> render(const GpuTensorVolume& volume,
                                             const protocol::Scene& scene,
                                             const protocol::Camera& camera,
                                             FrameTimings* timings = nullptr);

  private:
    Renderer() = default;
    std::expected<void, std::string> ensure_target(int width, int height);

    struct Uniforms {
        GLint inv_view_proj = -1, eye = -1, world_to_tex = -1, viewport = -1, step_mm = -1,
              ref_step_mm = -1, fa_ramp = -1, background = -1, termination = -1;
    };

    Program raycast_;
    Uniforms u_;
    VertexArray empty_vao_;
    Framebuffer fbo_;
    Renderbuffer colour_;
    int target_w_ = 0, target_h_ = 0;
};

}  // namespace tc::gl
