#include "drive_control.hpp"

#include <fmt/format.h>

#include <algorithm>
#include <array>
#include <cmath>

#include <glm/geometric.hpp>
#include <glm/gtc/constants.hpp>
#include <glm/gtx/rotate_vector.hpp>

namespace tc::cli {

std::string_view to_string(Action a) {
    switch (a) {
#define TC_X(name, text) \
    case Action::name:   \
        return #name;
        TC_DRIVE_ACTIONS(TC_X)
#undef TC_X
    }
    return "?";
}

std::string_view describe(Action a) {
    switch (a) {
#define TC_X(name, text) \
    case Action::name:   \
        return text;
        TC_DRIVE_ACTIONS(TC_X)
#undef TC_X
    }
    return "?";
}

namespace {

struct KeyBinding {
    char key;
    Action action;
};
constexpr KeyBinding kKeys[] = {
    {'a', Action::orbit_left},
    {'d', Action::orbit_right},
    {'w', Action::orbit_up},
    {'s', Action::orbit_down},
    {'h', Action::pan_left},
    {'l', Action::pan_right},
    {'k', Action::pan_up},
    {'j', Action::pan_down},
    {'+', Action::zoom_in},
    {'=', Action::zoom_in},
    {'-', Action::zoom_out},
    {'_', Action::zoom_out},
    {'r', Action::reset_view},
    {'1', Action::toggle_filter_x},
    {'2', Action::toggle_filter_y},
    {'3', Action::toggle_filter_z},
    {'f', Action::toggle_filter_mode},
    {'0', Action::clear_filters},
    {'o', Action::toggle_lens},
    {'m', Action::toggle_mri},
    {']', Action::next_preset},
    {'p', Action::next_preset},
    {'[', Action::previous_preset},
    {'z', Action::toggle_lossless},
    {'b', Action::save_bookmark},
    {'g', Action::grant_floor},
    {'t', Action::take_floor},
    {'?', Action::help},
    {'q', Action::quit},
    {'Q', Action::quit},
};

constexpr std::array<std::string_view, 4> kPresets = {"interactive", "balanced", "refined",
                                                      "reference"};

}  // namespace

std::optional<Action> action_for_key(char key) {
    for (const auto& k : kKeys) {
        if (k.key == key)
            return k.action;
    }
    return std::nullopt;
}

bool is_camera_action(Action a) {
    switch (a) {
        case Action::orbit_left:
        case Action::orbit_right:
        case Action::orbit_up:
        case Action::orbit_down:
        case Action::pan_left:
        case Action::pan_right:
        case Action::pan_up:
        case Action::pan_down:
        case Action::zoom_in:
        case Action::zoom_out:
        case Action::reset_view:
            return true;
        default:
            return false;
    }
}

std::string key_help() {
    return "Keys:\n"
           "  a d w s, arrows   orbit left, right, up, down\n"
           "  h l k j           pan left, right, up, down\n"
           "  + -               zoom in, out (also = and _)\n"
           "  r                 back to the starting view\n"
           "  1 2 3             directional filter on/off: left-right (x, red), "
           "anterior-posterior\n"
           "                    (y, green), superior-inferior (z, blue)\n"
           "  f                 the filters keep / hide what they select\n"
           "  0                 remove every filter\n"
           "  o                 magic lens on/off (centre of the view; with the MRI on, the DTI\n"
           "                    shows inside it)\n"
           "  m                 structural MRI layer on/off\n"
           "  ] or p, [         next, previous quality preset (interactive, balanced, refined,\n"
           "                    reference)\n"
           "  z                 lossless PNG after each settled frame on/off\n"
           "  b                 review session (drive --share): save a bookmark of the view\n"
           "  g                 review session: grant the floor to the oldest requester\n"
           "  t                 review session: take the floor back\n"
           "  ?                 these keys\n"
           "  q, Ctrl-C         quit\n"
           "In the window: the same keys, drag with the left button to orbit, with the right\n"
           "button to pan, the wheel to zoom.\n";
}

std::vector<Action> KeyDecoder::feed(std::string_view bytes) {
    std::vector<Action> out;
    pending_.append(bytes);
    std::size_t i = 0;
    while (i < pending_.size()) {
        const char c = pending_[i];
        if (c == '\x1b') {
            if (i + 1 >= pending_.size())
                break;  // wait for the rest
            const char kind = pending_[i + 1];
            if (kind != '[' && kind != 'O') {
                i += 1;  // a lone escape
                continue;
            }
            // ESC [ params final: skip parameters (digits, ';') up to the final byte.
            std::size_t j = i + 2;
            while (j < pending_.size() &&
                   (std::isdigit(static_cast<unsigned char>(pending_[j])) || pending_[j] == ';'))
                ++j;
            if (j >= pending_.size())
                break;  // incomplete
            switch (pending_[j]) {
                case 'A':
                    out.push_back(Action::orbit_up);
                    break;
                case 'B':
                    out.push_back(Action::orbit_down);
                    break;
                case 'C':
                    out.push_back(Action::orbit_right);
                    break;
                case 'D':
                    out.push_back(Action::orbit_left);
                    break;
                default:
                    break;  // another key (F1, Home, ...): ignored
            }
            i = j + 1;
            continue;
        }
        if (auto a = action_for_key(c))
            out.push_back(*a);
        ++i;
    }
    pending_.erase(0, i);
    return out;
}

// ---- camera ---------------------------------------------------------------------------------

namespace {

glm::dvec3 d(const glm::vec3& v) {
    return glm::dvec3(v);
}

struct Frame {
    glm::dvec3 forward, right, up;  // unit; up orthogonal to forward
    double distance;
};

Frame frame_of(const protocol::Camera& c) {
    Frame f;
    const glm::dvec3 view = d(c.target) - d(c.eye);
    f.distance = glm::length(view);
    f.forward = f.distance > 0.0 ? view / f.distance : glm::dvec3(0, 0, -1);
    glm::dvec3 right = glm::cross(f.forward, d(c.up));
    if (glm::length(right) < 1e-9)  // up parallel to the view: pick any right
        right = glm::cross(f.forward,
                           std::abs(f.forward.z) < 0.9 ? glm::dvec3(0, 0, 1) : glm::dvec3(0, 1, 0));
    f.right = glm::normalize(right);
    f.up = glm::cross(f.right, f.forward);
    return f;
}

}  // namespace

protocol::Camera orbit(const protocol::Camera& c, double yaw_deg, double pitch_deg) {
    const Frame f = frame_of(c);
    glm::dvec3 offset = d(c.eye) - d(c.target);
    glm::dvec3 up = d(c.up);
    // Yaw about the camera's up vector as given (a turntable about the scene's up axis).
    const glm::dvec3 yaw_axis = glm::length(up) > 0.0 ? glm::normalize(up) : f.up;
    offset = glm::rotate(offset, glm::radians(-yaw_deg), yaw_axis);
    glm::dvec3 right = glm::rotate(f.right, glm::radians(-yaw_deg), yaw_axis);
    glm::dvec3 cam_up = glm::rotate(f.up, glm::radians(-yaw_deg), yaw_axis);
    // Pitch about the (turned) right axis; the camera's up turns with it.
    offset = glm::rotate(offset, glm::radians(-pitch_deg), right);
    cam_up = glm::rotate(cam_up, glm::radians(-pitch_deg), right);
    protocol::Camera out = c;
    out.eye = glm::vec3(d(c.target) + offset);
    // Keep the given up while it is safely away from the view direction (a turntable), else
    // take the turned one.
    const glm::dvec3 fwd = glm::normalize(-offset);
    if (std::abs(glm::dot(fwd, yaw_axis)) > 0.98)
        out.up = glm::vec3(glm::normalize(cam_up));
    return out;
}

protocol::Camera pan(const protocol::Camera& c, double dx, double dy) {
    const Frame f = frame_of(c);
    const double h = 2.0 * f.distance * std::tan(glm::radians(static_cast<double>(c.fov_deg)) / 2);
    const glm::dvec3 move = (f.right * dx + f.up * dy) * h;
    protocol::Camera out = c;
    out.eye = glm::vec3(d(c.eye) + move);
    out.target = glm::vec3(d(c.target) + move);
    return out;
}

protocol::Camera zoom(const protocol::Camera& c, double factor) {
    if (!(factor > 0.0))
        return c;
    const glm::dvec3 offset = d(c.eye) - d(c.target);
    const double dist = glm::length(offset);
    if (dist <= 0.0)
        return c;
    const double next = std::max(1.0, dist / factor);
    protocol::Camera out = c;
    out.eye = glm::vec3(d(c.target) + offset * (next / dist));
    return out;
}

protocol::Camera fit_aspect(const protocol::Camera& c, double aspect) {
    if (!(aspect > 0.0) || aspect >= 1.0)
        return c;  // wider than tall: the vertical fit already holds
    // The horizontal half-angle shrinks with the aspect; move back so tan(h/2) * dist keeps.
    return zoom(c, aspect);
}

// ---- scene ----------------------------------------------------------------------------------

DriveScene::DriveScene(protocol::Camera home, DriveSteps steps)
    : home_(home), camera_(home), steps_(steps) {}

nlohmann::json DriveScene::set_camera(const protocol::Camera& c) {
    camera_ = c;
    return {{"camera", protocol::camera_to_json(c)}};
}

protocol::Camera DriveScene::moved(Action a) const {
    switch (a) {
        case Action::orbit_left:
            return orbit(camera_, -steps_.orbit_deg, 0);
        case Action::orbit_right:
            return orbit(camera_, steps_.orbit_deg, 0);
        case Action::orbit_up:
            return orbit(camera_, 0, steps_.orbit_deg);
        case Action::orbit_down:
            return orbit(camera_, 0, -steps_.orbit_deg);
        case Action::pan_left:
            return pan(camera_, -steps_.pan, 0);
        case Action::pan_right:
            return pan(camera_, steps_.pan, 0);
        case Action::pan_up:
            return pan(camera_, 0, steps_.pan);
        case Action::pan_down:
            return pan(camera_, 0, -steps_.pan);
        case Action::zoom_in:
            return zoom(camera_, steps_.zoom);
        case Action::zoom_out:
            return zoom(camera_, 1.0 / steps_.zoom);
        case Action::reset_view:
            return home_;
        default:
            return camera_;
    }
}

std::string_view DriveScene::preset() const {
    return kPresets[static_cast<std::size_t>(preset_)];
}

bool DriveScene::set_preset(std::string_view name) {
    for (std::size_t i = 0; i < kPresets.size(); ++i) {
        if (kPresets[i] == name) {
            preset_ = static_cast<int>(i);
            return true;
        }
    }
    return false;
}

nlohmann::json DriveScene::filters_json() const {
    static constexpr float kDirs[3][3] = {{1, 0, 0}, {0, 1, 0}, {0, 0, 1}};
    nlohmann::json filters = nlohmann::json::array();
    for (int i = 0; i < 3; ++i) {
        if (!filter_[i])
            continue;
        filters.push_back({{"direction", {kDirs[i][0], kDirs[i][1], kDirs[i][2]}},
                           {"cutoff_deg", 30},
                           {"sharpness", 0.5},
                           {"hide", hide_}});
    }
    return filters;
}

nlohmann::json DriveScene::apply(Action a) {
    const int n = static_cast<int>(kPresets.size());
    switch (a) {
        case Action::toggle_filter_x:
        case Action::toggle_filter_y:
        case Action::toggle_filter_z: {
            const int i = static_cast<int>(a) - static_cast<int>(Action::toggle_filter_x);
            filter_[i] = !filter_[i];
            return {{"dti", {{"filters", filters_json()}}}};
        }
        case Action::toggle_filter_mode:
            hide_ = !hide_;
            return {{"dti", {{"filters", filters_json()}}}};
        case Action::clear_filters:
            filter_[0] = filter_[1] = filter_[2] = false;
            return {{"dti", {{"filters", filters_json()}}}};
        case Action::toggle_lens:
            lens_ = !lens_;
            return {{"lens", {{"enabled", lens_}}}};
        case Action::toggle_mri:
            mri_ = !mri_;
            return {{"mri", {{"enabled", mri_}}}};
        case Action::next_preset:
            preset_ = (preset_ + 1) % n;
            return {{"quality", {{"preset", preset()}}}};
        case Action::previous_preset:
            preset_ = (preset_ + n - 1) % n;
            return {{"quality", {{"preset", preset()}}}};
        default:
            return nullptr;
    }
}

std::string DriveScene::describe() const {
    std::string filters;
    static constexpr char kAxis[3] = {'x', 'y', 'z'};
    for (int i = 0; i < 3; ++i) {
        if (filter_[i]) {
            if (!filters.empty())
                filters += ',';
            filters += kAxis[i];
        }
    }
    return fmt::format("filters {} {} | lens {} | mri {} | preset {}",
                       filters.empty() ? "none" : filters, hide_ ? "hide" : "keep",
                       lens_ ? "on" : "off", mri_ ? "on" : "off", preset());
}

}  // namespace tc::cli
