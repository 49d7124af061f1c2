#pragma once
// What a frame may cost per role (docs/security.md, "Sharing the render thread"): each role may
// ask for frames up to a number of ray samples (ServerConfig::max_frame_samples_*); a render, or
// an update that would make the view's frame cost more, gets `too_costly` naming the cost and
// the limit.

#include <cstdint>
#include <optional>
#include <string_view>

#include "net/auth.hpp"
#include "net/server.hpp"
#include "tensorcast/protocol/messages.hpp"
#include "tensorcast/protocol/scene.hpp"

namespace tc {

struct Dataset;

/// The most ray samples a frame of `role` may cost; 0 or less: no limit.
double max_frame_samples(const ServerConfig& config, Role role);

/// The `too_costly` error for a frame of `scene` on `dataset` (at `preset`'s quality, else the
/// scene's own) that costs more than `role` may ask for; none when it is within the limit.
/// `what` names the frame in the message ("this frame", "this view", ...).
std::optional<protocol::ProtocolError> frame_cost_error(const ServerConfig& config, Role role,
                                                        const Dataset& dataset,
                                                        const protocol::Scene& scene,
                                                        std::optional<protocol::Preset> preset,
                                                        std::optional<std::uint64_t> seq,
                                                        std::string_view what);

}  // namespace tc
