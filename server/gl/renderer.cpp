#include "gl/renderer.hpp"

#include <fmt/format.h>
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstring>

#include <glm/gtc/type_ptr.hpp>

#include "core/cpu_raycast.hpp"
#include "gl/program.hpp"

namespace tc::gl {
namespace {

double ms_since(std::chrono::steady_clock::time_point t0) {
    return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
}

}  // namespace

std::expected<Renderer, std::string> Renderer::create(const ShaderLibrary& library) {
    Renderer r;
    auto prog = build_program(library, "fullscreen.vert", "raycast.frag");
    if (!prog)
        return std::unexpected(prog.error());
    r.raycast_ = std::move(*prog);
    const GLuint p = r.raycast_.name();
    auto loc = [p](const char* name) { return glGetUniformLocation(p, name); };
    r.u_ = {loc("u_inv_view_proj"), loc("u_eye"),        loc("u_world_to_tex"),
            loc("u_viewport"),      loc("u_step_mm"),    loc("u_ref_step_mm"),
            loc("u_fa_ramp"),       loc("u_background"), loc("u_termination")};
    r.empty_vao_ = make_vertex_array();
    if (auto e = check("Renderer::create"); !e)
        return std::unexpected(e.error());
    return r;
}

std::optional<TensorPrecision> parse_tensor_precision(std::string_view name) {
    if (name == "fp32")
        return TensorPrecision::fp32;
    if (name == "fp16")
        return TensorPrecision::fp16;
    return std::nullopt;
}

std::string_view to_string(TensorPrecision p) {
    return p == TensorPrecision::fp32 ? "fp32" : "fp16";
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
    float lo = 0.0f, hi = 0.0f;
    bool any = false;
    for (float x : v.values) {
        if (!std::isfinite(x))
            continue;
        lo = any ? std::min(lo, x) : x;
        hi = any ? std::max(hi, x) : x;
        any = true;
    }
    GpuScalarVolume g;
    g.format = format;
    g.grid = v.grid;
    g.range = hi > lo ? hi - lo : 1.0f;
    const glm::ivec3 d = v.grid.dims;
    auto normalised = [&]<class T>(T max_code) {
        const float range = hi > lo ? hi - lo : 1.0f;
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
    const glm::ivec3 d = v.grid.dims;
    const std::size_t n = v.grid.voxel_count();
    if (v.values.size() != n)
        return std::unexpected("gradients: MRI value count does not match the grid");
    // Central differences along i, j, k (one-sided at the faces), then into world units:
    // grad_world = A^-T grad_ijk, A the voxel-to-world matrix.
    const glm::dmat3 to_world = glm::transpose(glm::inverse(glm::dmat3(v.grid.voxel_to_world)));
    const float inv_scale = 1.0f / g.range;
    std::vector<float> out(n * 4, 0.0f);
    auto at = [&](int i, int j, int k) {
        const float x = v.values[v.grid.index(i, j, k)];
        return std::isfinite(x) ? x : 0.0f;
    };
    for (int k = 0; k < d.z; ++k) {
        for (int j = 0; j < d.y; ++j) {
            for (int i = 0; i < d.x; ++i) {
                auto diff = [&](int axis) -> double {
                    glm::ivec3 lo(i, j, k), hi(i, j, k);
                    lo[axis] = std::max(0, lo[axis] - 1);
                    hi[axis] = std::min(d[axis] - 1, hi[axis] + 1);
                    if (hi[axis] == lo[axis])
                        return 0.0;
                    return (at(hi.x, hi.y, hi.z) - at(lo.x, lo.y, lo.z)) /
                           static_cast<double>(hi[axis] - lo[axis]);
                };
                const glm::dvec3 gw = to_world * glm::dvec3(diff(0), diff(1), diff(2));
                float* o = &out[v.grid.index(i, j, k) * 4];
                for (int c = 0; c < 3; ++c)
                    o[c] = static_cast<float>(gw[c]) * inv_scale;
                o[3] = static_cast<float>(glm::length(gw)) * inv_scale;
            }
        }
    }
    g.gradient = make_volume_texture(d, GL_RGBA16F, GL_RGBA, GL_FLOAT, out.data());
    return check("uploading the MRI gradient texture");
}

std::expected<void, std::string> Renderer::ensure_target(int w, int h) {
    if (fbo_ && w == target_w_ && h == target_h_)
        return {};
    fbo_ = make_framebuffer();
    colour_ = make_renderbuffer();
    glNamedRenderbufferStorage(colour_.name(), GL_RGBA8, w, h);
    glNamedFramebufferRenderbuffer(fbo_.name(), GL_COLOR_ATTACHMENT0, GL_RENDERBUFFER,
                                   colour_.name());
    const GLenum status = glCheckNamedFramebufferStatus(fbo_.name(), GL_FRAMEBUFFER);
    if (status != GL_FRAMEBUFFER_COMPLETE) {
        fbo_.reset();
        return std::unexpected(fmt::format("framebuffer {}x{} incomplete: 0x{:04x}", w, h, status));
    }
    target_w_ = w;
    target_h_ = h;
    return check("creating the framebuffer");
}

std::expected<Image, std::string> Renderer::render(const GpuTensorVolume& volume,
                                                   const protocol::Scene& scene,
                                                   const protocol::Camera& camera,
                                                   FrameTimings* timings) {
    const int w = scene.viewport.width, h = scene.viewport.height;
    if (auto e = ensure_target(w, h); !e)
        return std::unexpected(e.error());
    const auto t0 = std::chrono::steady_clock::now();
    const CameraModel cam = make_camera(camera, w, h);
    const glm::mat4 inv_vp(cam.inverse_view_projection);
    const glm::mat4 w2t(volume.grid.world_to_texture());
    const glm::dvec3 spacing = volume.grid.spacing();
    const float ref_step = static_cast<float>(std::min({spacing.x, spacing.y, spacing.z}));
    const GLuint p = raycast_.name();

    glBindFramebuffer(GL_FRAMEBUFFER, fbo_.name());
    glViewport(0, 0, w, h);
    glDisable(GL_DEPTH_TEST);
    glDisable(GL_BLEND);
    glUseProgram(p);
    glProgramUniformMatrix4fv(p, u_.inv_view_proj, 1, GL_FALSE, glm::value_ptr(inv_vp));
    glProgramUniform3f(p, u_.eye, static_cast<float>(cam.eye.x), static_cast<float>(cam.eye.y),
                       static_cast<float>(cam.eye.z));
    glProgramUniformMatrix4fv(p, u_.world_to_tex, 1, GL_FALSE, glm::value_ptr(w2t));
    glProgramUniform2f(p, u_.viewport, static_cast<float>(w), static_cast<float>(h));
    glProgramUniform1f(p, u_.step_mm, ref_step / scene.samples_per_voxel);
    glProgramUniform1f(p, u_.ref_step_mm, ref_step);
    glProgramUniform3f(p, u_.fa_ramp, scene.fa_ramp.low, scene.fa_ramp.high,
                       scene.fa_ramp.max_opacity);
    glProgramUniform4f(p, u_.background, scene.background[0], scene.background[1],
                       scene.background[2], scene.background[3]);
    glProgramUniform1f(p, u_.termination, static_cast<float>(kEarlyTermination));
    glBindTextureUnit(0, volume.a.name());
    glBindTextureUnit(1, volume.b.name());
    glBindVertexArray(empty_vao_.name());
    glDrawArrays(GL_TRIANGLES, 0, 3);
    glFinish();
    if (auto e = check("the ray-casting draw"); !e)
        return std::unexpected(e.error());
    const double render_ms = ms_since(t0);

    const auto t1 = std::chrono::steady_clock::now();
    Image img;
    img.width = w;
    img.height = h;
    img.rgba.resize(static_cast<std::size_t>(w) * h * 4);
    glPixelStorei(GL_PACK_ALIGNMENT, 1);
    glReadPixels(0, 0, w, h, GL_RGBA, GL_UNSIGNED_BYTE, img.rgba.data());
    if (auto e = check("glReadPixels"); !e)
        return std::unexpected(e.error());
    glBindFramebuffer(GL_FRAMEBUFFER, 0);
    if (timings) {
        timings->render_ms = render_ms;
        timings->readback_ms = ms_since(t1);
    }
    return img;
}

}  // namespace tc::gl
