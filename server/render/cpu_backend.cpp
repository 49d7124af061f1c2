#include <chrono>

#include "raycast/cpu_raycast.hpp"
#include "render/backend.hpp"

namespace tc {
namespace {

class CpuReferenceBackend final : public RenderBackend {
  public:
    BackendInfo info() const override {
        return {"tensorcast CPU reference ray caster (double precision)", "", "cpu", "none (CPU)"};
    }
    std::expected<std::uint64_t, std::string> prepare(const DatasetLease&) override { return 0; }
    std::expected<Image, std::string> render(const DatasetLease& dataset,
                                             const protocol::Scene& scene,
                                             const protocol::Camera& camera,
                                             BackendTimings& timings) override {
        const auto t0 = std::chrono::steady_clock::now();
        Image img = render_reference(*dataset->dti, scene, camera);
        timings.render_ms =
            std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0)
                .count();
        timings.readback_ms = 0.0;
        return img;
    }
    bool renders_regions() const override { return true; }
    std::expected<Image, std::string> render_region(const DatasetLease& dataset,
                                                    const protocol::Scene& scene,
                                                    const protocol::Camera& camera,
                                                    const PixelRegion& region,
                                                    BackendTimings& timings) override {
        const auto t0 = std::chrono::steady_clock::now();
        ReferenceOptions options;
        options.region = std::array<int, 4>{region.x, region.y, region.width, region.height};
        Image img = render_reference(*dataset->dti, nullptr, scene, camera, options);
        timings.render_ms =
            std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0)
                .count();
        timings.readback_ms = 0.0;
        return img;
    }
};

}  // namespace

std::unique_ptr<RenderBackend> make_cpu_reference_backend() {
    return std::make_unique<CpuReferenceBackend>();
}

}  // namespace tc
