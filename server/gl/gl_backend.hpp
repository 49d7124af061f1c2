#pragma once
// The OpenGL render backend: creates the headless EGL context on the render thread and keeps
// each dataset's textures resident once uploaded.

#include <expected>
#include <memory>
#include <string>

#include "gl/egl_platform.hpp"
#include "net/render_service.hpp"

namespace tc::gl {

/// Must be called on the thread that will render (RenderService does so).
std::expected<std::unique_ptr<RenderBackend>, std::string> make_gl_backend(
    const EglPlatform::Options& options);

}  // namespace tc::gl
