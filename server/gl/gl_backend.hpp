#pragma once
// The OpenGL render backend: creates the headless EGL context on the render thread and keeps
// each dataset's textures resident once uploaded, within a GPU memory budget.

#include <cstdint>
#include <expected>
#include <memory>
#include <optional>
#include <string>
#include <string_view>

#include "gl/egl_platform.hpp"
#include "gl/renderer.hpp"
#include "render/backend.hpp"

namespace tc::gl {

/// The readback mode a backend uses: measured at start (automatic) or as given.
enum class ReadbackChoice { automatic, sync, pbo };
/// "auto", "sync" or "pbo" (as --readback takes them); nullopt for anything else.
std::optional<ReadbackChoice> readback_from_string(std::string_view name);
std::string_view to_string(ReadbackChoice c);

struct GpuOptions {
    /// Texture memory for datasets. An upload beyond it first evicts the textures of datasets
    /// no session uses, then fails with a clear error.
    std::uint64_t budget_bytes = std::uint64_t{4} << 30;
    TensorPrecision tensor_precision = TensorPrecision::fp16;
    MriFormat mri_format = MriFormat::unorm16;
    /// automatic: time both modes at kReadbackProbeWidth x kReadbackProbeHeight when the
    /// backend starts and use the faster.
    ReadbackChoice readback = ReadbackChoice::automatic;
    /// The program variant cache's bounds and the compile thread (--program-cache,
    /// --program-cache-mb).
    RendererConfig renderer;
};

inline constexpr int kReadbackProbeWidth = 1024, kReadbackProbeHeight = 768;

/// What a backend chose for readback and why.
struct ReadbackReport {
    ReadbackChoice requested = ReadbackChoice::automatic;
    Readback chosen = Readback::sync;
    /// The start-up figures (automatic only, and only when the measurement succeeded).
    std::optional<ReadbackMeasurement> measured;
    /// Why automatic fell back to sync without figures; empty otherwise.
    std::string failure;
    /// One line for logs and metrics, e.g. "sync 0.11 ms, pbo 0.35 ms at 1024x768 -> sync",
    /// "pbo (requested)", or "sync (measurement failed: ...)".
    std::string summary() const;
};

/// Applies `choice` to `renderer` (current context): for automatic, measures both modes and
/// picks the faster (sync when the measurement fails); logs the summary at info level.
ReadbackReport choose_readback(Renderer& renderer, ReadbackChoice choice);

/// The readback report of a backend made by make_gl_backend; nullopt for any other backend.
std::optional<ReadbackReport> readback_report(const RenderBackend& backend);

/// Must be called on the thread that will render (RenderService does so).
std::expected<std::unique_ptr<RenderBackend>, std::string> make_gl_backend(
    const EglPlatform::Options& options, const GpuOptions& gpu = {});

}  // namespace tc::gl
