#include "tensorcast/protocol/scene.hpp"

#include <fmt/format.h>
#include <cmath>

#include <glm/geometric.hpp>

namespace tc::protocol {
namespace {

using nlohmann::json;

std::unexpected<FieldError> fail(std::string field, std::string message) {
    return std::unexpected(FieldError{std::move(field), std::move(message)});
}

std::string join(const std::string& parent, const char* name) {
    return parent.empty() ? std::string(name) : parent + "." + name;
}

/// Rejects members of `obj` not in `allowed`.
std::expected<void, FieldError> only_fields(const json& obj, const std::string& path,
                                            std::initializer_list<const char*> allowed) {
    for (const auto& [key, value] : obj.items()) {
        bool known = false;
        for (const char* name : allowed) {
            known = known || key == name;
        }
        if (!known) {
            return fail(path.empty() ? key : path + "." + key, "unknown field");
        }
    }
    return {};
}

std::expected<float, FieldError> number(const json& v, const std::string& path, double lo,
                                        double hi) {
    if (!v.is_number()) {
        return fail(path, "must be a number");
    }
    const double d = v.get<double>();
    if (!std::isfinite(d) || d < lo || d > hi) {
        return fail(path, fmt::format("must be a finite number in [{}, {}]", lo, hi));
    }
    return static_cast<float>(d);
}

std::expected<int, FieldError> integer(const json& v, const std::string& path, int lo, int hi) {
    if (!v.is_number_integer() && !v.is_number_unsigned()) {
        return fail(path, "must be an integer");
    }
    // Compare as double: a huge unsigned value must not wrap into range.
    const double d = v.get<double>();
    if (d < lo || d > hi) {
        return fail(path, fmt::format("must be an integer in [{}, {}]", lo, hi));
    }
    return v.get<int>();
}

std::expected<glm::vec3, FieldError> vec3(const json& v, const std::string& path) {
    if (!v.is_array() || v.size() != 3) {
        return fail(path, "must be an array of 3 numbers");
    }
    glm::vec3 out;
    for (int i = 0; i < 3; ++i) {
        auto c = number(v[static_cast<size_t>(i)], fmt::format("{}[{}]", path, i), -1e6, 1e6);
        if (!c) {
            return std::unexpected(c.error());
        }
        out[i] = *c;
    }
    return out;
}

std::expected<Camera, FieldError> camera_from_json(const json& v, const std::string& path) {
    if (!v.is_object()) {
        return fail(path, "must be an object or null");
    }
    if (auto ok = only_fields(v, path, {"eye", "target", "up", "fov_deg"}); !ok) {
        return std::unexpected(ok.error());
    }
    for (const char* required : {"eye", "target", "up"}) {
        if (!v.contains(required)) {
            return fail(join(path, required), "is required in a camera");
        }
    }
    Camera cam;
    auto eye = vec3(v["eye"], join(path, "eye"));
    if (!eye)
        return std::unexpected(eye.error());
    auto target = vec3(v["target"], join(path, "target"));
    if (!target)
        return std::unexpected(target.error());
    auto up = vec3(v["up"], join(path, "up"));
    if (!up)
        return std::unexpected(up.error());
    cam.eye = *eye;
    cam.target = *target;
    cam.up = *up;
    if (v.contains("fov_deg")) {
        auto fov = number(v["fov_deg"], join(path, "fov_deg"), 1.0, 170.0);
        if (!fov)
            return std::unexpected(fov.error());
        cam.fov_deg = *fov;
    }
    const glm::vec3 forward = cam.target - cam.eye;
    if (glm::length(forward) < 1e-3f) {
        return fail(join(path, "target"), "must differ from camera.eye");
    }
    const float up_len = glm::length(cam.up);
    if (up_len < 1e-6f) {
        return fail(join(path, "up"), "must not be the zero vector");
    }
    const float sin_angle = glm::length(glm::cross(glm::normalize(forward), cam.up / up_len));
    if (sin_angle < 1e-3f) {
        return fail(join(path, "up"), "must not be parallel to the view direction");
    }
    return cam;
}

}  // namespace

json default_scene_json() {
    return scene_to_json(Scene{});
}

json camera_to_json(const Camera& c) {
    return json{{"eye", {c.eye.x, c.eye.y, c.eye.z}},
                {"target", {c.target.x, c.target.y, c.target.z}},
                {"up", {c.up.x, c.up.y, c.up.z}},
                {"fov_deg", c.fov_deg}};
}

json scene_to_json(const Scene& s) {
    json doc{{"viewport", {{"width", s.viewport.width}, {"height", s.viewport.height}}},
             {"fa_ramp",
              {{"low", s.fa_ramp.low},
               {"high", s.fa_ramp.high},
               {"max_opacity", s.fa_ramp.max_opacity}}},
             {"samples_per_voxel", s.samples_per_voxel},
             {"background", s.background}};
    if (s.camera) {
        doc["camera"] = camera_to_json(*s.camera);
    }
    return doc;
}

std::expected<Scene, FieldError> scene_from_json(const json& doc) {
    if (!doc.is_object()) {
        return fail("scene", "must be an object");
    }
    if (auto ok = only_fields(doc, "",
                              {"viewport", "camera", "fa_ramp", "samples_per_voxel", "background"});
        !ok) {
        return std::unexpected(ok.error());
    }
    Scene s;
    if (auto it = doc.find("viewport"); it != doc.end()) {
        if (!it->is_object())
            return fail("viewport", "must be an object");
        if (auto ok = only_fields(*it, "viewport", {"width", "height"}); !ok) {
            return std::unexpected(ok.error());
        }
        if (it->contains("width")) {
            auto w = integer((*it)["width"], "viewport.width", 1, kMaxViewportSide);
            if (!w)
                return std::unexpected(w.error());
            s.viewport.width = *w;
        }
        if (it->contains("height")) {
            auto h = integer((*it)["height"], "viewport.height", 1, kMaxViewportSide);
            if (!h)
                return std::unexpected(h.error());
            s.viewport.height = *h;
        }
    }
    if (auto it = doc.find("camera"); it != doc.end() && !it->is_null()) {
        auto cam = camera_from_json(*it, "camera");
        if (!cam)
            return std::unexpected(cam.error());
        s.camera = *cam;
    }
    if (auto it = doc.find("fa_ramp"); it != doc.end()) {
        if (!it->is_object())
            return fail("fa_ramp", "must be an object");
        if (auto ok = only_fields(*it, "fa_ramp", {"low", "high", "max_opacity"}); !ok) {
            return std::unexpected(ok.error());
        }
        if (it->contains("low")) {
            auto v = number((*it)["low"], "fa_ramp.low", 0.0, 1.0);
            if (!v)
                return std::unexpected(v.error());
            s.fa_ramp.low = *v;
        }
        if (it->contains("high")) {
            auto v = number((*it)["high"], "fa_ramp.high", 0.0, 1.0);
            if (!v)
                return std::unexpected(v.error());
            s.fa_ramp.high = *v;
        }
        if (it->contains("max_opacity")) {
            auto v = number((*it)["max_opacity"], "fa_ramp.max_opacity", 0.0, 1.0);
            if (!v)
                return std::unexpected(v.error());
            s.fa_ramp.max_opacity = *v;
        }
        if (!(s.fa_ramp.low < s.fa_ramp.high)) {
            return fail("fa_ramp.high", "must be greater than fa_ramp.low");
        }
    }
    if (auto it = doc.find("samples_per_voxel"); it != doc.end()) {
        auto v = number(*it, "samples_per_voxel", kMinSamplesPerVoxel, kMaxSamplesPerVoxel);
        if (!v)
            return std::unexpected(v.error());
        s.samples_per_voxel = *v;
    }
    if (auto it = doc.find("background"); it != doc.end()) {
        if (!it->is_array() || it->size() != 4) {
            return fail("background", "must be an array of 4 numbers (RGBA in [0, 1])");
        }
        for (size_t i = 0; i < 4; ++i) {
            auto v = number((*it)[i], fmt::format("background[{}]", i), 0.0, 1.0);
            if (!v)
                return std::unexpected(v.error());
            s.background[i] = *v;
        }
    }
    return s;
}

std::expected<PatchedScene, FieldError> apply_scene_patch(const json& doc, const json& patch) {
    if (!patch.is_object()) {
        return fail("scene", "must be an object (a JSON merge patch of the scene)");
    }
    json next = doc;
    next.merge_patch(patch);
    auto scene = scene_from_json(next);
    if (!scene) {
        return std::unexpected(scene.error());
    }
    return PatchedScene{std::move(next), *scene};
}

}  // namespace tc::protocol
