#pragma once
// Core-profile OpenGL declarations. Entry points come from GLVND's libOpenGL, which dispatches
// to whichever context (EGL here) is current on the calling thread: no loader library needed.

#ifndef GL_GLEXT_PROTOTYPES
#define GL_GLEXT_PROTOTYPES 1
#endif
#include <GL/glcorearb.h>

#include <expected>
#include <string>

namespace tc::gl {

/// Drains glGetError; an error names `what` and every GL error code seen.
std::expected<void, std::string> check(const char* what);

}  // namespace tc::gl
