#pragma once
// The GPU ray caster (protocol/RENDERING.md): tensor volumes resident as two float textures
// (RGBA xx xy xz yy and RG yz zz) at fp32 or fp16, the MRI as one normalised or float texture
// with an optional gradient texture, transfer functions baked into small tables when they
// change, occupancy grids for empty-space skipping rebuilt on the GPU when the transfer
// functions change, and one program variant per combination of enabled features, compiled on
// first use and cached within bounds (least recently used out; ProgramCacheLimits). The
// framebuffer holds the image top row first, so readback is a copy, either straight into the
// image or through pixel pack buffers (Readback).

#include <array>
#include <chrono>
#include <cstdint>
#include <deque>
#include <expected>
#include <map>
#include <memory>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "codec/image.hpp"
#include "gl/objects.hpp"
#include "gl/program.hpp"
#include "gl/raycast_uniforms.hpp"
#include "raycast/camera.hpp"
#include "raycast/shader_source.hpp"
#include "tensorcast/protocol/scene.hpp"
#include "volume/volume.hpp"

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
    /// Not drawn (RendererConfig::defer_new_variants): the frame needs a variant that the
    /// compile thread is preparing; the image is empty. Render it again later.
    bool deferred = false;
};

// The features a scene enables that make a different ray-casting program, declared once:
// X(type, member, default, GLSL define, key letter). The Variant struct, its cache key and the
// #defines handed to raycast.frag all come from this list; Renderer::variant_for says how a
// scene sets each one. A new feature that changes the program is one row here, its line in
// variant_for and its #if in the shader.
#define TC_VARIANT_FEATURES(X)                              \
    X(bool, layer_dti, true, "LAYER_DTI", "d")              \
    X(bool, layer_mri, false, "LAYER_MRI", "m")             \
    X(int, pass, 0, "PASS", "p")                            \
    X(int, measure, 0, "MEASURE", "M")                      \
    X(int, solver, 0, "SOLVER", "s")                        \
    X(bool, brightness, false, "BRIGHTNESS", "b")           \
    X(int, filters, 0, "NUM_FILTERS", "f")                  \
    X(int, clip_planes, 0, "NUM_CLIP", "c")                 \
    X(bool, fa_clip, false, "FA_CLIP", "F")                 \
    X(int, mri_kind, 0, "MRI_KIND", "k")                    \
    X(bool, shading, false, "SHADING", "S")                 \
    X(bool, lens, false, "LENS", "l")                       \
    X(int, lens_model, 0, "LENS_MODEL", "L")                \
    X(bool, jitter, false, "JITTER", "j")                   \
    X(bool, ess, false, "ESS", "e")                         \
    /* the MRI's gradients are read (protocol::scene_needs: \
       a function of the fields above) */                   \
    X(bool, gradients, false, "MRI_GRADIENTS", "g")

/// The features a scene enables, as the program variant sees them (TC_VARIANT_FEATURES).
struct Variant {
#define TC_X(type, member, init, define, letter) type member = init;
    TC_VARIANT_FEATURES(TC_X)
#undef TC_X
    /// The program cache's key: every feature's letter and value.
    std::string key() const;
    /// The #defines of this variant's features (the shader interface's names not included).
    std::vector<ShaderDefine> defines() const;
};

/// Bounds of the cache of ray-casting program variants; the least recently used go first. On
/// llvmpipe a variant holds about 4.3 MB of process memory, its machine code and what the
/// compiler left (measured: 60 variants +259 MiB; single ones 3.3-4.8 MB). Deleting programs
/// returns it to malloc, but RSS falls only once malloc_trim runs (measured: 11 deleted, 1 MB
/// less without it, 47 MB less with it), so the renderer calls it after evictions. Its
/// GL_PROGRAM_BINARY_LENGTH (18-27 KB, no machine code) says nothing of that. The programs of the
/// frame being drawn are never evicted, so a frame that needs more than the bounds allow (two
/// variants at most: the importance mode's passes) keeps them and the cache exceeds the bounds for
/// as long as that frame lasts. The occupancy kernels (one per KIND, four at most) are outside
/// them.
struct ProgramCacheLimits {
    std::size_t max_programs = 32;
    std::uint64_t max_bytes = std::uint64_t{128} << 20;
};
/// A program's estimated memory: what llvmpipe costs (kLlvmpipeProgramBytes) and, on other
/// drivers, its program binary's length (GL_PROGRAM_BINARY_LENGTH) with a floor of 256 KiB.
inline constexpr std::uint64_t kLlvmpipeProgramBytes = std::uint64_t{4400} << 10;

