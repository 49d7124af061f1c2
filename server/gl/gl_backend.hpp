#pragma once
// The OpenGL render backend: creates the headless EGL context on the render thread and keeps
// each dataset's textures resident once uploaded, within a GPU memory budget.

#include <cstdint>
#include <expected>
#include <memory>
#include <string>

#include "gl/egl_platform.hpp"
#include "gl/renderer.hpp"
#include "net/render_service.hpp"

namespace tc::gl {

struct GpuOptions {
    /// Texture memory for datasets. An upload beyond it first evicts the textures of datasets
    /// no session uses, then fails with a clear error.
    std::uint64_t budget_bytes = std::uint64_t{4} << 30;
    TensorPrecision tensor_precision = TensorPrecision::fp16;
    MriFormat mri_format = MriFormat::unorm16;
};

/// Must be called on the thread that will render (RenderService does so).
std::expected<std::unique_ptr<RenderBackend>, std::string> make_gl_backend(
    const EglPlatform::Options& options, const GpuOptions& gpu = {});

}  // namespace tc::gl
