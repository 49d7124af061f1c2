#pragma once
// Compiling and linking shader programs from the embedded library; compile errors are reported
// with the original file names and lines. ProgramWarmer prepares program variants on a thread
// of its own, off the render thread.

#include <condition_variable>
#include <cstdint>
#include <deque>
#include <expected>
#include <memory>
#include <mutex>
#include <span>
#include <string>
#include <string_view>
#include <thread>
#include <vector>

#include "gl/objects.hpp"
#include "raycast/shader_source.hpp"

namespace tc::gl {

std::expected<Program, std::string> build_program(const ShaderLibrary& library,
                                                  std::string_view vertex,
                                                  std::string_view fragment,
                                                  std::span<const ShaderDefine> defines = {});

/// Compiles one stage; exposed so tests can check error mapping against the real driver.
std::expected<Shader, std::string> compile_shader(GLenum stage, const AssembledShader& source);

/// GL_PROGRAM_BINARY_LENGTH of a linked program (0 where the driver offers no binary format).
std::uint64_t program_binary_length(GLuint program);

/// A texture bound to one unit, as far as a driver's compiled shader code depends on it:
/// target, format, which dimensions are powers of two, filters and wrap modes (llvmpipe keys
/// its fragment-shader code on these, not on the texels).
struct BoundTexture {
    GLuint unit = 0;
    GLenum target = 0;
    GLenum internal_format = 0;
    int width = 1, height = 1, depth = 1;
    GLint min_filter = 0, mag_filter = 0, wrap_s = 0, wrap_t = 0, wrap_r = 0;
};
/// What a draw looks like to the shader compiler: the textures bound to units [0, units) of the
/// current context and the colour attachment's format.
struct DrawState {
    std::vector<BoundTexture> textures;
    GLenum colour_format = GL_RGBA8;
};
/// Reads the current context's bindings (texture targets 1D, 2D, 3D, 1D and 2D arrays).
DrawState capture_draw_state(GLuint units, GLenum colour_format);

/// Prepares program variants off the render thread. Mesa's llvmpipe (and most drivers) turn a
/// program into machine code at its first draw, per context, which is what stalls a render
/// thread (GLSL compile and link are a few percent of it); and KHR_parallel_shader_compile
/// does not help there (llvmpipe links synchronously). So the warmer's thread, on a GL context
/// of its own on the render context's display (sharing no objects), compiles each job's
/// program and draws once with a replica of the job's DrawState (small textures of the same
/// formats, power-of-two-ness and sampling), then deletes it. That leaves the compiled code in
/// the driver's on-disk shader cache (Mesa's, on by default: ~/.cache/mesa_shader_cache), so
/// the render thread's own compile and first draw of that variant become cache hits
/// (measured on llvmpipe: ~2-3 ms to link and ~5-15 ms for the first draw instead of ~50 ms and
/// ~1.5-2.5 s). Without a working disk cache it saves nothing; Renderer checks that and stops
/// using it.
class ProgramWarmer {
  public:
    struct Job {
        std::string key;
        std::string vertex, fragment;
        std::vector<ShaderDefine> defines;
        DrawState state;
    };
    struct Result {
        std::string key;
        std::string error;  // empty on success
        double ms = 0.0;    // compile, link and the warm-up draw
    };

    /// Needs the render context current on the calling thread: the warmer's context is made
    /// on its display, with its version and profile. `library` must outlive the warmer.
    static std::expected<std::unique_ptr<ProgramWarmer>, std::string> start(
        const ShaderLibrary& library);
    ProgramWarmer(const ProgramWarmer&) = delete;
    ProgramWarmer& operator=(const ProgramWarmer&) = delete;
    /// Finishes the job in progress (if any), drops the queue and destroys the context.
    ~ProgramWarmer();

    /// Queues a job unless one with its key is queued or running or `max_queued` are queued.
    bool submit(Job job, std::size_t max_queued = 16);
    /// Removes a queued (not yet running) job; false if there was none.
    bool cancel(const std::string& key);
    /// Whether a job with `key` is queued or running.
    bool busy_with(const std::string& key) const;
    std::size_t queued() const;
    /// The results finished since the last call, oldest first.
    std::vector<Result> take_finished();
    /// Blocks until no job is queued or running (tests).
    void wait_idle();

  private:
    ProgramWarmer() = default;
    void run();

    const ShaderLibrary* library_ = nullptr;
    void* display_ = nullptr;  // EGLDisplay (the render context's; not terminated here)
    void* context_ = nullptr;  // EGLContext (the warmer's own)
    mutable std::mutex mutex_;
    std::condition_variable wake_, idle_;
    std::deque<Job> queue_;
    std::string running_;
    std::vector<Result> finished_;
    bool stop_ = false;
    std::thread thread_;
};

}  // namespace tc::gl