struct RendererConfig {
    ProgramCacheLimits program_cache;
    /// Prepare new variants on a compile thread (ProgramWarmer) and meanwhile draw with a
    /// broader cached variant where one exists (one with at least the scene's directional
    /// filters and clip planes, FA clipping on: the extra ones are uniform-driven no-ops, so the
    /// image is the same). Turned off on its own when the compile thread's work does not reach
    /// the render thread (the driver's shader cache is off), and where
    /// MESA_SHADER_CACHE_DISABLE is set.
    bool async_compile = true;
    /// With the compile thread: a frame (with FrameTimings given) whose variant is neither
    /// cached nor covered by a broader cached one is not drawn while the compile thread
    /// prepares it (FrameTimings::deferred), instead of compiling it here and stalling the
    /// render thread for the 1-2.5 s of llvmpipe's code generation; the caller renders it again
    /// later (RenderService parks the job and serves others meanwhile). A variant still not
    /// ready after kMaxDeferral is compiled here.
    bool defer_new_variants = false;
};
/// How long a frame is deferred for one variant at most (a compile thread that is stuck).
inline constexpr std::chrono::seconds kMaxDeferral{20};

/// What the program cache holds and has done (Renderer::program_cache_stats).
struct ProgramCacheStats {
    std::size_t programs = 0;            // ray-casting variants held (cached_programs())
    std::uint64_t bytes = 0;             // their estimated memory
    std::size_t occupancy_programs = 0;  // occupancy kernels held (outside the bounds)
    std::uint64_t compiles = 0;          // variants compiled on the render thread
    std::uint64_t evictions = 0;
    std::uint64_t hits = 0;                 // look-ups that found their variant
    std::uint64_t fallback_passes = 0;      // passes drawn with a broader variant
    std::uint64_t deferred_frames = 0;      // frames not drawn while their variant was prepared
    std::uint64_t warmed = 0;               // variants the compile thread prepared
    std::uint64_t warm_handoff_misses = 0;  // prepared, yet slow on the render thread
    bool async_compile = false;             // the compile thread is in use
    double compile_ms = 0.0;                // render-thread time in compile and link, in all
    double first_draw_ms = 0.0;  // render-thread time in the first draw call of each compiled
                                 // variant (where llvmpipe generates its code), in all
};

class Renderer {
  public:
    /// Needs a current context; builds the default program variant.
    static std::expected<Renderer, std::string> create(const ShaderLibrary& library,
                                                       const RendererConfig& config = {});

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

    /// Renders the scene; makes the lazy resources it needs first. With `region` {x, y, width,
    /// height} (from the top-left corner; only at resolution_scale 1) it draws and reads back
    /// only those pixels of the frame (a scissored draw: each pixel is the frame's own), and
    /// the image is the region's size.
    std::expected<Image, std::string> render(
        GpuDataset& dataset, const protocol::Scene& scene, const protocol::Camera& camera,
        FrameTimings* timings = nullptr,
        const std::optional<std::array<int, 4>>& region = std::nullopt);

    /// How render() reads frames back (sync until set).
    void set_readback(Readback mode) { readback_ = mode; }
    Readback readback() const { return readback_; }
    /// Reads colour attachment 0 of `framebuffer` (width x height, RGBA8, top row first) into
    /// an image by `mode`: what render() does after its draws.
    std::expected<Image, std::string> read_pixels(GLuint framebuffer, int width, int height,
                                                  Readback mode);
    /// Reads the region {x, y, width, height} of colour attachment 0 (synchronously).
    std::expected<Image, std::string> read_region(GLuint framebuffer,
                                                  const std::array<int, 4>& region);
    /// Times both modes reading a width x height target: `warmup` untimed reads of each, then
    /// `repetitions` timed reads of each, interleaved; medians. Leaves readback() as it was.
    std::expected<ReadbackMeasurement, std::string> measure_readback(int width, int height,
                                                                     int repetitions = 9,
                                                                     int warmup = 2);

    /// The names the shaders share with the renderer (texture units, table sizes and rows, the
    /// protocol's enum values as MEASURE_FA ..., SOLVER_FAST, MRI_VALUE_FA, LENS_CONTOUR,
    /// PASS_DTI ...), as defines: every program gets them.
    static std::vector<ShaderDefine> shader_interface();
    /// The variant `scene` needs for `dataset` (exposed for tests and the benchmark).
    static Variant variant_for(const protocol::Scene& scene, bool has_mri, int pass = 0);
    /// Ray-casting variants in the cache.
    std::size_t cached_programs() const { return programs_.size(); }
    /// Whether the cache holds the variant (without touching its place in the LRU order).
    bool has_program(const Variant& v) const { return programs_.count(v.key()) != 0; }
    ProgramCacheStats program_cache_stats() const;
    const RendererConfig& config() const { return config_; }
    /// New bounds; evicts what is beyond them at once.
    void set_program_cache_limits(const ProgramCacheLimits& limits);
    /// Blocks until the compile thread has no work left (tests, benchmarks); no-op without it.
    void wait_for_compile_thread();

