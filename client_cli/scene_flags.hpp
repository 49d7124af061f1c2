#pragma once
// The scene given by command-line flags (render, drive, bench): size, camera, the DTI opacity
// ramp, the quality preset, and a JSON scene file merged over them.

#include <expected>
#include <string>

#include <boost/program_options.hpp>
#include <nlohmann/json.hpp>

#include "tensorcast/protocol/scene.hpp"

namespace tc::cli {

struct SceneFlags {
    std::string dataset = "phantom";
    std::string size = "512x512";
    std::string eye, target, up;
    float fov = 35.0f;
    std::string preset;
    std::string scene_file;
};

/// --dataset, --size, --eye, --target, --up, --fov, --fa-low, --fa-high, --fa-opacity,
/// --preset, --samples-per-voxel, --scene.
void add_scene_options(boost::program_options::options_description& opts, SceneFlags& f);

struct ScenePatch {
    nlohmann::json patch;   // what the first update sends
    protocol::Scene scene;  // the scene it makes of the defaults (validated here)
};
/// The merge patch the flags make (viewport always; camera only with --eye), with the scene
/// file merged over it, checked against the scene document's rules before anything is sent.
/// Errors name the flag (or the scene file and its field).
std::expected<ScenePatch, std::string> scene_patch(const SceneFlags& f,
                                                   const boost::program_options::variables_map& vm);

}  // namespace tc::cli
