#pragma once
// The GPU ray caster (protocol/RENDERING.md): tensor volumes resident as two float textures
// (RGBA xx xy xz yy and RG yz zz) at fp32 or fp16, the MRI as one normalised or float texture
// with an optional gradient texture, transfer functions baked into small tables when they
// change, occupancy grids for empty-space skipping rebuilt on the GPU when the transfer
// functions change, and one program variant per combination of enabled features, compiled on
// first use and cached. The framebuffer holds the image top row first, so readback is a copy,
// either straight into the image or through pixel pack buffers (Readback).

#include <array>
#include <cstdint>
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
using TensorPrecision = protocol::Precision;
std::optional<TensorPrecision> parse_tensor_precision(std::string_view name);
using protocol::to_string;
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
    Texture a;                          // xx xy xz yy  (eigensystems: e1.xyz, l1)
    Texture b;                          // yz zz        (eigensystems: l2, l3)
    std::uint64_t bytes() const { return grid.voxel_count() * tensor_bytes_per_voxel(precision); }
};

struct GpuScalarVolume {
    MriFormat format = MriFormat::float32;
    Grid grid;
    /// value = offset + scale * texel (texel in 0..1 for the normalised formats).
    float offset = 0.0f, scale = 1.0f;
    float min_value = 0.0f;  // of the finite values
    float range = 1.0f;      // max - min of the finite values (1 when constant)
    Texture values;
    /// World-space gradient (per mm) of the values divided by their finite range (so it fits
    /// half floats whatever the intensities), and its length; RGBA16F, 8 bytes per voxel, made
    /// only when a scene needs it (ensure_gradients).
    Texture gradient;
    std::uint64_t bytes() const {
        return grid.voxel_count() * (mri_bytes_per_voxel(format) + (gradient ? 8 : 0));
    }
};

/// An occupancy grid: one R8UI texel per block of kOccupancyBlock^3 voxels, and the per-block
/// bounds (RGBA32F) it is rebuilt from.
inline constexpr int kOccupancyBlock = 8;
/// What an occupancy grid was built from: the bake of the tables it consulted, which rows or
/// layers, the largest weight and the FA clip. kind -1: not built.
struct OccupancyKey {
    std::uint64_t tables = 0;
    int kind = -1;
    glm::ivec2 rows{0};
    int layers = 0;
    float weight = 0.0f, fa_clip = 0.0f;
    bool operator==(const OccupancyKey&) const = default;
};
struct GpuOccupancy {
    glm::ivec3 blocks{0};
    Texture bounds;
    Texture grid;
    OccupancyKey built_for;
    std::uint64_t bytes() const {
        return static_cast<std::uint64_t>(blocks.x) * blocks.y * blocks.z * 17;
    }
};

/// Everything of one dataset on the GPU. Only the initial textures are made at upload; the
/// rest (the other tensor precision, eigensystems for the fast solver, MRI gradients,
/// occupancy grids) on the first frame that needs them. The sources must outlive it.
struct GpuDataset {
    const TensorVolume* dti_source = nullptr;
    const ScalarVolume* mri_source = nullptr;  // may be null
    MriFormat mri_format = MriFormat::unorm16;
    std::array<std::optional<GpuTensorVolume>, 2> tensors;  // by precision
    std::array<std::optional<GpuTensorVolume>, 2> eigen;    // the fast solver's, by precision
    std::optional<GpuScalarVolume> mri;
    std::map<protocol::Measure, GpuOccupancy> dti_occupancy;
    std::optional<GpuOccupancy> mri_occupancy;
    std::uint64_t bytes() const;
};

/// How a frame leaves the GPU. sync: glReadPixels into the image. pbo: glReadPixels into a pixel
/// pack buffer (sized for the frame, remade when the size changes), a fence, then a copy from
/// the mapped buffer into the image. Both give the same bytes; which is faster depends on the
/// driver (gl_backend measures it).
enum class Readback { sync, pbo };
std::string_view to_string(Readback r);

/// Median milliseconds of each readback mode reading one target size (Renderer::
/// measure_readback): read_pixels into a new image, as render() does.
struct ReadbackMeasurement {
    int width = 0, height = 0;
    int repetitions = 0;  // timed reads of each mode, after the warm-up ones
    double sync_ms = 0.0, pbo_ms = 0.0;
    Readback faster() const { return pbo_ms < sync_ms ? Readback::pbo : Readback::sync; }
};

/// The bytes of a readback target: a hash of the position, so that a misplaced row, column or
/// channel shows.
inline std::uint8_t readback_pattern(int x, int y, int channel) {
    const auto h = static_cast<std::uint32_t>(x) * 73856093u ^
                   static_cast<std::uint32_t>(y) * 19349663u ^
                   static_cast<std::uint32_t>(channel + 1) * 83492791u;
    return static_cast<std::uint8_t>(h >> 11);
}
/// An offscreen RGBA8 framebuffer whose pixel (x, y) (y from the top, as in Image) holds
/// readback_pattern: what the readback measurement, its tests and the benchmark read.
struct ReadbackTarget {
    Framebuffer framebuffer;
    Texture colour;
    int width = 0, height = 0;
};
/// Needs a current context.
std::expected<ReadbackTarget, std::string> make_readback_target(int width, int height);

