#include "gl/program.hpp"

#include <EGL/egl.h>
#include <EGL/eglext.h>
#include <algorithm>
#include <chrono>
#include <utility>
#include <vector>

#include <fmt/format.h>

namespace tc::gl {
namespace {

/// The info log of a shader or program (glGetShaderiv/glGetShaderInfoLog or the program pair).
template <auto GetIv, auto GetLog>
std::string info_log(GLuint object) {
    GLint len = 0;
    GetIv(object, GL_INFO_LOG_LENGTH, &len);
    std::string log(static_cast<size_t>(std::max(len, 1)), '\0');
    GetLog(object, len, nullptr, log.data());
    while (!log.empty() && (log.back() == '\0' || log.back() == '\n'))
        log.pop_back();
    return log;
}

std::string shader_log(GLuint s) {
    return info_log<glGetShaderiv, glGetShaderInfoLog>(s);
}
std::string program_log(GLuint p) {
    return info_log<glGetProgramiv, glGetProgramInfoLog>(p);
}

}  // namespace

std::expected<Shader, std::string> compile_shader(GLenum stage, const AssembledShader& source) {
    Shader s = make_shader(stage);
    if (!s)
        return std::unexpected("glCreateShader failed");
    const char* text = source.source.c_str();
    const GLint length = static_cast<GLint>(source.source.size());
    glShaderSource(s.name(), 1, &text, &length);
    glCompileShader(s.name());
    GLint ok = GL_FALSE;
    glGetShaderiv(s.name(), GL_COMPILE_STATUS, &ok);
    if (ok != GL_TRUE) {
        return std::unexpected(source.map_log(shader_log(s.name())));
    }
    return s;
}

std::expected<Program, std::string> build_program(const ShaderLibrary& library,
                                                  std::string_view vertex,
                                                  std::string_view fragment,
                                                  std::span<const ShaderDefine> defines) {
    std::vector<Shader> stages;
    for (auto [name, stage] : {std::pair{vertex, GLenum{GL_VERTEX_SHADER}},
                               std::pair{fragment, GLenum{GL_FRAGMENT_SHADER}}}) {
        auto src = assemble_shader(library, name, defines);
        if (!src)
            return std::unexpected(src.error());
        auto shader = compile_shader(stage, *src);
        if (!shader) {
            return std::unexpected(fmt::format("compiling {} failed:\n{}", name, shader.error()));
        }
        stages.push_back(std::move(*shader));
    }
    Program p = make_program();
    for (const auto& s : stages)
        glAttachShader(p.name(), s.name());
    glLinkProgram(p.name());
    GLint ok = GL_FALSE;
    glGetProgramiv(p.name(), GL_LINK_STATUS, &ok);
    for (const auto& s : stages)
        glDetachShader(p.name(), s.name());
    if (ok != GL_TRUE) {
        return std::unexpected(
            fmt::format("linking {} + {} failed:\n{}", vertex, fragment, program_log(p.name())));
    }
    if (auto e = check("build_program"); !e)
        return std::unexpected(e.error());
    return p;
}

std::uint64_t program_binary_length(GLuint program) {
    GLint formats = 0;
    glGetIntegerv(GL_NUM_PROGRAM_BINARY_FORMATS, &formats);
    if (formats < 1)
        return 0;
    GLint length = 0;
    glGetProgramiv(program, GL_PROGRAM_BINARY_LENGTH, &length);
    return static_cast<std::uint64_t>(std::max(length, 0));
}

DrawState capture_draw_state(GLuint units, GLenum colour_format) {
    DrawState state;
    state.colour_format = colour_format;
    constexpr std::pair<GLenum, GLenum> kTargets[] = {
        {GL_TEXTURE_1D, GL_TEXTURE_BINDING_1D},
        {GL_TEXTURE_2D, GL_TEXTURE_BINDING_2D},
        {GL_TEXTURE_3D, GL_TEXTURE_BINDING_3D},
        {GL_TEXTURE_1D_ARRAY, GL_TEXTURE_BINDING_1D_ARRAY},
        {GL_TEXTURE_2D_ARRAY, GL_TEXTURE_BINDING_2D_ARRAY}};
    for (GLuint unit = 0; unit < units; ++unit) {
        for (const auto& [target, binding] : kTargets) {
            GLint name = 0;
            glGetIntegeri_v(binding, unit, &name);
            if (name == 0)
                continue;
            const auto t = static_cast<GLuint>(name);
            BoundTexture b;
            b.unit = unit;
            b.target = target;
            GLint format = 0;
            glGetTextureLevelParameteriv(t, 0, GL_TEXTURE_INTERNAL_FORMAT, &format);
            b.internal_format = static_cast<GLenum>(format);
            glGetTextureLevelParameteriv(t, 0, GL_TEXTURE_WIDTH, &b.width);
            glGetTextureLevelParameteriv(t, 0, GL_TEXTURE_HEIGHT, &b.height);
            glGetTextureLevelParameteriv(t, 0, GL_TEXTURE_DEPTH, &b.depth);
            glGetTextureParameteriv(t, GL_TEXTURE_MIN_FILTER, &b.min_filter);
            glGetTextureParameteriv(t, GL_TEXTURE_MAG_FILTER, &b.mag_filter);
            glGetTextureParameteriv(t, GL_TEXTURE_WRAP_S, &b.wrap_s);
            glGetTextureParameteriv(t, GL_TEXTURE_WRAP_T, &b.wrap_t);
            glGetTextureParameteriv(t, GL_TEXTURE_WRAP_R, &b.wrap_r);
            state.textures.push_back(b);
        }
    }
    return state;
}

namespace {

/// A small texture like `b`: the same target, format and sampling, each dimension 1 where
/// b's is a power of two and 3 where it is not (array layers kept).
Texture replica(const BoundTexture& b) {
    auto side = [](int n) { return n > 0 && (n & (n - 1)) == 0 ? 1 : 3; };
    Texture t = make_texture(b.target);
    const GLenum f = b.internal_format;
    switch (b.target) {
        case GL_TEXTURE_1D:
            glTextureStorage1D(t.name(), 1, f, side(b.width));
            break;
        case GL_TEXTURE_2D:
            glTextureStorage2D(t.name(), 1, f, side(b.width), side(b.height));
            break;
        case GL_TEXTURE_1D_ARRAY:
            glTextureStorage2D(t.name(), 1, f, side(b.width), std::max(b.height, 1));
            break;
        case GL_TEXTURE_2D_ARRAY:
            glTextureStorage3D(t.name(), 1, f, side(b.width), side(b.height), std::max(b.depth, 1));
            break;
        default:
            glTextureStorage3D(t.name(), 1, f, side(b.width), side(b.height), side(b.depth));
            break;
    }
    glTextureParameteri(t.name(), GL_TEXTURE_MIN_FILTER, b.min_filter);
    glTextureParameteri(t.name(), GL_TEXTURE_MAG_FILTER, b.mag_filter);
    glTextureParameteri(t.name(), GL_TEXTURE_WRAP_S, b.wrap_s);
    glTextureParameteri(t.name(), GL_TEXTURE_WRAP_T, b.wrap_t);
    glTextureParameteri(t.name(), GL_TEXTURE_WRAP_R, b.wrap_r);
    return t;
}

/// Compiles the job's program and draws one small frame with a replica of its draw state.
std::string warm_up(const ShaderLibrary& library, const ProgramWarmer::Job& job,
                    const VertexArray& vao) {
    auto program = build_program(library, job.vertex, job.fragment, job.defines);
    if (!program)
        return program.error();
    std::vector<Texture> textures;
    for (const BoundTexture& b : job.state.textures) {
        textures.push_back(replica(b));
        glBindTextureUnit(b.unit, textures.back().name());
    }
    Framebuffer fbo = make_framebuffer();
    Renderbuffer colour = make_renderbuffer();
    glNamedRenderbufferStorage(colour.name(), job.state.colour_format, 4, 4);
    glNamedFramebufferRenderbuffer(fbo.name(), GL_COLOR_ATTACHMENT0, GL_RENDERBUFFER,
                                   colour.name());
    glBindFramebuffer(GL_FRAMEBUFFER, fbo.name());
    glViewport(0, 0, 4, 4);
    glDisable(GL_DEPTH_TEST);
    glDisable(GL_BLEND);
    glBindVertexArray(vao.name());
    glUseProgram(program->name());
    // A step longer than any ray: the march takes no samples whatever the other uniforms.
    if (const GLint step = glGetUniformLocation(program->name(), "u_step_mm"); step >= 0)
        glProgramUniform1f(program->name(), step, 1e30f);
    if (const GLint ref = glGetUniformLocation(program->name(), "u_ref_step_mm"); ref >= 0)
        glProgramUniform1f(program->name(), ref, 1.0f);
    glDrawArrays(GL_TRIANGLES, 0, 3);
    glFinish();
    glUseProgram(0);
    glBindFramebuffer(GL_FRAMEBUFFER, 0);
    for (const BoundTexture& b : job.state.textures)
        glBindTextureUnit(b.unit, 0);
    auto e = check("warming a program variant");
    return e ? std::string() : e.error();
}

}  // namespace

std::expected<std::unique_ptr<ProgramWarmer>, std::string> ProgramWarmer::start(
    const ShaderLibrary& library) {
    EGLDisplay dpy = eglGetCurrentDisplay();
    EGLContext current = eglGetCurrentContext();
    if (dpy == EGL_NO_DISPLAY || current == EGL_NO_CONTEXT)
        return std::unexpected("ProgramWarmer::start: no current EGL context");
    EGLint config_id = 0;
    eglQueryContext(dpy, current, EGL_CONFIG_ID, &config_id);
    EGLConfig config = nullptr;  // EGL_NO_CONFIG_KHR
    if (config_id != 0) {
        const EGLint attribs[] = {EGL_CONFIG_ID, config_id, EGL_NONE};
        EGLint count = 0;
        if (!eglChooseConfig(dpy, attribs, &config, 1, &count) || count < 1)
            return std::unexpected("ProgramWarmer::start: the render context's config is gone");
    }
    GLint major = 0, minor = 0, profile = 0;
    glGetIntegerv(GL_MAJOR_VERSION, &major);
    glGetIntegerv(GL_MINOR_VERSION, &minor);
    glGetIntegerv(GL_CONTEXT_PROFILE_MASK, &profile);
    const EGLint ctx_attribs[] = {EGL_CONTEXT_MAJOR_VERSION,
                                  major,
                                  EGL_CONTEXT_MINOR_VERSION,
                                  minor,
                                  EGL_CONTEXT_OPENGL_PROFILE_MASK,
                                  (profile & GL_CONTEXT_COMPATIBILITY_PROFILE_BIT) != 0
                                      ? EGL_CONTEXT_OPENGL_COMPATIBILITY_PROFILE_BIT
                                      : EGL_CONTEXT_OPENGL_CORE_PROFILE_BIT,
                                  EGL_NONE};
    if (!eglBindAPI(EGL_OPENGL_API))
        return std::unexpected("ProgramWarmer::start: eglBindAPI failed");
    EGLContext ctx = eglCreateContext(dpy, config, EGL_NO_CONTEXT, ctx_attribs);
    if (ctx == EGL_NO_CONTEXT) {
        return std::unexpected(
            fmt::format("ProgramWarmer::start: eglCreateContext failed (0x{:04x})", eglGetError()));
    }
    std::unique_ptr<ProgramWarmer> w(new ProgramWarmer);
    w->library_ = &library;
    w->display_ = dpy;
    w->context_ = ctx;
    w->thread_ = std::thread([raw = w.get()] { raw->run(); });
    return w;
}

ProgramWarmer::~ProgramWarmer() {
    {
        std::lock_guard lock(mutex_);
        stop_ = true;
        queue_.clear();
    }
    wake_.notify_all();
    if (thread_.joinable())
        thread_.join();
    if (context_)
        eglDestroyContext(display_, context_);
}

bool ProgramWarmer::submit(Job job, std::size_t max_queued) {
    {
        std::lock_guard lock(mutex_);
        if (stop_ || queue_.size() >= max_queued || running_ == job.key)
            return false;
        for (const Job& j : queue_) {
            if (j.key == job.key)
                return false;
        }
        queue_.push_back(std::move(job));
    }
    wake_.notify_one();
    return true;
}

bool ProgramWarmer::cancel(const std::string& key) {
    std::lock_guard lock(mutex_);
    const auto it =
        std::find_if(queue_.begin(), queue_.end(), [&](const Job& j) { return j.key == key; });
    if (it == queue_.end())
        return false;
    queue_.erase(it);
    if (queue_.empty() && running_.empty())
        idle_.notify_all();
    return true;
}

bool ProgramWarmer::busy_with(const std::string& key) const {
    std::lock_guard lock(mutex_);
    return running_ == key ||
           std::any_of(queue_.begin(), queue_.end(), [&](const Job& j) { return j.key == key; });
}

std::size_t ProgramWarmer::queued() const {
    std::lock_guard lock(mutex_);
    return queue_.size() + (running_.empty() ? 0 : 1);
}

std::vector<ProgramWarmer::Result> ProgramWarmer::take_finished() {
    std::lock_guard lock(mutex_);
    return std::exchange(finished_, {});
}

void ProgramWarmer::wait_idle() {
    std::unique_lock lock(mutex_);
    idle_.wait(lock, [&] { return stop_ || (queue_.empty() && running_.empty()); });
}

void ProgramWarmer::run() {
    const auto dpy = static_cast<EGLDisplay>(display_);
    if (!eglBindAPI(EGL_OPENGL_API) ||
        !eglMakeCurrent(dpy, EGL_NO_SURFACE, EGL_NO_SURFACE, static_cast<EGLContext>(context_))) {
        std::lock_guard lock(mutex_);
        stop_ = true;
        queue_.clear();
        idle_.notify_all();
        return;
    }
    {
        const VertexArray vao = make_vertex_array();
        for (;;) {
            Job job;
            {
                std::unique_lock lock(mutex_);
                wake_.wait(lock, [&] { return stop_ || !queue_.empty(); });
                if (stop_)
                    break;
                job = std::move(queue_.front());
                queue_.pop_front();
                running_ = job.key;
            }
            const auto t0 = std::chrono::steady_clock::now();
            Result r;
            r.key = job.key;
            r.error = warm_up(*library_, job, vao);
            // Mesa writes its disk cache on a queue of its own: a moment for the entry to land
            // before the render thread looks it up.
            std::this_thread::sleep_for(std::chrono::milliseconds(20));
            r.ms = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0)
                       .count();
            std::lock_guard lock(mutex_);
            running_.clear();
            finished_.push_back(std::move(r));
            if (queue_.empty())
                idle_.notify_all();
        }
    }
    eglMakeCurrent(dpy, EGL_NO_SURFACE, EGL_NO_SURFACE, EGL_NO_CONTEXT);
    eglReleaseThread();
    std::lock_guard lock(mutex_);
    idle_.notify_all();
}

}  // namespace tc::gl
