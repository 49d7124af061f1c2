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

std::expected<GpuTensorVolume, std::string> Renderer::upload(const TensorVolume& v) const {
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
    auto make = [&](GLenum format, GLenum internal, const std::vector<float>& data) {
        Texture t = make_texture(GL_TEXTURE_3D);
        glTextureStorage3D(t.name(), 1, internal, d.x, d.y, d.z);
        glPixelStorei(GL_UNPACK_ALIGNMENT, 4);
        glTextureSubImage3D(t.name(), 0, 0, 0, 0, d.x, d.y, d.z, format, GL_FLOAT, data.data());
        glTextureParameteri(t.name(), GL_TEXTURE_MIN_FILTER, GL_LINEAR);
        glTextureParameteri(t.name(), GL_TEXTURE_MAG_FILTER, GL_LINEAR);
        for (GLenum wrap : {GL_TEXTURE_WRAP_S, GL_TEXTURE_WRAP_T, GL_TEXTURE_WRAP_R}) {
            glTextureParameteri(t.name(), wrap, GL_CLAMP_TO_EDGE);
        }
        return t;
    };
    g.a = make(GL_RGBA, GL_RGBA32F, a);
    g.b = make(GL_RG, GL_RG32F, b);
    if (auto e = check("uploading the tensor textures"); !e)
        return std::unexpected(e.error());
    return g;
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
