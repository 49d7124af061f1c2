#pragma once
// The GPU ray caster: tensor volumes resident as two float textures (RGBA32F xx xy xz yy, and
// RG32F yz zz), one fragment-shader pass into an offscreen RGBA8 framebuffer, readback.
// The framebuffer holds the image top row first, so readback is a single copy.

#include <expected>
#include <map>
#include <optional>
#include <string>
#include <string_view>

#include "core/camera.hpp"
#include "core/image.hpp"
#include "core/shader_source.hpp"
#include "core/volume.hpp"
#include "gl/objects.hpp"
#include "tensorcast/protocol/scene.hpp"

namespace tc::gl {

/// Tensor texture precision (a quality knob): fp32 holds 24 bytes per voxel (RGBA32F + RG32F),
/// fp16 12 bytes (RGBA16F + RG16F). Components are stored divided by the volume's largest
/// |component|, so fp16 keeps a relative precision of 2^-11 of that maximum.
enum class TensorPrecision { fp32, fp16 };
std::optional<TensorPrecision> parse_tensor_precision(std::string_view name);
std::string_view to_string(TensorPrecision p);
inline std::uint64_t tensor_bytes_per_voxel(TensorPrecision p) {
    return p == TensorPrecision::fp32 ? 24 : 12;
}

/// MRI texture format: 8- or 16-bit normalised (the finite value range mapped to 0..1), or
/// 32-bit float. 1, 2 or 4 bytes per voxel.
enum class MriFormat { unorm8, unorm16, float32 };
std::optional<MriFormat> parse_mri_format(std::string_view name);
std::string_view to_string(MriFormat f);
inline std::uint64_t mri_bytes_per_voxel(MriFormat f) {
    return f == MriFormat::unorm8 ? 1 : f == MriFormat::unorm16 ? 2 : 4;
}

struct GpuTensorVolume {
    TensorPrecision precision = TensorPrecision::fp32;
    Grid grid;
    float scale = 1.0f;  // textures hold components / scale (largest finite |component|)
    std::size_t non_finite_voxels = 0;  // zeroed at upload
    Texture a;                          // xx xy xz yy
    Texture b;                          // yz zz
    std::uint64_t bytes() const { return grid.voxel_count() * tensor_bytes_per_voxel(precision); }
};

struct GpuScalarVolume {
    MriFormat format = MriFormat::float32;
    Grid grid;
    /// value = offset + scale * texel (texel in 0..1 for the normalised formats).
    float offset = 0.0f, scale = 1.0f;
    float range = 1.0f;  // max - min of the finite values (1 when constant)
    Texture values;
    /// World-space gradient (per mm) of the values divided by their finite range (so it fits
    /// half floats whatever the intensities), and its length; RGBA16F, 8 bytes per voxel, made
    /// only when a scene shades the MRI (ensure_gradients).
    Texture gradient;
    std::uint64_t bytes() const {
        return grid.voxel_count() * (mri_bytes_per_voxel(format) + (gradient ? 8 : 0));
    }
};

struct FrameTimings {
    double render_ms = 0.0;
    double readback_ms = 0.0;
};

class Renderer {
  public:
    /// Needs a current context; builds the ray-casting program.
    static std::expected<Renderer, std::string> create(const ShaderLibrary& library);

    std::expected<GpuTensorVolume, std::string> upload(
        const TensorVolume& volume, TensorPrecision precision = TensorPrecision::fp32) const;
    std::expected<GpuScalarVolume, std::string> upload(const ScalarVolume& volume,
                                                       MriFormat format) const;
    /// Computes the MRI's gradient texture (central differences, world units) if absent.
    std::expected<void, std::string> ensure_gradients(GpuScalarVolume& gpu,
                                                      const ScalarVolume& volume) const;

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
