#include "scene_flags.hpp"

#include <fmt/format.h>

#include <cerrno>
#include <cstring>
#include <fstream>

#include "cli_common.hpp"
#include "tensorcast/protocol/scene.hpp"

namespace tc::cli {

namespace po = boost::program_options;
using nlohmann::json;

void add_scene_options(po::options_description& opts, SceneFlags& f) {
    opts.add_options()("dataset", po::value(&f.dataset)->default_value(f.dataset),
                       "dataset id (tensorcast datasets lists them)")(
        "size", po::value(&f.size)->default_value(f.size), "image size WxH, each 1..4096")(
        "eye", po::value(&f.eye), "camera position X,Y,Z in world mm (RAS)")(
        "target", po::value(&f.target), "point looked at X,Y,Z (with --eye; default 0,0,0)")(
        "up", po::value(&f.up), "up vector X,Y,Z (with --eye; default 0,0,1)")(
        "fov", po::value(&f.fov)->default_value(f.fov), "vertical field of view, degrees")(
        "fa-low", po::value<float>(),
        "DTI opacity ramp (dti.transfer.opacity [[low, 0], [high, opacity]]): opacity 0 at "
        "and below this measure value (default 0.25)")(
        "fa-high", po::value<float>(),
        "DTI opacity ramp: full opacity at and above this value (default 0.7)")(
        "fa-opacity", po::value<float>(),
        "DTI opacity ramp: opacity per tensor voxel length at and above --fa-high (default "
        "0.5)")("preset", po::value(&f.preset),
                "quality preset: interactive, balanced (the server's default), refined or "
                "reference")(
        "samples-per-voxel", po::value<float>(),
        "ray samples per tensor voxel, 0.25..16 (quality.samples_per_voxel; overrides the "
        "preset's)")("scene", po::value(&f.scene_file),
                     "a JSON file with a merge patch (RFC 7396) of the scene document, merged "
                     "over what the other options set (see protocol/PROTOCOL.md)");
}

std::expected<ScenePatch, std::string> scene_patch(const SceneFlags& f,
                                                   const po::variables_map& vm) {
    auto size = parse_size(f.size);
    if (!size)
        return std::unexpected(
            fmt::format("--size \"{}\": expected WxH with each side in 1..4096", f.size));
    json scene{{"viewport", {{"width", size->first}, {"height", size->second}}}};
    if (!f.eye.empty() || !f.target.empty() || !f.up.empty()) {
        auto e = parse_vec3(f.eye), t = parse_vec3(f.target.empty() ? "0,0,0" : f.target),
             u = parse_vec3(f.up.empty() ? "0,0,1" : f.up);
        if (!e)
            return std::unexpected("--eye must be X,Y,Z (and is required with --target/--up)");
        if (!t)
            return std::unexpected("--target must be X,Y,Z");
        if (!u)
            return std::unexpected("--up must be X,Y,Z");
        scene["camera"] = {{"eye", *e}, {"target", *t}, {"up", *u}, {"fov_deg", f.fov}};
    }
    if (vm.count("fa-low") || vm.count("fa-high") || vm.count("fa-opacity")) {
        const auto& ramp = protocol::DtiLayer{}.transfer.opacity.points;
        const float low = vm.count("fa-low") ? vm["fa-low"].as<float>() : ramp.front().x;
        const float high = vm.count("fa-high") ? vm["fa-high"].as<float>() : ramp.back().x;
        const float opacity = vm.count("fa-opacity") ? vm["fa-opacity"].as<float>() : ramp.back().y;
        if (!(low < high)) {
            return std::unexpected(
                fmt::format("--fa-high ({}) must be greater than --fa-low ({})", high, low));
        }
        scene["dti"]["transfer"]["opacity"] = {{low, 0.0f}, {high, opacity}};
    }
    if (!f.preset.empty()) {
        if (!protocol::parse_preset(f.preset)) {
            return std::unexpected(fmt::format(
                "--preset \"{}\": expected interactive, balanced, refined or reference", f.preset));
        }
        scene["quality"]["preset"] = f.preset;
    }
    if (vm.count("samples-per-voxel"))
        scene["quality"]["samples_per_voxel"] = vm["samples-per-voxel"].as<float>();
    if (!f.scene_file.empty()) {
        std::ifstream in(f.scene_file);
        if (!in) {
            return std::unexpected(
                fmt::format("--scene {}: cannot open it: {}", f.scene_file, std::strerror(errno)));
        }
        json patch;
        try {
            patch = json::parse(in);
        } catch (const json::exception& e) {
            return std::unexpected(fmt::format("--scene {}: not JSON: {}", f.scene_file, e.what()));
        }
        if (!patch.is_object()) {
            return std::unexpected(fmt::format(
                "--scene {}: must be a JSON object (a merge patch of the scene document)",
                f.scene_file));
        }
        scene.merge_patch(patch);
    }
    auto checked = protocol::apply_scene_patch(protocol::default_scene_json(), scene);
    if (!checked) {
        return std::unexpected(
            fmt::format("{}scene.{}: {}",
                        f.scene_file.empty() ? std::string() : "--scene " + f.scene_file + ": ",
                        checked.error().field, checked.error().message));
    }
    return ScenePatch{std::move(scene), checked->scene};
}

}  // namespace tc::cli
