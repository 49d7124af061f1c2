#include "net/frame_cost.hpp"

#include <fmt/format.h>

#include "data/datasets.hpp"
#include "render/render_service.hpp"

namespace tc {

double max_frame_samples(const ServerConfig& config, Role role) {
    switch (role) {
        case Role::viewer:
            return config.max_frame_samples_viewer;
        case Role::presenter:
            return config.max_frame_samples_presenter;
        case Role::admin:
            break;
    }
    return config.max_frame_samples_admin;
}

std::optional<protocol::ProtocolError> frame_cost_error(const ServerConfig& config, Role role,
                                                        const Dataset& dataset,
                                                        const protocol::Scene& scene,
                                                        std::optional<protocol::Preset> preset,
                                                        std::optional<std::uint64_t> seq,
                                                        std::string_view what) {
    const double limit = max_frame_samples(config, role);
    if (limit <= 0.0)
        return std::nullopt;
    const double cost = RenderService::frame_samples(dataset, scene, preset);
    if (cost <= limit)
        return std::nullopt;
    return protocol::ProtocolError{
        protocol::ErrorCode::too_costly,
        fmt::format("{} would cost {:.3g} ray samples ({}x{} pixels at {} samples per voxel on "
                    "\"{}\"); a {} may ask for at most {:.3g} (--max-frame-gsamples-{}): lower "
                    "the viewport, quality.samples_per_voxel or the preset",
                    what, cost, scene.viewport.width, scene.viewport.height,
                    preset ? protocol::preset_quality(*preset).samples_per_voxel
                           : scene.quality.samples_per_voxel,
                    dataset.id, to_string(role), limit, to_string(role)),
        seq,
        {}};
}

}  // namespace tc
