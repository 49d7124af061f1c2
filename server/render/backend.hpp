#pragma once
// What the render thread drives: a backend that makes datasets resident and renders frames of
// them (the GL ray caster in gl/gl_backend.hpp, the CPU reference below). The render service
// (render/render_service.hpp) owns one and calls it on its thread only.

#include <cstdint>
#include <expected>
#include <functional>
#include <memory>
#include <string>

#include "codec/image.hpp"
#include "data/datasets.hpp"
#include "tensorcast/protocol/scene.hpp"

namespace tc {

struct BackendInfo {
    std::string renderer;    // GL_RENDERER, or a description of a non-GL backend
    std::string gl_version;  // GL_VERSION, or empty
    std::string platform;    // how the context was obtained
    std::string readback;    // how frames are read back, and why (measured)
};

struct BackendTimings {
    double render_ms = 0.0;
    double readback_ms = 0.0;
    /// Not rendered yet (the image is empty): the backend is preparing what the frame needs
    /// (a shader variant) off the render thread. The service renders it again a little later
    /// and serves other jobs meanwhile.
    bool deferred = false;
};

/// A rectangle of a frame's pixels: x, y from the top-left corner, at the viewport's size.
struct PixelRegion {
    int x = 0, y = 0, width = 0, height = 0;
};

class RenderBackend {
  public:
    virtual ~RenderBackend() = default;
    virtual BackendInfo info() const = 0;
    /// Makes the dataset resident (called on load; render may also call it lazily). Returns
    /// the bytes it holds on the device for it.
    virtual std::expected<std::uint64_t, std::string> prepare(const DatasetLease& dataset) = 0;
    /// Frees what it holds for a dataset that has been released.
    virtual void release(const std::string& /*dataset_id*/) {}
    /// Device bytes held for all datasets.
    virtual std::uint64_t resident_bytes() const { return 0; }
    virtual std::expected<Image, std::string> render(const DatasetLease& dataset,
                                                     const protocol::Scene& scene,
                                                     const protocol::Camera& camera,
                                                     BackendTimings& timings) = 0;
    /// Whether render_region works (and gives exactly the pixels of the whole frame's region):
    /// then a costly frame is rendered in tiles between other work.
    virtual bool renders_regions() const { return false; }
    /// The pixels of `region` of the frame render() would give (an image of the region's size).
    /// Only for scenes at resolution_scale 1.
    virtual std::expected<Image, std::string> render_region(const DatasetLease& /*dataset*/,
                                                            const protocol::Scene& /*scene*/,
                                                            const protocol::Camera& /*camera*/,
                                                            const PixelRegion& /*region*/,
                                                            BackendTimings& /*timings*/) {
        return std::unexpected(std::string("this backend does not render regions"));
    }
};

/// Runs on the render thread, so a GL backend can create its context there.
using BackendFactory = std::function<std::expected<std::unique_ptr<RenderBackend>, std::string>()>;

/// The reference CPU ray caster as a backend: no GL; for protocol tests.
std::unique_ptr<RenderBackend> make_cpu_reference_backend();

}  // namespace tc
