#include "gl/renderer.hpp"

#include <fmt/format.h>
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <iterator>
#include <memory>
#include <type_traits>
#include <vector>

#ifdef __GLIBC__
#include <malloc.h>
#endif

#include <glm/gtc/type_ptr.hpp>

#include "core/log.hpp"
#include "gl/program.hpp"
#include "raycast/occupancy.hpp"
#include "raycast/tensor_solvers.hpp"

namespace tc::gl {
namespace {

using protocol::Measure;
using protocol::Scene;

double ms_since(std::chrono::steady_clock::time_point t0) {
    return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
}

// The interface between this file and the shaders, named once here: the shaders get each name
// as a #define (interface_defines), so no number is mirrored by hand.
namespace unit {  // the ray caster's texture units (UNIT_*)
constexpr GLuint tensor_a = 0, tensor_b = 1, mri = 2, mri_gradient = 3, tf1d = 4, tf2d = 5,
                 dti_occupancy = 6, mri_occupancy = 7, first_pass = 8;
constexpr GLuint count = 9;  // the units a draw state is captured from (ProgramWarmer)
}  // namespace unit
namespace occ_unit {  // the occupancy kernel's own (OCC_UNIT_*), beside unit::tf1d and tf2d
constexpr GLuint bounds = 0, tf2d_max = 1;
constexpr GLuint grid_image = 0;  // image unit
}  // namespace occ_unit
/// Rows of the 1-D transfer-function table (TF_ROW_*), TF_ROWS of them.
enum TfRow : int { kRowDtiOut, kRowDtiIn, kRowDtiBrightness, kRowMriOut, kRowMriIn, kTfRows };
constexpr int kTf1dSize = 1024;  // TF1D_SIZE: texels per row
constexpr int kTf2dSize = 256;   // TF2D_SIZE: texels per side of the 2-D tables

/// The names above, and the protocol's enums as the variant's defines carry them (MEASURE,
/// SOLVER, MRI_KIND, LENS_MODEL, PASS), for every program (Renderer::shader_interface).
std::vector<ShaderDefine> interface_defines() {
    auto i = [](auto x) { return std::to_string(static_cast<int>(x)); };
    using protocol::LensModel;
    using protocol::Measure;
    using protocol::MriTransferKind;
    using protocol::Solver;
    return {{"UNIT_TENSOR_A", i(unit::tensor_a)},
            {"UNIT_TENSOR_B", i(unit::tensor_b)},
            {"UNIT_MRI", i(unit::mri)},
            {"UNIT_MRI_GRADIENT", i(unit::mri_gradient)},
            {"UNIT_TF1D", i(unit::tf1d)},
            {"UNIT_TF2D", i(unit::tf2d)},
            {"UNIT_DTI_OCCUPANCY", i(unit::dti_occupancy)},
            {"UNIT_MRI_OCCUPANCY", i(unit::mri_occupancy)},
            {"UNIT_FIRST_PASS", i(unit::first_pass)},
            {"OCC_UNIT_BOUNDS", i(occ_unit::bounds)},
            {"OCC_UNIT_TF2D_MAX", i(occ_unit::tf2d_max)},
            {"OCC_IMAGE_GRID", i(occ_unit::grid_image)},
            {"TF_ROW_DTI_OUT", i(kRowDtiOut)},
            {"TF_ROW_DTI_IN", i(kRowDtiIn)},
            {"TF_ROW_DTI_BRIGHTNESS", i(kRowDtiBrightness)},
            {"TF_ROW_MRI_OUT", i(kRowMriOut)},
            {"TF_ROW_MRI_IN", i(kRowMriIn)},
            {"TF_ROWS", i(kTfRows)},
            {"TF1D_SIZE", i(kTf1dSize)},
            {"TF2D_SIZE", i(kTf2dSize)},
            {"MEASURE_FA", i(Measure::fa)},
            {"MEASURE_RA", i(Measure::ra)},
            {"MEASURE_CL", i(Measure::cl)},
            {"MEASURE_CP", i(Measure::cp)},
            {"MEASURE_CS", i(Measure::cs)},
            {"MEASURE_MD", i(Measure::md)},
            {"SOLVER_ROBUST", i(Solver::robust)},
            {"SOLVER_HASAN", i(Solver::hasan)},
            {"SOLVER_FAST", i(Solver::fast)},
            {"MRI_VALUE", i(MriTransferKind::value)},
            {"MRI_VALUE_FA", i(MriTransferKind::value_fa)},
            {"MRI_VALUE_GRADIENT", i(MriTransferKind::value_gradient)},
            {"LENS_WEIGHTS", i(LensModel::weights)},
            {"LENS_CONTOUR", i(LensModel::contour)},
            {"PASS_SINGLE", "0"},
            {"PASS_DTI", "1"},
            {"PASS_MRI", "2"}};
}

std::size_t precision_index(TensorPrecision p) {
    return p == TensorPrecision::fp32 ? 0 : 1;
}

}  // namespace

std::uint64_t GpuDataset::bytes() const {
    std::uint64_t total = 0;
    for (const auto& t : tensors)
        total += t ? t->bytes() : 0;
    for (const auto& e : eigen)
        total += e ? e->bytes() : 0;
    total += mri ? mri->bytes() : 0;
    for (const auto& [m, o] : dti_occupancy)
        total += o.bytes();
    total += mri_occupancy ? mri_occupancy->bytes() : 0;
    return total;
}

std::string Variant::key() const {
    std::string k;
#define TC_X(type, member, init, define, letter) \
    fmt::format_to(std::back_inserter(k), "{}{}", letter, member);
    TC_VARIANT_FEATURES(TC_X)
#undef TC_X
    return k;
}

std::vector<ShaderDefine> Variant::defines() const {
    const auto value = [](auto x) {
        if constexpr (std::is_same_v<decltype(x), bool>)
            return std::string(x ? "1" : "0");
        else
            return std::to_string(x);
    };
    return {
#define TC_X(type, member, init, define, letter) {define, value(member)},
        TC_VARIANT_FEATURES(TC_X)
#undef TC_X
    };
}

namespace {

std::vector<ShaderDefine> defines_of(const Variant& v) {
    std::vector<ShaderDefine> d = interface_defines();
    const auto features = v.defines();
    d.insert(d.end(), features.begin(), features.end());
    return d;
}

}  // namespace

std::vector<ShaderDefine> Renderer::shader_interface() {
    return interface_defines();
}

Variant Renderer::variant_for(const Scene& s, bool has_mri, int pass) {
    Variant v;
    v.layer_dti = s.dti.enabled;
    v.layer_mri = s.mri.enabled && has_mri;
    v.pass = pass;
    v.measure = static_cast<int>(s.dti.measure);
    v.solver = static_cast<int>(s.quality.solver);
    v.brightness = s.dti.transfer.brightness.has_value();
    v.filters = static_cast<int>(s.dti.filters.size());
    v.clip_planes = static_cast<int>(s.clip_planes.size());
    v.fa_clip = s.dti.fa_clip > 0.0f;
    v.mri_kind = static_cast<int>(s.mri.kind);
    v.shading = s.mri.shading.enabled;
    v.lens = s.lens.enabled;
    v.lens_model = static_cast<int>(s.lens.model);
    v.jitter = s.quality.jitter;
    v.ess = s.quality.empty_space_skipping;
    // Features of an absent layer do not make a different program.
    if (!v.layer_dti) {
        v.measure = 0;
        v.brightness = false;
        v.filters = 0;
        v.fa_clip = false;
    }
    if (!v.layer_mri) {
        v.mri_kind = 0;
        v.shading = false;
        v.lens_model = 0;
    }
    if (!v.lens)
        v.lens_model = 0;
    if (!v.layer_dti && !v.layer_mri)
        v.ess = false;
    const protocol::SceneNeeds needs = protocol::scene_needs(s, has_mri);
    if (!needs.tensors)
        v.solver = 0;
    v.gradients = needs.gradients;
    return v;
}

namespace {

/// Mesa's switch for its on-disk shader cache (env_var_as_boolean's spellings of true).
bool mesa_shader_cache_disabled() {
    for (const char* name : {"MESA_SHADER_CACHE_DISABLE", "MESA_GLSL_CACHE_DISABLE"}) {
        if (const char* v = std::getenv(name)) {
            const std::string s(v);
            if (s == "1" || s == "true" || s == "y" || s == "yes")
                return true;
        }
    }
    return false;
}

/// Whether `wide` draws what `v` does: the same variant but for at least v's directional
/// filters and clip planes and FA clipping where v has it. render() fills the filter and clip
/// slots beyond the scene's with no-ops (a hide filter no direction reaches: weight 0, factor
/// exactly 1; a plane with a zero normal and a positive offset: removes nothing) and sets
/// u_fa_clip to 0 where the scene clips nothing (no FA is below 0), so the image is the same.
bool covers(const Variant& wide, const Variant& v) {
    if (wide.filters < v.filters || wide.clip_planes < v.clip_planes ||
        (v.fa_clip && !wide.fa_clip))
        return false;
    Variant a = wide;
    a.filters = v.filters;
    a.clip_planes = v.clip_planes;
    a.fa_clip = v.fa_clip;
    return a.key() == v.key();
}

/// The broadest variant of v's family (what `covers` relates): every filter and clip plane.
Variant family_broadest(const Variant& v) {
    Variant w = v;
    w.clip_planes = static_cast<int>(protocol::kMaxClipPlanes);
    if (v.layer_dti) {
        w.filters = static_cast<int>(protocol::kMaxFilters);
        w.fa_clip = true;
    }
    return w;
}

}  // namespace

std::expected<Renderer, std::string> Renderer::create(const ShaderLibrary& library,
                                                      const RendererConfig& config) {
    Renderer r;
    r.library_ = &library;
    r.config_ = config;
    r.empty_vao_ = make_vertex_array();
    const auto* name = glGetString(GL_RENDERER);
    r.llvmpipe_ = name && std::strstr(reinterpret_cast<const char*>(name), "llvmpipe");
    auto p = r.program_for(variant_for(Scene{}, false));
    if (!p)
        return std::unexpected(p.error());
    if (auto e = check("Renderer::create"); !e)
        return std::unexpected(e.error());
    if (config.async_compile) {
        if (mesa_shader_cache_disabled()) {
            log_info(
                "program variants are compiled on the render thread: Mesa's shader cache is "
                "off, which the compile thread works through");
        } else if (auto w = ProgramWarmer::start(library)) {
            r.warmer_ = std::move(*w);
            r.async_active_ = true;
        } else {
            log_warn("program variants are compiled on the render thread: {}", w.error());
        }
    }
    return r;
}

std::expected<GLuint, std::string> Renderer::program_for(const Variant& v, Variant* drawn,
                                                         std::vector<WarmRequest>* warm,
                                                         bool defer) {
    const std::string key = v.key();
    if (drawn)
        *drawn = v;
    if (auto it = programs_.find(key); it != programs_.end()) {
        it->second.last_use = ++use_clock_;
        ++stats_.hits;
        return it->second.program.name();
    }
    if (warm && warmer_ && async_active_ && !warm_.count(key)) {
        // The exact variant is not prepared: a broader cached one draws the same image now
        // (the cheapest: fewest extra filters and planes), while the compile thread prepares it.
        CachedProgram* best = nullptr;
        int best_extra = 0;
        for (auto& [k, c] : programs_) {
            if (!covers(c.variant, v))
                continue;
            const int extra = c.variant.filters - v.filters + c.variant.clip_planes -
                              v.clip_planes + (c.variant.fa_clip != v.fa_clip ? 1 : 0);
            if (!best || extra < best_extra ||
                (extra == best_extra && c.last_use > best->last_use)) {
                best = &c;
                best_extra = extra;
            }
        }
        if (best) {
            best->last_use = ++use_clock_;
            ++stats_.fallback_passes;
            warm->push_back({v, false});
            if (drawn)
                *drawn = best->variant;
            return best->program.name();
        }
        // None: compiled here, or (deferred) prepared by the compile thread first. A family
        // that varies (another member is cached) gets its broadest variant prepared, so that
        // its next new member has something to draw with.
        if (defer)
            warm->push_back({v, false});
        const Variant broadest = family_broadest(v);
        if (broadest.key() != key) {
            for (const auto& [k, c] : programs_) {
                if (covers(broadest, c.variant)) {
                    warm->push_back({broadest, true});
                    break;
                }
            }
        }
        if (defer)
            return 0u;
    }
    return compile_variant(v);
}

std::expected<GLuint, std::string> Renderer::compile_variant(const Variant& v) {
    const std::string key = v.key();
    deferred_since_.erase(key);
    double warmed_ms = 0.0;
    if (auto w = warm_.find(key); w != warm_.end()) {
        warmed_ms = w->second;
        warm_.erase(w);
    } else if (warmer_) {
        warmer_->cancel(key);  // compiled here now; a queued preparation is of no more use
    }
    const auto t0 = std::chrono::steady_clock::now();
    const auto defines = defines_of(v);
    auto prog = build_program(*library_, "fullscreen.vert", "raycast.frag", defines);
    if (!prog)
        return std::unexpected(fmt::format("ray-casting variant {}: {}", key, prog.error()));
    stats_.compile_ms += ms_since(t0);
    ++stats_.compiles;
    CachedProgram c;
    c.program = std::move(*prog);
    c.uniforms = RaycastUniforms::of(c.program.name());
    c.variant = v;
    c.bytes = llvmpipe_ ? kLlvmpipeProgramBytes
                        : std::max<std::uint64_t>(std::uint64_t{256} << 10,
                                                  program_binary_length(c.program.name()));
    c.last_use = ++use_clock_;
    c.warmed_ms = warmed_ms;
    program_bytes_ += c.bytes;
    const GLuint name = c.program.name();
    programs_.insert_or_assign(key, std::move(c));
    evict_to_fit();
    return name;
}

const RaycastUniforms& Renderer::uniforms_of(GLuint program) const {
    static const RaycastUniforms none;
    if (program == 0)
        return none;
    for (const auto& [key, c] : programs_) {
        if (c.program.name() == program)
            return c.uniforms;
    }
    return none;
}

void Renderer::evict_to_fit() {
    const ProgramCacheLimits& lim = config_.program_cache;
    bool evicted = false;
    while (programs_.size() > lim.max_programs || program_bytes_ > lim.max_bytes) {
        auto victim = programs_.end();
        for (auto it = programs_.begin(); it != programs_.end(); ++it) {
            if (it->second.last_use >= frame_start_)
                continue;  // the current frame's
            if (victim == programs_.end() || it->second.last_use < victim->second.last_use)
                victim = it;
        }
        if (victim == programs_.end())
            break;
        if (!evicted)
            glUseProgram(0);  // a current program's deletion would wait for the next switch
        program_bytes_ -= victim->second.bytes;
        programs_.erase(victim);
        ++stats_.evictions;
        evicted = true;
    }
#ifdef __GLIBC__
    // llvmpipe frees a deleted program's code and the compiler's memory to malloc, which keeps
    // it (measured: RSS does not fall without this; with it, about what the program took).
    if (evicted)
        malloc_trim(0);
#endif
}

void Renderer::set_program_cache_limits(const ProgramCacheLimits& limits) {
    config_.program_cache = limits;
    frame_start_ = use_clock_ + 1;  // between frames: nothing is in use
    evict_to_fit();
}

void Renderer::take_warmed() {
    if (!warmer_)
        return;
    for (auto& r : warmer_->take_finished()) {
        if (!r.error.empty()) {
            // Compiled here when next wanted (no fallback, no second try over there), where a
            // real error shows in the frame.
            log_warn("the compile thread could not prepare variant {}: {}", r.key, r.error);
            adopt_.erase(r.key);
            if (warm_.insert_or_assign(r.key, 0.0).second)
                warm_order_.push_back(r.key);
            continue;
        }
        ++stats_.warmed;
        if (auto a = adopt_.find(r.key); a != adopt_.end()) {
            // Compiled here now (from the driver's cache: a few milliseconds) and cached, so
            // that its family's next new member draws with it.
            const Variant v = a->second;
            adopt_.erase(a);
            warm_.insert_or_assign(r.key, r.ms);
            if (auto p = compile_variant(v); !p)
                log_warn("{}", p.error());
            continue;
        }
        if (warm_.insert_or_assign(r.key, r.ms).second)
            warm_order_.push_back(r.key);
    }
    // Remember a bounded number (the keys only; what they name is in the driver's cache).
    while (warm_order_.size() > 256) {
        warm_.erase(warm_order_.front());
        warm_order_.pop_front();
    }
}

bool Renderer::submit_warm(const WarmRequest& request, const DrawState& state) {
    if (!warmer_ || !async_active_)
        return false;
    const Variant& v = request.variant;
    const std::string key = v.key();
    if (programs_.count(key) || warm_.count(key))
        return false;  // compiled, or prepared (or failed there): nothing for the thread
    if (warmer_->submit({key, "fullscreen.vert", "raycast.frag", defines_of(v), state})) {
        if (request.adopt)
            adopt_.insert_or_assign(key, v);
        return true;
    }
    return warmer_->busy_with(key);
}

void Renderer::wait_for_compile_thread() {
    if (!warmer_)
        return;
    warmer_->wait_idle();
    take_warmed();
}

ProgramCacheStats Renderer::program_cache_stats() const {
    ProgramCacheStats s = stats_;
    s.programs = programs_.size();
    s.bytes = program_bytes_;
    s.occupancy_programs = occupancy_programs_.size();
    s.async_compile = warmer_ && async_active_;
    return s;
}

std::optional<TensorPrecision> parse_tensor_precision(std::string_view name) {
    if (name == "fp32")
        return TensorPrecision::fp32;
    if (name == "fp16")
        return TensorPrecision::fp16;
    return std::nullopt;
}

std::optional<MriFormat> parse_mri_format(std::string_view name) {
    if (name == "unorm8")
        return MriFormat::unorm8;
    if (name == "unorm16")
        return MriFormat::unorm16;
    if (name == "float32")
        return MriFormat::float32;
    return std::nullopt;
}

std::string_view to_string(MriFormat f) {
    return f == MriFormat::unorm8 ? "unorm8" : f == MriFormat::unorm16 ? "unorm16" : "float32";
}

namespace {

Texture make_volume_texture(const glm::ivec3& d, GLenum internal, GLenum format, GLenum type,
                            const void* data) {
    Texture t = make_texture(GL_TEXTURE_3D);
    glTextureStorage3D(t.name(), 1, internal, d.x, d.y, d.z);
    glPixelStorei(GL_UNPACK_ALIGNMENT, 1);
    glTextureSubImage3D(t.name(), 0, 0, 0, 0, d.x, d.y, d.z, format, type, data);
    glTextureParameteri(t.name(), GL_TEXTURE_MIN_FILTER, GL_LINEAR);
    glTextureParameteri(t.name(), GL_TEXTURE_MAG_FILTER, GL_LINEAR);
    for (GLenum wrap : {GL_TEXTURE_WRAP_S, GL_TEXTURE_WRAP_T, GL_TEXTURE_WRAP_R}) {
        glTextureParameteri(t.name(), wrap, GL_CLAMP_TO_EDGE);
    }
    return t;
}

}  // namespace

std::expected<GpuTensorVolume, std::string> Renderer::upload(const TensorVolume& v,
                                                             TensorPrecision precision) const {
    const glm::ivec3 d = v.grid.dims;
    const std::size_t n = v.grid.voxel_count();
    if (v.components.size() != n * 6) {
        return std::unexpected("upload: tensor component count does not match the grid");
    }
    // Unit scale: FA and e1 are scale-free, so the textures hold components divided by the
    // volume's largest finite |component|, which keeps every per-sample product in range
    // whatever the units (mm^2/s, m^2/s) and lets the shader skip rescaling. Non-finite
    // voxels become the zero tensor (empty space) and are counted.
    float scale = 0.0f;
    std::size_t non_finite = 0;
    for (std::size_t i = 0; i < n; ++i) {
        const float* c = &v.components[i * 6];
        bool finite = true;
        float m = 0.0f;
        for (int k = 0; k < 6; ++k) {
            finite = finite && std::isfinite(c[k]);
            m = std::max(m, std::abs(c[k]));
        }
        if (finite) {
            scale = std::max(scale, m);
        } else {
            ++non_finite;
        }
    }
    const float inv = scale > 0.0f ? 1.0f / scale : 0.0f;
    std::vector<float> a(n * 4), b(n * 2);
    for (std::size_t i = 0; i < n; ++i) {
        const float* c = &v.components[i * 6];
        const bool finite = std::isfinite(c[0]) && std::isfinite(c[1]) && std::isfinite(c[2]) &&
                            std::isfinite(c[3]) && std::isfinite(c[4]) && std::isfinite(c[5]);
        for (int k = 0; k < 4; ++k)
            a[i * 4 + k] = finite ? c[k] * inv : 0.0f;
        for (int k = 0; k < 2; ++k)
            b[i * 2 + k] = finite ? c[4 + k] * inv : 0.0f;
    }
    GpuTensorVolume g;
    g.grid = v.grid;
    g.scale = scale;
    g.non_finite_voxels = non_finite;
    const bool half = precision == TensorPrecision::fp16;
    g.precision = precision;
    g.a = make_volume_texture(d, half ? GL_RGBA16F : GL_RGBA32F, GL_RGBA, GL_FLOAT, a.data());
    g.b = make_volume_texture(d, half ? GL_RG16F : GL_RG32F, GL_RG, GL_FLOAT, b.data());
    if (auto e = check("uploading the tensor textures"); !e)
        return std::unexpected(e.error());
    return g;
}

std::expected<GpuScalarVolume, std::string> Renderer::upload(const ScalarVolume& v,
                                                             MriFormat format) const {
    const std::size_t n = v.grid.voxel_count();
    if (v.values.size() != n)
        return std::unexpected("upload: MRI value count does not match the grid");
    float lo = 0.0f, range = 1.0f;
    mri_value_range(v, lo, range);
    GpuScalarVolume g;
    g.format = format;
    g.grid = v.grid;
    g.range = range;
    g.min_value = lo;
    const glm::ivec3 d = v.grid.dims;
    auto normalised = [&]<class T>(T max_code) {
        std::vector<T> codes(n);
        for (std::size_t i = 0; i < n; ++i) {
            const float x = std::isfinite(v.values[i]) ? v.values[i] : lo;
            codes[i] = static_cast<T>(std::lround(std::clamp((x - lo) / range, 0.0f, 1.0f) *
                                                  static_cast<float>(max_code)));
        }
        g.offset = lo;
        g.scale = range;
        return codes;
    };
    switch (format) {
        case MriFormat::unorm8: {
            const auto c = normalised(std::uint8_t{255});
            g.values = make_volume_texture(d, GL_R8, GL_RED, GL_UNSIGNED_BYTE, c.data());
            break;
        }
        case MriFormat::unorm16: {
            const auto c = normalised(std::uint16_t{65535});
            g.values = make_volume_texture(d, GL_R16, GL_RED, GL_UNSIGNED_SHORT, c.data());
            break;
        }
        case MriFormat::float32: {
            std::vector<float> f(v.values);
            for (float& x : f)
                x = std::isfinite(x) ? x : 0.0f;
            g.values = make_volume_texture(d, GL_R32F, GL_RED, GL_FLOAT, f.data());
            break;
        }
    }
    if (auto e = check("uploading the MRI texture"); !e)
        return std::unexpected(e.error());
    return g;
}

std::expected<void, std::string> Renderer::ensure_gradients(GpuScalarVolume& g,
                                                            const ScalarVolume& v) const {
    if (g.gradient)
        return {};
    if (v.values.size() != v.grid.voxel_count())
        return std::unexpected("gradients: MRI value count does not match the grid");
    const std::vector<float> out = mri_gradients(v);
    g.gradient = make_volume_texture(v.grid.dims, GL_RGBA16F, GL_RGBA, GL_FLOAT, out.data());
    return check("uploading the MRI gradient texture");
}

std::expected<GpuDataset, std::string> Renderer::upload(const TensorVolume* dti,
                                                        const ScalarVolume* mri,
                                                        TensorPrecision precision,
                                                        MriFormat mri_format) const {
    if (!dti)
        return std::unexpected("upload: a dataset needs a tensor volume");
    GpuDataset d;
    d.dti_source = dti;
    d.mri_source = mri;
    d.mri_format = mri_format;
    auto t = upload(*dti, precision);
    if (!t)
        return std::unexpected(t.error());
    d.tensors[precision_index(precision)] = std::move(*t);
    if (mri) {
        auto m = upload(*mri, mri_format);
        if (!m)
            return std::unexpected(m.error());
        d.mri = std::move(*m);
    }
    return d;
}

std::expected<GpuTensorVolume, std::string> Renderer::upload_eigensystems(
    const TensorVolume& v, TensorPrecision precision) const {
    const std::size_t n = v.grid.voxel_count();
    if (v.components.size() != n * 6)
        return std::unexpected("eigensystems: tensor component count does not match the grid");
    float scale = 0.0f;
    for (std::size_t i = 0; i < n; ++i) {
        const Tensor6<float> t = v.at(i);
        if (all_finite(t))
            scale = std::max(scale, max_abs_component(t));
    }
    const double inv = scale > 0.0f ? 1.0 / scale : 0.0;
    std::vector<float> a(n * 4, 0.0f), b(n * 2, 0.0f);
    for (std::size_t i = 0; i < n; ++i) {
        const Tensor6<float> f = v.at(i);
        a[i * 4] = 1.0f;  // zero and non-finite: e1 = +x, eigenvalues 0
        if (!all_finite(f))
            continue;
        const Tensor6<double> t{f.xx * inv, f.xy * inv, f.xz * inv,
                                f.yy * inv, f.yz * inv, f.zz * inv};
        const auto e = eigen_robust(t);
        if (!e.valid)
            continue;
        for (int c = 0; c < 3; ++c)
            a[i * 4 + c] = static_cast<float>(e.e1[c]);
        a[i * 4 + 3] = static_cast<float>(e.values.x);
        b[i * 2] = static_cast<float>(e.values.y);
        b[i * 2 + 1] = static_cast<float>(e.values.z);
    }
    GpuTensorVolume g;
    g.grid = v.grid;
    g.scale = scale;
    g.precision = precision;
    const bool half = precision == TensorPrecision::fp16;
    g.a = make_volume_texture(v.grid.dims, half ? GL_RGBA16F : GL_RGBA32F, GL_RGBA, GL_FLOAT,
                              a.data());
    g.b = make_volume_texture(v.grid.dims, half ? GL_RG16F : GL_RG32F, GL_RG, GL_FLOAT, b.data());
    if (auto e = check("uploading the eigensystem textures"); !e)
        return std::unexpected(e.error());
    return g;
}

namespace {

/// The values of a curve on the table's lattice over its own x range.
void bake_curve(const protocol::Curve& c, float* row, glm::vec2& domain) {
    const float x0 = c.points.empty() ? 0.0f : c.points.front().x;
    const float x1 = c.points.empty() ? 0.0f : c.points.back().x;
    domain = {x0, x1 > x0 ? 1.0f / (x1 - x0) : 0.0f};
    for (int k = 0; k < kTf1dSize; ++k) {
        const double x = x0 + (x1 - x0) * static_cast<double>(k) / (kTf1dSize - 1);
        row[k] = static_cast<float>(c.eval(x));
    }
}

void bake_2d(const protocol::Tf2d& t, float* layer, glm::vec4& domain) {
    const float x0 = t.x.empty() ? 0.0f : t.x.front(), x1 = t.x.empty() ? 0.0f : t.x.back();
    const float y0 = t.y.empty() ? 0.0f : t.y.front(), y1 = t.y.empty() ? 0.0f : t.y.back();
    domain = {x0, x1 > x0 ? 1.0f / (x1 - x0) : 0.0f, y0, y1 > y0 ? 1.0f / (y1 - y0) : 0.0f};
    for (int j = 0; j < kTf2dSize; ++j) {
        const double y = y0 + (y1 - y0) * static_cast<double>(j) / (kTf2dSize - 1);
        for (int i = 0; i < kTf2dSize; ++i) {
            const double x = x0 + (x1 - x0) * static_cast<double>(i) / (kTf2dSize - 1);
            layer[j * kTf2dSize + i] = static_cast<float>(t.eval(x, y));
        }
    }
}

const protocol::Curve kOne{{{0.0f, 1.0f}}};

}  // namespace

std::expected<void, std::string> Renderer::bake_tables(const Scene& s) {
    const protocol::Curve& dti_out = s.dti.transfer.opacity;
    const protocol::Curve& dti_in = s.lens.dti_transfer ? s.lens.dti_transfer->opacity : dti_out;
    const protocol::Curve& bright = s.dti.transfer.brightness ? *s.dti.transfer.brightness : kOne;
    const protocol::Curve& mri_out = s.mri.transfer.opacity;
    const protocol::Curve& mri_in = s.lens.mri_transfer ? s.lens.mri_transfer->opacity : mri_out;
    std::array<const protocol::Curve*, kTfRows> rows{};
    rows[kRowDtiOut] = &dti_out;
    rows[kRowDtiIn] = &dti_in;
    rows[kRowDtiBrightness] = &bright;
    rows[kRowMriOut] = &mri_out;
    rows[kRowMriIn] = &mri_in;
    bool same = tf1d_bakes_ > 0;
    for (int r = 0; r < kTfRows; ++r)
        same = same && *rows[r] == baked_rows_[r];
    if (!same) {
        std::vector<float> table(static_cast<std::size_t>(kTf1dSize) * kTfRows);
        for (int r = 0; r < kTfRows; ++r)
            bake_curve(*rows[r], &table[static_cast<std::size_t>(r) * kTf1dSize], tf_domain_[r]);
        if (!tf1d_) {
            tf1d_ = make_texture(GL_TEXTURE_2D);
            glTextureStorage2D(tf1d_.name(), 1, GL_R32F, kTf1dSize, kTfRows);
            glTextureParameteri(tf1d_.name(), GL_TEXTURE_MIN_FILTER, GL_LINEAR);
            glTextureParameteri(tf1d_.name(), GL_TEXTURE_MAG_FILTER, GL_LINEAR);
            glTextureParameteri(tf1d_.name(), GL_TEXTURE_WRAP_S, GL_CLAMP_TO_EDGE);
            glTextureParameteri(tf1d_.name(), GL_TEXTURE_WRAP_T, GL_CLAMP_TO_EDGE);
        }
        glPixelStorei(GL_UNPACK_ALIGNMENT, 1);
        glTextureSubImage2D(tf1d_.name(), 0, 0, 0, kTf1dSize, kTfRows, GL_RED, GL_FLOAT,
                            table.data());
        for (int r = 0; r < kTfRows; ++r)
            baked_rows_[r] = *rows[r];
        ++tf1d_bakes_;
    }
    const bool needs_2d = s.mri.enabled && s.mri.kind != protocol::MriTransferKind::value;
    if (needs_2d) {
        const protocol::Tf2d& out = s.mri.transfer2d;
        const protocol::Tf2d& in = s.lens.mri_transfer2d ? *s.lens.mri_transfer2d : out;
        if (tf2d_bakes_ == 0 || !(out == baked_2d_[0]) || !(in == baked_2d_[1])) {
            const std::size_t layer = static_cast<std::size_t>(kTf2dSize) * kTf2dSize;
            std::vector<float> table(layer * 2);
            bake_2d(out, table.data(), tf2d_domain_[0]);
            bake_2d(in, table.data() + layer, tf2d_domain_[1]);
            if (!tf2d_) {
                tf2d_ = make_texture(GL_TEXTURE_2D_ARRAY);
                glTextureStorage3D(tf2d_.name(), 1, GL_R32F, kTf2dSize, kTf2dSize, 2);
                glTextureParameteri(tf2d_.name(), GL_TEXTURE_MIN_FILTER, GL_LINEAR);
                glTextureParameteri(tf2d_.name(), GL_TEXTURE_MAG_FILTER, GL_LINEAR);
                glTextureParameteri(tf2d_.name(), GL_TEXTURE_WRAP_S, GL_CLAMP_TO_EDGE);
                glTextureParameteri(tf2d_.name(), GL_TEXTURE_WRAP_T, GL_CLAMP_TO_EDGE);
            }
            glPixelStorei(GL_UNPACK_ALIGNMENT, 1);
            glTextureSubImage3D(tf2d_.name(), 0, 0, 0, 0, kTf2dSize, kTf2dSize, 2, GL_RED, GL_FLOAT,
                                table.data());
            // Cell maxima for the occupancy builder (TF2D_MAX_CELL in occupancy.comp).
            constexpr int kCell = 8, kCells = kTf2dSize / kCell;
            std::vector<float> maxima(static_cast<std::size_t>(kCells) * kCells * 2, 0.0f);
            for (std::size_t l = 0; l < 2; ++l) {
                for (int j = 0; j < kTf2dSize; ++j) {
                    for (int i = 0; i < kTf2dSize; ++i) {
                        const std::size_t cell =
                            (l * kCells + static_cast<std::size_t>(j / kCell)) * kCells +
                            static_cast<std::size_t>(i / kCell);
                        const float v = table[l * layer + static_cast<std::size_t>(j) * kTf2dSize +
                                              static_cast<std::size_t>(i)];
                        maxima[cell] = std::max(maxima[cell], v);
                    }
                }
            }
            if (!tf2d_max_) {
                tf2d_max_ = make_texture(GL_TEXTURE_2D_ARRAY);
                glTextureStorage3D(tf2d_max_.name(), 1, GL_R32F, kCells, kCells, 2);
                glTextureParameteri(tf2d_max_.name(), GL_TEXTURE_MIN_FILTER, GL_NEAREST);
                glTextureParameteri(tf2d_max_.name(), GL_TEXTURE_MAG_FILTER, GL_NEAREST);
            }
            glTextureSubImage3D(tf2d_max_.name(), 0, 0, 0, 0, kCells, kCells, 2, GL_RED, GL_FLOAT,
                                maxima.data());
            baked_2d_ = {out, in};
            ++tf2d_bakes_;
        }
    }
    return check("baking the transfer-function tables");
}

namespace {

GpuOccupancy make_occupancy(const BlockBounds& b) {
    GpuOccupancy o;
    o.blocks = b.blocks;
    o.bounds = make_texture(GL_TEXTURE_3D);
    glTextureStorage3D(o.bounds.name(), 1, GL_RGBA32F, b.blocks.x, b.blocks.y, b.blocks.z);
    glPixelStorei(GL_UNPACK_ALIGNMENT, 1);
    glTextureSubImage3D(o.bounds.name(), 0, 0, 0, 0, b.blocks.x, b.blocks.y, b.blocks.z, GL_RGBA,
                        GL_FLOAT, b.values.data());
    o.grid = make_texture(GL_TEXTURE_3D);
    glTextureStorage3D(o.grid.name(), 1, GL_R8UI, b.blocks.x, b.blocks.y, b.blocks.z);
    for (GLuint t : {o.bounds.name(), o.grid.name()}) {
        glTextureParameteri(t, GL_TEXTURE_MIN_FILTER, GL_NEAREST);
        glTextureParameteri(t, GL_TEXTURE_MAG_FILTER, GL_NEAREST);
    }
    return o;
}

}  // namespace

std::expected<GLuint, std::string> Renderer::occupancy_program(int kind) {
    // One per KIND (0..3): bounded by construction, so outside the variant cache's bounds.
    if (auto it = occupancy_programs_.find(kind); it != occupancy_programs_.end())
        return it->second.name();
    std::vector<ShaderDefine> defs = interface_defines();
    defs.push_back({"KIND", std::to_string(kind)});
    auto src = assemble_shader(*library_, "occupancy.comp", defs);
    if (!src)
        return std::unexpected(src.error());
    auto shader = compile_shader(GL_COMPUTE_SHADER, *src);
    if (!shader)
        return std::unexpected("compiling occupancy.comp failed:\n" + shader.error());
    Program p = make_program();
    glAttachShader(p.name(), shader->name());
    glLinkProgram(p.name());
    GLint ok = GL_FALSE;
    glGetProgramiv(p.name(), GL_LINK_STATUS, &ok);
    glDetachShader(p.name(), shader->name());
    if (ok != GL_TRUE)
        return std::unexpected("linking occupancy.comp failed");
    return occupancy_programs_.emplace(kind, std::move(p)).first->second.name();
}

std::expected<void, std::string> Renderer::ensure_occupancy(GpuDataset& d, const Scene& s, bool dti,
                                                            bool mri) {
    auto build = [&](GpuOccupancy& o, const OccupancyKey& key) -> std::expected<void, std::string> {
        if (o.built_for == key)
            return {};
        auto p = occupancy_program(key.kind);
        if (!p)
            return std::unexpected(p.error());
        glUseProgram(*p);
        glBindTextureUnit(occ_unit::bounds, o.bounds.name());
        glBindTextureUnit(unit::tf1d, tf1d_.name());
        if (tf2d_) {
            glBindTextureUnit(unit::tf2d, tf2d_.name());
            glBindTextureUnit(occ_unit::tf2d_max, tf2d_max_.name());
        }
        glBindImageTexture(occ_unit::grid_image, o.grid.name(), 0, GL_TRUE, 0, GL_WRITE_ONLY,
                           GL_R8UI);
        const GLint dom = glGetUniformLocation(*p, "u_tf_domain");
        if (dom >= 0)
            glProgramUniform2fv(*p, dom, kTfRows, glm::value_ptr(tf_domain_[0]));
        const GLint dom2 = glGetUniformLocation(*p, "u_tf2d_domain");
        if (dom2 >= 0)
            glProgramUniform4fv(*p, dom2, 2, glm::value_ptr(tf2d_domain_[0]));
        glProgramUniform2i(*p, glGetUniformLocation(*p, "u_rows"), key.rows.x, key.rows.y);
        glProgramUniform1i(*p, glGetUniformLocation(*p, "u_layers"), key.layers);
        glProgramUniform1f(*p, glGetUniformLocation(*p, "u_weight"), key.weight);
        glProgramUniform1f(*p, glGetUniformLocation(*p, "u_fa_clip"), key.fa_clip);
        glDispatchCompute((o.blocks.x + 3) / 4, (o.blocks.y + 3) / 4, (o.blocks.z + 3) / 4);
        glMemoryBarrier(GL_TEXTURE_FETCH_BARRIER_BIT | GL_SHADER_IMAGE_ACCESS_BARRIER_BIT);
        o.built_for = key;
        return check("building an occupancy grid");
    };
    const bool lens = s.lens.enabled;
    if (dti) {
        auto it = d.dti_occupancy.find(s.dti.measure);
        if (it == d.dti_occupancy.end()) {
            const BlockBounds b = dti_block_bounds(*d.dti_source, s.dti.measure, kOccupancyBlock);
            it = d.dti_occupancy.emplace(s.dti.measure, make_occupancy(b)).first;
        }
        const float w = std::max(s.dti.weight, lens ? s.lens.dti_weight : 0.0f);
        const glm::ivec2 rows(0, lens ? 1 : 0);
        if (auto e = build(it->second, {tf1d_bakes_, 0, rows, 1, w, s.dti.fa_clip}); !e)
            return e;
    }
    if (mri && d.mri_source) {
        if (!d.mri_occupancy)
            d.mri_occupancy = make_occupancy(mri_block_bounds(*d.mri_source, kOccupancyBlock));
        const int kind = 1 + static_cast<int>(s.mri.kind);
        const float w = std::max(s.mri.weight, lens ? s.lens.mri_weight : 0.0f);
        const glm::ivec2 rows(3, lens ? 4 : 3);
        const std::uint64_t tables = kind == 1 ? tf1d_bakes_ : tf2d_bakes_;
        if (auto e = build(*d.mri_occupancy, {tables, kind, rows, lens ? 2 : 1, w, 0.0f}); !e)
            return e;
    }
    return {};
}

bool Renderer::Targets::use(int w, int h) {
    if (now.fbo && now.w == w && now.h == h)
        return true;
    std::swap(now, spare);
    if (now.fbo && now.w == w && now.h == h)
        return true;
    now = Target{};  // the size before stays as the spare
    return false;
}

std::expected<void, std::string> Renderer::ensure_targets(int w, int h, int fw, int fh,
                                                          bool first_pass) {
    auto make = [](Target& t, int width, int height) -> std::expected<void, std::string> {
        t.fbo = make_framebuffer();
        t.colour = make_renderbuffer();
        glNamedRenderbufferStorage(t.colour.name(), GL_RGBA8, width, height);
        glNamedFramebufferRenderbuffer(t.fbo.name(), GL_COLOR_ATTACHMENT0, GL_RENDERBUFFER,
                                       t.colour.name());
        const GLenum status = glCheckNamedFramebufferStatus(t.fbo.name(), GL_FRAMEBUFFER);
        if (status != GL_FRAMEBUFFER_COMPLETE) {
            t = Target{};
            return std::unexpected(
                fmt::format("framebuffer {}x{} incomplete: 0x{:04x}", width, height, status));
        }
        t.w = width;
        t.h = height;
        return {};
    };
    if (!image_.use(w, h)) {
        if (auto e = make(image_.now, w, h); !e)
            return e;
    }
    if ((w != fw || h != fh) && !full_.use(fw, fh)) {
        if (auto e = make(full_.now, fw, fh); !e)
            return e;
    }
    if (first_pass && !first_.use(w, h)) {
        Target& t = first_.now;
        t.fbo = make_framebuffer();
        t.texture = make_texture(GL_TEXTURE_2D);
        glTextureStorage2D(t.texture.name(), 1, GL_RGBA32F, w, h);
        glTextureParameteri(t.texture.name(), GL_TEXTURE_MIN_FILTER, GL_NEAREST);
        glTextureParameteri(t.texture.name(), GL_TEXTURE_MAG_FILTER, GL_NEAREST);
        glNamedFramebufferTexture(t.fbo.name(), GL_COLOR_ATTACHMENT0, t.texture.name(), 0);
        const GLenum status = glCheckNamedFramebufferStatus(t.fbo.name(), GL_FRAMEBUFFER);
        if (status != GL_FRAMEBUFFER_COMPLETE) {
            t = Target{};
            return std::unexpected(fmt::format("float framebuffer incomplete: 0x{:04x}", status));
        }
        t.w = w;
        t.h = h;
    }
    return check("creating the framebuffers");
}

void Renderer::draw_pass(const Variant& drawn) {
    auto it = programs_.find(drawn.key());
    if (it == programs_.end() || it->second.drawn) {
        glDrawArrays(GL_TRIANGLES, 0, 3);
        return;
    }
    // A variant's first draw: where llvmpipe generates its machine code (the draw call returns
    // once the triangle is binned; the rasterisation runs at glFinish).
    const auto t0 = std::chrono::steady_clock::now();
    glDrawArrays(GL_TRIANGLES, 0, 3);
    const double ms = ms_since(t0);
    CachedProgram& c = it->second;
    c.drawn = true;
    stats_.first_draw_ms += ms;
    if (c.warmed_ms <= 0.0 || !async_active_)
        return;
    // Prepared by the compile thread: the code should have come from the driver's cache.
    if (ms > std::max(100.0, 0.25 * c.warmed_ms)) {
        ++stats_.warm_handoff_misses;
        if (++handoff_misses_in_a_row_ >= 2) {
            async_active_ = false;
            log_warn(
                "program variants are compiled on the render thread from now on: the compile "
                "thread's work does not reach it (a prepared variant's first draw took {:.0f} ms; "
                "the driver's shader cache may be off)",
                ms);
        }
    } else {
        handoff_misses_in_a_row_ = 0;
    }
}

std::expected<Image, std::string> Renderer::render(
    GpuDataset& d, const Scene& s, const protocol::Camera& camera, FrameTimings* timings,
    const std::optional<std::array<int, 4>>& region) {
    const auto t_prepare = std::chrono::steady_clock::now();
    frame_start_ = use_clock_ + 1;  // what this frame looks up is not evicted while it lasts
    take_warmed();
    if (timings)
        timings->deferred = false;
    const int fw = s.viewport.width, fh = s.viewport.height;
    const float scale = std::clamp(s.quality.resolution_scale, protocol::kMinResolutionScale, 1.0f);
    const int w = std::max(1, static_cast<int>(std::floor(fw * scale)));
    const int h = std::max(1, static_cast<int>(std::floor(fh * scale)));
    if (region) {
        const auto [rx, ry, rw, rh] = *region;
        if (w != fw || h != fh)
            return std::unexpected("a region of a frame is rendered only at resolution_scale 1");
        if (rx < 0 || ry < 0 || rw < 1 || rh < 1 || rx + rw > fw || ry + rh > fh)
            return std::unexpected(fmt::format("region {},{} {}x{} is not inside the {}x{} frame",
                                               rx, ry, rw, rh, fw, fh));
    }
    const bool has_mri = d.mri_source != nullptr;
    const Variant base = variant_for(s, has_mri);
    const bool importance =
        s.compositing == protocol::Compositing::importance && base.layer_dti && base.layer_mri;
    const protocol::SceneNeeds needs = protocol::scene_needs(s, has_mri);
    const std::size_t pi = precision_index(s.quality.precision);

    // Resources this scene needs that are not resident yet.
    const GpuTensorVolume* tensors = nullptr;
    if (needs.tensors) {
        auto& slot = base.solver == 2 ? d.eigen[pi] : d.tensors[pi];
        if (!slot) {
            auto t = base.solver == 2 ? upload_eigensystems(*d.dti_source, s.quality.precision)
                                      : upload(*d.dti_source, s.quality.precision);
            if (!t)
                return std::unexpected(t.error());
            slot = std::move(*t);
        }
        tensors = &*slot;
    }
    if (base.layer_mri) {
        if (!d.mri) {
            auto m = upload(*d.mri_source, d.mri_format);
            if (!m)
                return std::unexpected(m.error());
            d.mri = std::move(*m);
        }
        if (needs.gradients) {
            if (auto e = ensure_gradients(*d.mri, *d.mri_source); !e)
                return std::unexpected(e.error());
        }
    }
    if (auto e = bake_tables(s); !e)
        return std::unexpected(e.error());
    if (base.ess) {
        if (auto e = ensure_occupancy(d, s, base.layer_dti, base.layer_mri); !e)
            return std::unexpected(e.error());
    }
    std::vector<Variant> passes;
    if (importance) {
        Variant a = base, b = base;
        a.pass = 1;
        b.pass = 2;
        passes = {a, b};
    } else {
        passes = {base};
    }
    // Per pass: the program, the variant it is (a broader one while the exact one is being
    // prepared) and what to hand the compile thread once the pass's textures are bound.
    std::vector<GLuint> programs;
    std::vector<Variant> drawn(passes.size());
    std::vector<std::vector<WarmRequest>> to_warm(passes.size());
    // Deferring needs timings to say so; the warm-up render at upload passes none.
    const bool defer = config_.defer_new_variants && timings != nullptr;
    for (std::size_t k = 0; k < passes.size(); ++k) {
        auto p = program_for(passes[k], &drawn[k], &to_warm[k], defer);
        if (!p)
            return std::unexpected(p.error());
        programs.push_back(*p);
    }
    if (auto e = ensure_targets(w, h, fw, fh, importance); !e)
        return std::unexpected(e.error());
    const double prepare_ms = ms_since(t_prepare);

    const auto t0 = std::chrono::steady_clock::now();
    const CameraModel cam = make_camera(camera, w, h);
    const glm::mat4 inv_vp(cam.inverse_view_projection);
    const Grid& dti_grid = d.dti_source->grid;
    const glm::dvec3 sp = dti_grid.spacing();
    const double ref_step = std::min({sp.x, sp.y, sp.z});
    // Samples per voxel of the tensor grid when the DTI layer is active, else of the MRI grid.
    double grid_step = ref_step;
    if (!base.layer_dti && base.layer_mri) {
        const glm::dvec3 ms = d.mri_source->grid.spacing();
        grid_step = std::min({ms.x, ms.y, ms.z});
    }
    const float step = static_cast<float>(grid_step / s.quality.samples_per_voxel);

    glDisable(GL_DEPTH_TEST);
    glDisable(GL_BLEND);
    // A pass's textures, framebuffer and the uniforms that go with them (none for p = 0: the
    // bindings alone, for the compile thread's copy of the draw state).
    const auto bind_pass = [&](std::size_t k, GLuint p, const RaycastUniforms& u) {
        auto loc = [&u](RaycastUniform which) { return u[which]; };
        if (tensors) {
            glBindTextureUnit(unit::tensor_a, tensors->a.name());
            glBindTextureUnit(unit::tensor_b, tensors->b.name());
        }
        if (base.layer_mri && d.mri) {
            const GpuScalarVolume& m = *d.mri;
            glBindTextureUnit(unit::mri, m.values.name());
            if (m.gradient)
                glBindTextureUnit(unit::mri_gradient, m.gradient.name());
            if (p) {
                const glm::mat4 mw2t(m.grid.world_to_texture());
                glProgramUniformMatrix4fv(p, loc(RaycastUniform::mri_world_to_tex), 1, GL_FALSE,
                                          glm::value_ptr(mw2t));
                glProgramUniform2f(p, loc(RaycastUniform::mri_norm),
                                   (m.offset - m.min_value) / m.range, m.scale / m.range);
            }
            if (d.mri_occupancy) {
                glBindTextureUnit(unit::mri_occupancy, d.mri_occupancy->grid.name());
                const glm::vec3 bpt = glm::vec3(m.grid.dims) / static_cast<float>(kOccupancyBlock);
                if (p)
                    glProgramUniform3f(p, loc(RaycastUniform::mri_blocks_per_tex), bpt.x, bpt.y,
                                       bpt.z);
            }
        }
        glBindTextureUnit(unit::tf1d, tf1d_.name());
        if (tf2d_)
            glBindTextureUnit(unit::tf2d, tf2d_.name());
        if (base.ess && d.dti_occupancy.count(s.dti.measure)) {
            const GpuOccupancy& o = d.dti_occupancy.at(s.dti.measure);
            glBindTextureUnit(unit::dti_occupancy, o.grid.name());
            const glm::vec3 bpt = glm::vec3(dti_grid.dims) / static_cast<float>(kOccupancyBlock);
            if (p)
                glProgramUniform3f(p, loc(RaycastUniform::dti_blocks_per_tex), bpt.x, bpt.y, bpt.z);
        }
        if (passes[k].pass == 1) {
            glBindFramebuffer(GL_FRAMEBUFFER, first_.now.fbo.name());
        } else {
            glBindFramebuffer(GL_FRAMEBUFFER, image_.now.fbo.name());
            if (passes[k].pass == 2)
                glBindTextureUnit(unit::first_pass, first_.now.texture.name());
        }
        glViewport(0, 0, w, h);
    };
    // Hands the compile thread pass k's variants with the draw state bound now; whether the
    // pass's own variant is with the thread.
    const auto submit_pass_warms = [&](std::size_t k) {
        const DrawState state =
            capture_draw_state(unit::count, passes[k].pass == 1 ? GL_RGBA32F : GL_RGBA8);
        const std::string key = passes[k].key();
        bool queued = false;
        for (const WarmRequest& request : to_warm[k]) {
            if (submit_warm(request, state) && request.variant.key() == key)
                queued = true;
        }
        to_warm[k].clear();
        return queued;
    };
    if (std::find(programs.begin(), programs.end(), 0u) != programs.end()) {
        // Deferred (RendererConfig::defer_new_variants): a pass whose variant nothing cached
        // can draw goes to the compile thread with this frame's draw state, and the frame is
        // not drawn. Compiled here if the thread cannot take it or has had it for too long.
        bool waiting = false;
        const auto now = std::chrono::steady_clock::now();
        for (std::size_t k = 0; k < passes.size(); ++k) {
            if (programs[k] != 0)
                continue;
            bind_pass(k, 0, uniforms_of(0));
            const bool queued = submit_pass_warms(k);
            const auto since = deferred_since_.try_emplace(passes[k].key(), now).first->second;
            if (queued && now - since < kMaxDeferral) {
                waiting = true;
                continue;
            }
            auto p = compile_variant(passes[k]);
            if (!p)
                return std::unexpected(p.error());
            programs[k] = *p;
            drawn[k] = passes[k];
        }
        if (waiting) {
            // What an earlier pass compiled stays cached; nothing is drawn.
            ++stats_.deferred_frames;
            timings->deferred = true;
            timings->prepare_ms = ms_since(t_prepare);
            return Image{};
        }
    }
    if (region) {
        // Rows are stored top first, so the region's rows are the framebuffer's rows.
        glEnable(GL_SCISSOR_TEST);
        glScissor((*region)[0], (*region)[1], (*region)[2], (*region)[3]);
    }
    glBindVertexArray(empty_vao_.name());
    for (std::size_t k = 0; k < passes.size(); ++k) {
        const GLuint p = programs[k];
        const RaycastUniforms& uniforms = uniforms_of(p);  // looked up once per pass
        auto loc = [&uniforms](RaycastUniform which) { return uniforms[which]; };
        glUseProgram(p);
        glProgramUniformMatrix4fv(p, loc(RaycastUniform::inv_view_proj), 1, GL_FALSE,
                                  glm::value_ptr(inv_vp));
        glProgramUniform3f(p, loc(RaycastUniform::eye), static_cast<float>(cam.eye.x),
                           static_cast<float>(cam.eye.y), static_cast<float>(cam.eye.z));
        glProgramUniform2f(p, loc(RaycastUniform::viewport), static_cast<float>(w),
                           static_cast<float>(h));
        const glm::mat4 dw2t(dti_grid.world_to_texture());
        glProgramUniformMatrix4fv(p, loc(RaycastUniform::dti_world_to_tex), 1, GL_FALSE,
                                  glm::value_ptr(dw2t));
        glProgramUniform1f(p, loc(RaycastUniform::step_mm), step);
        glProgramUniform1f(p, loc(RaycastUniform::ref_step_mm), static_cast<float>(ref_step));
        glProgramUniform4f(p, loc(RaycastUniform::background), s.background[0], s.background[1],
                           s.background[2], s.background[3]);
        glProgramUniform1f(p, loc(RaycastUniform::termination), s.quality.termination);
        glProgramUniform1f(p, loc(RaycastUniform::tensor_scale), tensors ? tensors->scale : 1.0f);
        glProgramUniform2f(p, loc(RaycastUniform::weights_out), s.dti.weight, s.mri.weight);
        glProgramUniform2f(p, loc(RaycastUniform::weights_in), s.lens.dti_weight,
                           s.lens.mri_weight);
        glProgramUniform1f(p, loc(RaycastUniform::context), s.dti.context);
        // 0 where the scene clips nothing: a broader variant's FA clip then removes nothing.
        glProgramUniform1f(p, loc(RaycastUniform::fa_clip), base.fa_clip ? s.dti.fa_clip : 0.0f);
        glProgramUniform2fv(p, loc(RaycastUniform::tf_domain), kTfRows,
                            glm::value_ptr(tf_domain_[0]));
        glProgramUniform4fv(p, loc(RaycastUniform::tf2d_domain), 2,
                            glm::value_ptr(tf2d_domain_[0]));
        std::array<glm::vec3, protocol::kMaxFilters> dirs{};
        // Slots beyond the scene's filters hold a no-op (read by a broader variant only): a
        // hide filter whose cut-off cosine (2) no direction reaches, so its weight is 0.
        std::array<glm::vec4, protocol::kMaxFilters> pars{};
        pars.fill(glm::vec4(2.0f, 1.0f, 0.0f, 1.0f));
        for (std::size_t f = 0; f < s.dti.filters.size() && f < dirs.size(); ++f) {
            const auto& flt = s.dti.filters[f];
            const float cut = std::cos(glm::radians(flt.cutoff_deg));
            dirs[f] = glm::normalize(flt.direction);
            pars[f] = {cut, std::max(flt.sharpness, 1e-6f) * (1.0f - cut),
                       flt.kind == protocol::SmoothStepKind::degree9 ? 1.0f : 0.0f,
                       (flt.hide ? 1.0f : 0.0f) + (flt.mirrored ? 2.0f : 0.0f)};
        }
        glProgramUniform3fv(p, loc(RaycastUniform::filter_dir), static_cast<GLsizei>(dirs.size()),
                            glm::value_ptr(dirs[0]));
        glProgramUniform4fv(p, loc(RaycastUniform::filter_par), static_cast<GLsizei>(pars.size()),
                            glm::value_ptr(pars[0]));
        // Likewise for planes: a zero normal with a positive offset removes nothing.
        std::array<glm::vec4, protocol::kMaxClipPlanes> clips{};
        clips.fill(glm::vec4(0.0f, 0.0f, 0.0f, 1.0f));
        for (std::size_t c = 0; c < s.clip_planes.size() && c < clips.size(); ++c)
            clips[c] =
                glm::vec4(glm::normalize(s.clip_planes[c].normal), s.clip_planes[c].offset_mm);
        glProgramUniform4fv(p, loc(RaycastUniform::clip), static_cast<GLsizei>(clips.size()),
                            glm::value_ptr(clips[0]));
        glProgramUniform4f(p, loc(RaycastUniform::lens), s.lens.centre.x * static_cast<float>(w),
                           s.lens.centre.y * static_cast<float>(h), s.lens.radius, s.lens.edge);
        glProgramUniform1f(p, loc(RaycastUniform::contour_exponent), s.lens.contour_exponent);
        const auto& sh = s.mri.shading;
        glProgramUniform4f(p, loc(RaycastUniform::material), sh.ambient, sh.diffuse, sh.specular,
                           sh.shininess);
        const glm::vec3 light =
            glm::length(sh.light_dir) > 0.0f ? glm::normalize(sh.light_dir) : glm::vec3(0, 0, 1);
        glProgramUniform3f(p, loc(RaycastUniform::light_dir), light.x, light.y, light.z);
        glProgramUniform1i(p, loc(RaycastUniform::headlight), sh.headlight ? 1 : 0);
        glProgramUniform1f(p, loc(RaycastUniform::importance_strength), s.importance_strength);
        bind_pass(k, p, uniforms);
        if (!to_warm[k].empty())
            submit_pass_warms(k);
        draw_pass(drawn[k]);
        if (passes[k].pass == 1)
            glMemoryBarrier(GL_TEXTURE_FETCH_BARRIER_BIT);
    }
    if (region)
        glDisable(GL_SCISSOR_TEST);
    GLuint read_fbo = image_.now.fbo.name();
    if (w != fw || h != fh) {
        glBlitNamedFramebuffer(image_.now.fbo.name(), full_.now.fbo.name(), 0, 0, w, h, 0, 0, fw,
                               fh, GL_COLOR_BUFFER_BIT, GL_LINEAR);
        read_fbo = full_.now.fbo.name();
    }
    glFinish();
    if (auto e = check("the ray-casting draw"); !e)
        return std::unexpected(e.error());
    const double render_ms = ms_since(t0);

    const auto t1 = std::chrono::steady_clock::now();
    auto img = region ? read_region(read_fbo, *region) : read_pixels(read_fbo, fw, fh, readback_);
    if (!img)
        return std::unexpected(img.error());
    if (timings) {
        timings->prepare_ms = prepare_ms;
        timings->render_ms = render_ms;
        timings->readback_ms = ms_since(t1);
    }
    return img;
}

std::string_view to_string(Readback r) {
    return r == Readback::sync ? "sync" : "pbo";
}

namespace {

struct FenceDeleter {
    void operator()(GLsync s) const noexcept { glDeleteSync(s); }
};
using Fence = std::unique_ptr<std::remove_pointer_t<GLsync>, FenceDeleter>;

/// How long a readback waits for its fence before giving up.
constexpr GLuint64 kFenceTimeoutNs = GLuint64{10'000'000'000};

}  // namespace

std::expected<Image, std::string> Renderer::read_region(GLuint framebuffer,
                                                        const std::array<int, 4>& region) {
    Image img;
    img.width = region[2];
    img.height = region[3];
    img.rgba.resize(static_cast<std::size_t>(img.width) * static_cast<std::size_t>(img.height) * 4);
    glBindFramebuffer(GL_FRAMEBUFFER, framebuffer);
    glPixelStorei(GL_PACK_ALIGNMENT, 1);
    glBindBuffer(GL_PIXEL_PACK_BUFFER, 0);
    glReadPixels(region[0], region[1], region[2], region[3], GL_RGBA, GL_UNSIGNED_BYTE,
                 img.rgba.data());
    auto done = check("glReadPixels of a region");
    glBindFramebuffer(GL_FRAMEBUFFER, 0);
    if (!done)
        return std::unexpected(done.error());
    return img;
}

std::expected<Image, std::string> Renderer::read_pixels(GLuint framebuffer, int width, int height,
                                                        Readback mode) {
    Image img;
    img.width = width;
    img.height = height;
    img.rgba.resize(static_cast<std::size_t>(width) * static_cast<std::size_t>(height) * 4);
    glBindFramebuffer(GL_FRAMEBUFFER, framebuffer);
    glPixelStorei(GL_PACK_ALIGNMENT, 1);
    std::expected<void, std::string> done;
    if (mode == Readback::pbo) {
        done = read_through_pbo(width, height, img.rgba.data());
    } else {
        glBindBuffer(GL_PIXEL_PACK_BUFFER, 0);  // a bound pack buffer would take the pixels
        glReadPixels(0, 0, width, height, GL_RGBA, GL_UNSIGNED_BYTE, img.rgba.data());
        done = check("glReadPixels");
    }
    glBindFramebuffer(GL_FRAMEBUFFER, 0);
    if (!done)
        return std::unexpected(done.error());
    return img;
}

std::expected<void, std::string> Renderer::read_through_pbo(int w, int h, std::uint8_t* out) {
    const std::size_t bytes = static_cast<std::size_t>(w) * static_cast<std::size_t>(h) * 4;
    if (!pack_buffer_ || w != pack_w_ || h != pack_h_) {
        pack_w_ = pack_h_ = 0;
        pack_buffer_ = make_buffer();
        // Read back by the CPU only: client storage is the hint for memory on the host side.
        glNamedBufferStorage(pack_buffer_.name(), static_cast<GLsizeiptr>(bytes), nullptr,
                             GL_MAP_READ_BIT | GL_CLIENT_STORAGE_BIT);
        if (auto e = check("allocating the pixel pack buffer"); !e) {
            pack_buffer_.reset();
            return e;
        }
        pack_w_ = w;
        pack_h_ = h;
    }
    glBindBuffer(GL_PIXEL_PACK_BUFFER, pack_buffer_.name());
    glReadPixels(0, 0, w, h, GL_RGBA, GL_UNSIGNED_BYTE, nullptr);
    const Fence fence(glFenceSync(GL_SYNC_GPU_COMMANDS_COMPLETE, 0));
    // Unbound at once: any other glReadPixels would otherwise write into the buffer.
    glBindBuffer(GL_PIXEL_PACK_BUFFER, 0);
    if (auto e = check("glReadPixels into the pixel pack buffer"); !e)
        return e;
    if (!fence)
        return std::unexpected("glFenceSync after the readback gave no fence");
    const GLenum waited =
        glClientWaitSync(fence.get(), GL_SYNC_FLUSH_COMMANDS_BIT, kFenceTimeoutNs);
    if (waited == GL_TIMEOUT_EXPIRED)
        return std::unexpected("the readback fence was not signalled within 10 s");
    if (waited != GL_ALREADY_SIGNALED && waited != GL_CONDITION_SATISFIED) {
        auto e = check("glClientWaitSync");
        return std::unexpected(e ? fmt::format("glClientWaitSync failed: 0x{:04x}", waited)
                                 : e.error());
    }
    const void* mapped = glMapNamedBufferRange(pack_buffer_.name(), 0,
                                               static_cast<GLsizeiptr>(bytes), GL_MAP_READ_BIT);
    if (!mapped) {
        auto e = check("glMapNamedBufferRange");
        return std::unexpected(e ? "glMapNamedBufferRange gave no pointer" : e.error());
    }
    std::memcpy(out, mapped, bytes);
    const GLboolean intact = glUnmapNamedBuffer(pack_buffer_.name());
    if (auto e = check("glUnmapNamedBuffer"); !e)
        return e;
    if (intact != GL_TRUE)
        return std::unexpected("the pixel pack buffer's contents were lost while it was mapped");
    return {};
}

std::expected<ReadbackTarget, std::string> make_readback_target(int width, int height) {
    if (width < 1 || height < 1)
        return std::unexpected(fmt::format("readback target {}x{}: empty", width, height));
    ReadbackTarget t;
    t.width = width;
    t.height = height;
    std::vector<std::uint8_t> texels(static_cast<std::size_t>(width) *
                                     static_cast<std::size_t>(height) * 4);
    std::size_t i = 0;
    for (int y = 0; y < height; ++y) {
        for (int x = 0; x < width; ++x) {
            for (int c = 0; c < 4; ++c)
                texels[i++] = readback_pattern(x, y, c);
        }
    }
    t.colour = make_texture(GL_TEXTURE_2D);
    glTextureStorage2D(t.colour.name(), 1, GL_RGBA8, width, height);
    glPixelStorei(GL_UNPACK_ALIGNMENT, 1);
    // Row y of the texture is row y of the image, as in the renderer's framebuffers.
    glTextureSubImage2D(t.colour.name(), 0, 0, 0, width, height, GL_RGBA, GL_UNSIGNED_BYTE,
                        texels.data());
    t.framebuffer = make_framebuffer();
    glNamedFramebufferTexture(t.framebuffer.name(), GL_COLOR_ATTACHMENT0, t.colour.name(), 0);
    const GLenum status = glCheckNamedFramebufferStatus(t.framebuffer.name(), GL_FRAMEBUFFER);
    if (status != GL_FRAMEBUFFER_COMPLETE) {
        return std::unexpected(
            fmt::format("readback target {}x{} incomplete: 0x{:04x}", width, height, status));
    }
    if (auto e = check("making the readback target"); !e)
        return std::unexpected(e.error());
    glFinish();
    return t;
}

std::expected<ReadbackMeasurement, std::string> Renderer::measure_readback(int width, int height,
                                                                           int repetitions,
                                                                           int warmup) {
    auto target = make_readback_target(width, height);
    if (!target)
        return std::unexpected(target.error());
    constexpr std::array<Readback, 2> modes = {Readback::sync, Readback::pbo};
    std::array<std::vector<double>, 2> ms;
    for (int r = 0; r < warmup + std::max(repetitions, 1); ++r) {
        for (std::size_t m = 0; m < modes.size(); ++m) {
            const auto t0 = std::chrono::steady_clock::now();
            auto img = read_pixels(target->framebuffer.name(), width, height, modes[m]);
            const double elapsed = ms_since(t0);
            if (!img) {
                return std::unexpected(
                    fmt::format("measuring the {} readback: {}", to_string(modes[m]), img.error()));
            }
            if (r >= warmup)
                ms[m].push_back(elapsed);
        }
    }
    auto median = [](std::vector<double> v) {
        std::sort(v.begin(), v.end());
        const std::size_t n = v.size();
        return n % 2 == 1 ? v[n / 2] : 0.5 * (v[n / 2 - 1] + v[n / 2]);
    };
    ReadbackMeasurement out;
    out.width = width;
    out.height = height;
    out.repetitions = static_cast<int>(ms[0].size());
    out.sync_ms = median(ms[0]);
    out.pbo_ms = median(ms[1]);
    return out;
}

}  // namespace tc::gl