struct FrameTimings {
    double render_ms = 0.0;
    double readback_ms = 0.0;
    double prepare_ms = 0.0;  // lazy resources, table baking, occupancy, program compilation
};

/// The features a scene enables, as the program variant sees them.
struct Variant {
    bool layer_dti = true, layer_mri = false;
    int pass = 0;
    int measure = 0, solver = 0;
    bool brightness = false;
    int filters = 0, clip_planes = 0;
    bool fa_clip = false;
    int mri_kind = 0;
    bool shading = false;
    bool lens = false;
    int lens_model = 0;
    bool jitter = false, ess = false;
    std::string key() const;
};

class Renderer {
  public:
    /// Needs a current context; builds the default program variant.
    static std::expected<Renderer, std::string> create(const ShaderLibrary& library);

    std::expected<GpuTensorVolume, std::string> upload(
        const TensorVolume& volume, TensorPrecision precision = TensorPrecision::fp32) const;
    std::expected<GpuScalarVolume, std::string> upload(const ScalarVolume& volume,
                                                       MriFormat format) const;
    /// The tensors at `precision` and the MRI (when given); the rest is made on demand.
    std::expected<GpuDataset, std::string> upload(const TensorVolume* dti, const ScalarVolume* mri,
                                                  TensorPrecision precision,
                                                  MriFormat mri_format) const;
    /// Computes the MRI's gradient texture (central differences, world units) if absent.
    std::expected<void, std::string> ensure_gradients(GpuScalarVolume& gpu,
                                                      const ScalarVolume& volume) const;
    /// Per-voxel eigenvalues and major eigenvectors, for the fast solver.
    std::expected<GpuTensorVolume, std::string> upload_eigensystems(
        const TensorVolume& volume, TensorPrecision precision) const;

    /// Renders the scene; makes the lazy resources it needs first.
    std::expected<Image, std::string> render(GpuDataset& dataset, const protocol::Scene& scene,
                                             const protocol::Camera& camera,
                                             FrameTimings* timings = nullptr);

    /// How render() reads frames back (sync until set).
    void set_readback(Readback mode) { readback_ = mode; }
    Readback readback() const { return readback_; }
    /// Reads colour attachment 0 of `framebuffer` (width x height, RGBA8, top row first) into
    /// an image by `mode`: what render() does after its draws.
    std::expected<Image, std::string> read_pixels(GLuint framebuffer, int width, int height,
                                                  Readback mode);
    /// Times both modes reading a width x height target: `warmup` untimed reads of each, then
    /// `repetitions` timed reads of each, interleaved; medians. Leaves readback() as it was.
    std::expected<ReadbackMeasurement, std::string> measure_readback(int width, int height,
                                                                     int repetitions = 9,
                                                                     int warmup = 2);

    /// The variant `scene` needs for `dataset` (exposed for tests and the benchmark).
    static Variant variant_for(const protocol::Scene& scene, bool has_mri, int pass = 0);
    std::size_t cached_programs() const { return programs_.size(); }

  private:
    Renderer() = default;
    std::expected<void, std::string> read_through_pbo(int width, int height, std::uint8_t* out);
    std::expected<void, std::string> ensure_targets(int width, int height, int full_width,
                                                    int full_height, bool first_pass);
    std::expected<GLuint, std::string> program_for(const Variant& v);
    std::expected<void, std::string> bake_tables(const protocol::Scene& scene);
    std::expected<void, std::string> ensure_occupancy(GpuDataset& d, const protocol::Scene& scene,
                                                      bool dti, bool mri);

    const ShaderLibrary* library_ = nullptr;
    std::map<std::string, Program> programs_;
    std::map<int, Program> occupancy_programs_;  // by KIND
    VertexArray empty_vao_;
    // The rendered image (possibly reduced), the delivered one when reduced, and the float
    // image of the importance mode's first pass.
    Framebuffer fbo_, full_fbo_, first_fbo_;
    Renderbuffer colour_, full_colour_;
    Texture first_colour_;
    int target_w_ = 0, target_h_ = 0, full_w_ = 0, full_h_ = 0, first_w_ = 0, first_h_ = 0;
    // Baked transfer functions and what they were baked from.
    Texture tf1d_, tf2d_, tf2d_max_;
    std::array<protocol::Curve, 5> baked_rows_;  // what the tables hold, and how often they
    std::array<protocol::Tf2d, 2> baked_2d_;     // were baked (occupancy grids compare it)
    std::uint64_t tf1d_bakes_ = 0, tf2d_bakes_ = 0;
    std::array<glm::vec2, 5> tf_domain_{};
    std::array<glm::vec4, 2> tf2d_domain_{};
    // Readback: the mode, and the pixel pack buffer with the frame size it was made for.
    Readback readback_ = Readback::sync;
    Buffer pack_buffer_;
    int pack_w_ = 0, pack_h_ = 0;
};

}  // namespace tc::gl
