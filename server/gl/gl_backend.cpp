#include "gl/gl_backend.hpp"

#include <map>

#include "core/log.hpp"
#include "gl/renderer.hpp"

namespace tc::gl {
namespace {

class GlBackend final : public RenderBackend {
  public:
    GlBackend(EglPlatform platform, Renderer renderer)
        : platform_(std::move(platform)), renderer_(std::move(renderer)) {}
    BackendInfo info() const override {
        return {platform_.renderer(), platform_.gl_version(), platform_.description()};
    }

    std::expected<void, std::string> prepare(const Dataset& dataset) override {
        if (volumes_.contains(dataset.id))
            return {};
        auto gpu = renderer_.upload(dataset.phantom.dti);
        if (!gpu)
            return std::unexpected(gpu.error());
        const auto& resident = volumes_.emplace(dataset.id, std::move(*gpu)).first->second;
        if (!warmed_up_) {
            // Drivers (llvmpipe among them) compile a program at its first draw: pay that here,
            // not in the first frame a user asked for.
            protocol::Scene tiny;
            tiny.viewport = {1, 1};
            if (auto w = renderer_.render(resident, tiny, dataset.default_camera); !w) {
                return std::unexpected(w.error());
            }
            warmed_up_ = true;
        }
        log_info(
            "uploaded dataset \"{}\" ({}x{}x{} tensors, stored / {:g}; {} non-finite "
            "voxels zeroed)",
            dataset.id, dataset.phantom.dti.grid.dims.x, dataset.phantom.dti.grid.dims.y,
            dataset.phantom.dti.grid.dims.z, resident.scale, resident.non_finite_voxels);
        return {};
    }

    std::expected<Image, std::string> render(const Dataset& dataset, const protocol::Scene& scene,
                                             const protocol::Camera& camera,
                                             BackendTimings& timings) override {
        if (auto ok = prepare(dataset); !ok)
            return std::unexpected(ok.error());
        FrameTimings t;
        auto img = renderer_.render(volumes_.at(dataset.id), scene, camera, &t);
        timings.render_ms = t.render_ms;
        timings.readback_ms = t.readback_ms;
        return img;
    }

  private:
    // Declaration order matters: textures and programs are destroyed before the context.
    EglPlatform platform_;
    Renderer renderer_;
    std::map<std::string, GpuTensorVolume, std::less<>> volumes_;
    bool warmed_up_ = false;
};

}  // namespace

std::expected<std::unique_ptr<RenderBackend>, std::string> make_gl_backend(
    const EglPlatform::Options& options) {
    auto platform = EglPlatform::create(options);
    if (!platform)
        return std::unexpected(platform.error());
    log_info("OpenGL via {}: GL_RENDERER = {}; GL_VERSION = {}", platform->description(),
             platform->renderer(), platform->gl_version());
    auto renderer = Renderer::create(ShaderLibrary::embedded());
    if (!renderer)
        return std::unexpected(renderer.error());
    return std::make_unique<GlBackend>(std::move(*platform), std::move(*renderer));
}

}  // namespace tc::gl