  private:
    Renderer() = default;
    std::expected<void, std::string> read_through_pbo(int width, int height, std::uint8_t* out);
    std::expected<void, std::string> ensure_targets(int width, int height, int full_width,
                                                    int full_height, bool first_pass);
    /// The program to draw `v` with: the cached variant, else (with the compile thread, and
    /// `warm` given) a cached broader one while the exact one is prepared, else the variant
    /// compiled here. `drawn` receives the variant the program is; `warm` the variants to hand
    /// the compile thread once this pass's textures are bound.
    /// A variant for the compile thread; `adopt`: compile it here once prepared (a family's
    /// broadest variant, for later frames to fall back on).
    struct WarmRequest {
        Variant variant;
        bool adopt = false;
    };
    /// With `defer`, where neither the variant nor a broader one is cached, it returns 0 (the
    /// variant is in `warm`, for the compile thread) instead of compiling it here.
    std::expected<GLuint, std::string> program_for(const Variant& v, Variant* drawn = nullptr,
                                                   std::vector<WarmRequest>* warm = nullptr,
                                                   bool defer = false);
    std::expected<GLuint, std::string> compile_variant(const Variant& v);
    std::expected<GLuint, std::string> occupancy_program(int kind);
    void evict_to_fit();
    void draw_pass(const Variant& drawn);
    void take_warmed();
    /// Whether the compile thread has the variant now (queued or being prepared).
    bool submit_warm(const WarmRequest& request, const DrawState& state);
    std::expected<void, std::string> bake_tables(const protocol::Scene& scene);
    std::expected<void, std::string> ensure_occupancy(GpuDataset& d, const protocol::Scene& scene,
                                                      bool dti, bool mri);

    const ShaderLibrary* library_ = nullptr;
    RendererConfig config_;
    struct CachedProgram {
        Program program;
        RaycastUniforms uniforms;  // its locations, looked up once at link time
        Variant variant;
        std::uint64_t bytes = 0;
        std::uint64_t last_use = 0;  // use_clock_ at the last look-up
        bool drawn = false;          // its first draw has been timed
        double warmed_ms = 0.0;      // > 0: the compile thread prepared it, in this long
    };
    std::map<std::string, CachedProgram> programs_;  // by Variant::key
    /// The uniform locations of a cached program (all -1 for 0 or a program not cached).
    const RaycastUniforms& uniforms_of(GLuint program) const;
    std::map<int, Program> occupancy_programs_;  // by KIND
    std::uint64_t use_clock_ = 0;
    std::uint64_t frame_start_ = 0;  // entries used at or after it belong to the current frame
    std::uint64_t program_bytes_ = 0;
    ProgramCacheStats stats_;
    bool llvmpipe_ = false;
    // The compile thread, the variants it has prepared (oldest first, bounded) and what the
    // current frame asks of it.
    std::unique_ptr<ProgramWarmer> warmer_;
    std::deque<std::string> warm_order_;
    std::map<std::string, double> warm_;    // key -> the compile thread's milliseconds
    std::map<std::string, Variant> adopt_;  // submitted to be compiled here once prepared
    /// Variants frames were deferred for, since when (kMaxDeferral).
    std::map<std::string, std::chrono::steady_clock::time_point> deferred_since_;
    bool async_active_ = false;
    int handoff_misses_in_a_row_ = 0;
    VertexArray empty_vao_;
    // The rendered image (possibly reduced), the delivered one when reduced, and the float
    // image of the importance mode's first pass. Each kind keeps the target of the size used
    // before as well (`spare`): when frames of two sizes alternate (a large frame in bands
    // between another client's small frames), no band pays for a new 4096x4096 target.
    struct Target {
        Framebuffer fbo;
        Renderbuffer colour;  // RGBA8 (the image, the delivered image)
        Texture texture;      // RGBA32F (the first pass)
        int w = 0, h = 0;
    };
    struct Targets {
        Target now, spare;
        /// True when `now` is w x h (taken from the spare if that is); else `now` moves to the
        /// spare and the caller makes a new `now`.
        bool use(int w, int h);
    };
    Targets image_, full_, first_;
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
