#include "spacemouse.hpp"

#include <fmt/format.h>
#include <algorithm>
#include <charconv>
#include <cmath>
#include <numbers>
#include <utility>

#include <glm/geometric.hpp>
#include <glm/vec3.hpp>

namespace tc::client::spacemouse {

// ---- Devices -------------------------------------------------------------------------------

namespace {

constexpr DeviceInfo kDevices[] = {
    // The Logitech-era devices: split reports (1 translation, 2 rotation, 3 buttons).
    {kVendorLogitech, 0xc603, "SpaceMouse Plus XT (USB)", ReportStyle::split},
    {kVendorLogitech, 0xc605, "CadMan", ReportStyle::split},
    {kVendorLogitech, 0xc606, "SpaceMouse Classic (USB)", ReportStyle::split},
    {kVendorLogitech, 0xc621, "SpaceBall 5000 (USB)", ReportStyle::split},
    {kVendorLogitech, 0xc623, "SpaceTraveler", ReportStyle::split},
    {kVendorLogitech, 0xc625, "SpacePilot", ReportStyle::split},
    {kVendorLogitech, 0xc626, "SpaceNavigator", ReportStyle::split},
    {kVendorLogitech, 0xc627, "SpaceExplorer", ReportStyle::split},
    {kVendorLogitech, 0xc628, "SpaceNavigator for Notebooks", ReportStyle::split},
    {kVendorLogitech, 0xc629, "SpacePilot Pro", ReportStyle::split},
    {kVendorLogitech, 0xc62b, "SpaceMouse Pro", ReportStyle::split},
    // 3Dconnexion's own vendor id: mostly one combined report 1.
    {kVendor3Dconnexion, 0xc62e, "SpaceMouse Wireless (cable)", ReportStyle::combined},
    {kVendor3Dconnexion, 0xc62f, "SpaceMouse Wireless (receiver)", ReportStyle::combined},
    {kVendor3Dconnexion, 0xc631, "SpaceMouse Pro Wireless (cable)", ReportStyle::combined},
    {kVendor3Dconnexion, 0xc632, "SpaceMouse Pro Wireless (receiver)", ReportStyle::combined},
    {kVendor3Dconnexion, 0xc633, "SpaceMouse Enterprise", ReportStyle::combined},
    {kVendor3Dconnexion, 0xc635, "SpaceMouse Compact", ReportStyle::split},
    {kVendor3Dconnexion, 0xc636, "SpaceMouse Module", ReportStyle::combined},
    {kVendor3Dconnexion, 0xc641, "SpaceMouse (USB)", ReportStyle::split},
    {kVendor3Dconnexion, 0xc652, "3Dconnexion Universal Receiver", ReportStyle::combined},
};

}  // namespace

std::span<const DeviceInfo> known_devices() {
    return kDevices;
}

DeviceMatch identify_device(std::uint16_t vendor_id, std::uint16_t product_id) {
    for (const DeviceInfo& d : kDevices) {
        if (d.vendor_id == vendor_id && d.product_id == product_id) {
            return {Support::known, &d, std::string(d.name)};
        }
    }
    if (vendor_id == kVendor3Dconnexion) {
        return {Support::probable, nullptr,
                fmt::format("3Dconnexion device {:04x}:{:04x} (not in the table, probably "
                            "supported)",
                            vendor_id, product_id)};
    }
    return {Support::unsupported, nullptr,
            fmt::format("{:04x}:{:04x} (not a 3Dconnexion 6-DOF device)", vendor_id, product_id)};
}

bool is_6dof_device(std::uint16_t vendor_id, std::uint16_t product_id) {
    return identify_device(vendor_id, product_id).support != Support::unsupported;
}

// ---- Reports -------------------------------------------------------------------------------

std::string_view to_string(ReportKind kind) {
    switch (kind) {
        case ReportKind::translation:
            return "translation";
        case ReportKind::rotation:
            return "rotation";
        case ReportKind::motion:
            return "motion";
        case ReportKind::buttons:
            return "buttons";
        case ReportKind::ignored:
            return "ignored";
    }
    return "?";
}

ReportParser::ReportParser(int axis_limit) : axis_limit_(std::max(axis_limit, 1)) {}

void ReportParser::reset() {
    axes_ = {};
    buttons_ = 0;
}

std::expected<ReportUpdate, std::string> ReportParser::feed(std::span<const std::uint8_t> report) {
    if (report.empty()) {
        return std::unexpected(std::string("empty report"));
    }
    const std::uint8_t id = report[0];
    const std::span<const std::uint8_t> payload = report.subspan(1);
    // Axis i of the payload (bytes 2i, 2i+1), int16 little-endian, clamped. The callers check
    // the length first.
    auto axis = [&](std::size_t i) {
        const auto lo = static_cast<std::uint16_t>(payload[2 * i]);
        const auto hi = static_cast<std::uint16_t>(payload[2 * i + 1]);
        const auto v = static_cast<std::int16_t>(static_cast<std::uint16_t>(lo | (hi << 8)));
        return std::clamp(static_cast<int>(v), -axis_limit_, axis_limit_);
    };
    ReportUpdate u;
    u.report_id = id;
    switch (id) {
        case 1:
            if (payload.size() >= 12) {
                u.kind = ReportKind::motion;
                for (std::size_t i = 0; i < 6; ++i) {
                    axes_[i] = axis(i);
                }
            } else if (payload.size() == 6) {
                u.kind = ReportKind::translation;
                for (std::size_t i = 0; i < 3; ++i) {
                    axes_[i] = axis(i);
                }
            } else if (payload.size() < 6) {
                return std::unexpected(fmt::format(
                    "report 1 (translation) too short: {} data bytes, needs 6", payload.size()));
            } else {
                return std::unexpected(fmt::format(
                    "report 1 garbled: {} data bytes, neither a translation (6) nor a combined "
                    "(12) report",
                    payload.size()));
            }
            return u;
        case 2:
            if (payload.size() < 6) {
                return std::unexpected(fmt::format(
                    "report 2 (rotation) too short: {} data bytes, needs 6", payload.size()));
            }
            u.kind = ReportKind::rotation;
            for (std::size_t i = 0; i < 3; ++i) {
                axes_[3 + i] = axis(i);
            }
            return u;
        case 3: {
            if (payload.empty()) {
                return std::unexpected(std::string("report 3 (buttons) has no data bytes"));
            }
            std::uint32_t mask = 0;
            const std::size_t n = std::min<std::size_t>(payload.size(), 4);
            for (std::size_t i = 0; i < n; ++i) {
                mask |= static_cast<std::uint32_t>(payload[i]) << (8 * i);
            }
            u.kind = ReportKind::buttons;
            const std::uint32_t changed = mask ^ buttons_;
            for (int b = 0; b < kMaxButtons; ++b) {
                if (changed & (1u << b)) {
                    u.edges.push_back({b, (mask & (1u << b)) != 0});
                }
            }
            buttons_ = mask;
            return u;
        }
        default:
            u.kind = ReportKind::ignored;
            return u;
    }
}

// ---- Motion ------------------------------------------------------------------------------

namespace {

bool finite_non_negative(double v) {
    return std::isfinite(v) && v >= 0.0;
}

}  // namespace

std::expected<void, std::string> validate(const MotionSettings& s) {
    auto fail = [](std::string m) { return std::unexpected(std::move(m)); };
    if (s.full_scale < 1 || s.full_scale > 32767) {
        return fail(fmt::format("full_scale {} is not in [1, 32767]", s.full_scale));
    }
    for (int i = 0; i < kAxes; ++i) {
        const int dz = s.dead_zone[static_cast<std::size_t>(i)];
        if (dz < 0 || dz >= s.full_scale) {
            return fail(
                fmt::format("dead_zone[{}] {} is not in [0, full_scale {})", i, dz, s.full_scale));
        }
    }
    if (!finite_non_negative(s.translation_sensitivity) ||
        !finite_non_negative(s.rotation_sensitivity)) {
        return fail("the sensitivities must be finite and >= 0");
    }
    if (!(s.max_patch_rate_hz > 0.0 && s.max_patch_rate_hz <= 1000.0)) {
        return fail(fmt::format("max_patch_rate_hz {} is not in (0, 1000]", s.max_patch_rate_hz));
    }
    if (!finite_non_negative(s.orbit_deg_per_s) || !finite_non_negative(s.pan_per_s) ||
        !finite_non_negative(s.zoom_per_s)) {
        return fail("orbit_deg_per_s, pan_per_s and zoom_per_s must be finite and >= 0");
    }
    if (!(std::isfinite(s.min_distance) && std::isfinite(s.max_distance) && s.min_distance > 0.0f &&
          s.min_distance <= s.max_distance)) {
        return fail("the distance limits must satisfy 0 < min_distance <= max_distance");
    }
    if (!(std::isfinite(s.max_coordinate) && s.max_coordinate > 0.0f)) {
        return fail("max_coordinate must be > 0");
    }
    if (!(s.pole_margin_deg > 0.0f && s.pole_margin_deg <= 45.0f)) {
        return fail(fmt::format("pole_margin_deg {} is not in (0, 45]", s.pole_margin_deg));
    }
    if (!(std::isfinite(s.max_step_s) && s.max_step_s > 0.0)) {
        return fail("max_step_s must be > 0");
    }
    return {};
}

float normalize_axis(int raw, int axis, const MotionSettings& s) {
    if (axis < 0 || axis >= kAxes || s.full_scale < 1) {
        return 0.0f;
    }
    const auto i = static_cast<std::size_t>(axis);
    const int v = std::clamp(raw, -s.full_scale, s.full_scale);
    const int dz = std::clamp(s.dead_zone[i], 0, s.full_scale - 1);
    const int a = v < 0 ? -v : v;
    if (a <= dz) {
        return 0.0f;
    }
    float n = static_cast<float>(a - dz) / static_cast<float>(s.full_scale - dz);
    n = std::min(n, 1.0f);
    if (v < 0) {
        n = -n;
    }
    return s.invert[i] ? -n : n;
}

CameraMotion& CameraMotion::operator+=(const CameraMotion& o) {
    yaw += o.yaw;
    pitch += o.pitch;
    pan_right += o.pan_right;
    pan_up += o.pan_up;
    zoom += o.zoom;
    return *this;
}

bool CameraMotion::is_zero() const {
    return yaw == 0.0f && pitch == 0.0f && pan_right == 0.0f && pan_up == 0.0f && zoom == 0.0f;
}

CameraMotion operator+(CameraMotion a, const CameraMotion& b) {
    return a += b;
}

CameraMotion motion_from_axes(const Axes& axes, double dt_s, const MotionSettings& s) {
    CameraMotion m;
    if (!(dt_s > 0.0) || !std::isfinite(dt_s)) {
        return m;
    }
    auto n = [&](int axis) {
        return normalize_axis(axes[static_cast<std::size_t>(axis)], axis, s);
    };
    const float dt = static_cast<float>(dt_s);
    const float t = s.translation_sensitivity * dt;
    const float r =
        s.rotation_sensitivity * dt * s.orbit_deg_per_s * std::numbers::pi_v<float> / 180.0f;
    // Object mode (see the header): the volume follows the cap, the camera moves the other way.
    m.yaw = n(rz) * r;
    m.pitch = n(rx) * r;
    m.pan_right = -n(tx) * s.pan_per_s * t;
    m.pan_up = n(ty) * s.pan_per_s * t;
    m.zoom = n(tz) * s.zoom_per_s * t;
    return m;
}

namespace {

using dvec3 = glm::dvec3;

/// Some unit vector perpendicular to the unit vector `v`.
dvec3 any_perpendicular(const dvec3& v) {
    const dvec3 a = std::abs(v.x) < 0.9 ? dvec3(1, 0, 0) : dvec3(0, 1, 0);
    return glm::normalize(glm::cross(v, a));
}

/// Rotates v about the unit axis k by angle a (Rodrigues).
dvec3 rotate(const dvec3& v, double a, const dvec3& k) {
    const double c = std::cos(a);
    const double s = std::sin(a);
    return v * c + glm::cross(k, v) * s + k * glm::dot(k, v) * (1.0 - c);
}

constexpr double kParallel = 1e-6;  // |cross| of unit vectors below this: parallel

}  // namespace

glm::vec3 orbit_axis_for(const protocol::Camera& camera) {
    const dvec3 offset = dvec3(camera.eye) - dvec3(camera.target);
    const double dist = glm::length(offset);
    const dvec3 dir = dist > 1e-9 ? offset / dist : dvec3(0, 0, 1);
    const double up_len = glm::length(dvec3(camera.up));
    if (!(up_len > 1e-9) || !std::isfinite(up_len)) {
        return glm::vec3(any_perpendicular(dir));
    }
    const dvec3 up = dvec3(camera.up) / up_len;
    if (glm::length(glm::cross(dir, up)) < kParallel) {
        return glm::vec3(any_perpendicular(dir));
    }
    return glm::vec3(up);
}

protocol::Camera apply_motion(const protocol::Camera& camera, const CameraMotion& m,
                              const glm::vec3& orbit_up, const MotionSettings& s) {
    const dvec3 target0(camera.target);
    dvec3 offset = dvec3(camera.eye) - target0;
    double dist = glm::length(offset);
    dvec3 dir = dist > 1e-9 ? offset / dist : dvec3(0, 0, 1);
    if (!(dist > 1e-9)) {
        dist = s.min_distance;
    }
    dvec3 up(orbit_up);
    const double up_len = glm::length(up);
    up = up_len > 1e-9 && std::isfinite(up_len) ? up / up_len : dvec3(0, 1, 0);
    if (glm::length(glm::cross(dir, up)) < kParallel) {
        up = any_perpendicular(dir);
    }

    // Orbit: yaw about the up axis, then pitch (elevation), stopped short of the poles.
    if (m.yaw != 0.0f) {
        dir = glm::normalize(rotate(dir, static_cast<double>(m.yaw), up));
    }
    if (m.pitch != 0.0f) {
        const double limit = std::numbers::pi / 2.0 -
                             static_cast<double>(s.pole_margin_deg) * std::numbers::pi / 180.0;
        const double elevation = std::asin(std::clamp(glm::dot(dir, up), -1.0, 1.0));
        const double wanted = std::clamp(elevation + static_cast<double>(m.pitch), -limit, limit);
        const dvec3 horizontal = dir - up * glm::dot(dir, up);
        const double h = glm::length(horizontal);
        if (h > kParallel) {
            dir = glm::normalize((horizontal / h) * std::cos(wanted) + up * std::sin(wanted));
        }
    }

    const dvec3 forward = -dir;
    const dvec3 right = glm::normalize(glm::cross(forward, up));
    const dvec3 cam_up = glm::normalize(glm::cross(right, forward));

    // Pan: eye and target together, in the view plane, by multiples of the distance.
    dvec3 target =
        target0 +
        (right * static_cast<double>(m.pan_right) + cam_up * static_cast<double>(m.pan_up)) * dist;
    const double lim = s.max_coordinate;
    target = glm::clamp(target, dvec3(-lim), dvec3(lim));

    // Zoom: dolly along the view direction.
    const double new_dist =
        std::clamp(dist * std::exp(-static_cast<double>(m.zoom)),
                   static_cast<double>(s.min_distance), static_cast<double>(s.max_distance));

    protocol::Camera out = camera;
    out.target = glm::vec3(target);
    out.eye = glm::vec3(target + dir * new_dist);
    out.up = glm::vec3(cam_up);
    return out;
}

nlohmann::json camera_patch_json(const protocol::Camera& camera) {
    return nlohmann::json{{"camera", protocol::camera_to_json(camera)}};
}

PatchRateLimiter::PatchRateLimiter(double max_rate_hz)
    : period_(std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(
          1.0 / (std::isfinite(max_rate_hz) && max_rate_hz > 1e-3 ? max_rate_hz : 1e-3)))) {}

std::optional<CameraMotion> PatchRateLimiter::take(Clock::time_point now) {
    if (pending_.is_zero()) {
        return std::nullopt;
    }
    if (last_ && now - *last_ < period_) {
        return std::nullopt;
    }
    last_ = now;
    return std::exchange(pending_, CameraMotion{});
}

PatchRateLimiter::Clock::time_point PatchRateLimiter::next_allowed() const {
    return last_ ? *last_ + period_ : Clock::time_point::min();
}

// ---- Buttons -----------------------------------------------------------------------------

namespace {

constexpr std::pair<Action, std::string_view> kActionNames[] = {
    {Action::none, "none"},
    {Action::next_preset, "next_preset"},
    {Action::previous_preset, "previous_preset"},
    {Action::reset_view, "reset_view"},
    {Action::toggle_lens, "toggle_lens"},
    {Action::snapshot, "snapshot"},
};

}  // namespace

std::string_view to_string(Action action) {
    for (const auto& [a, name] : kActionNames) {
        if (a == action) {
            return name;
        }
    }
    return "?";
}

std::optional<Action> parse_action(std::string_view name) {
    for (const auto& [a, n] : kActionNames) {
        if (n == name) {
            return a;
        }
    }
    return std::nullopt;
}

ButtonMap default_button_map() {
    ButtonMap map{};
    map.fill(Action::none);
    map[0] = Action::next_preset;
    map[1] = Action::reset_view;
    return map;
}

std::expected<void, std::string> parse_button_binding(std::string_view text, ButtonMap& map) {
    const auto eq = text.find('=');
    if (eq == std::string_view::npos) {
        return std::unexpected(
            fmt::format("button binding \"{}\" is not BUTTON=ACTION (e.g. 2=toggle_lens)", text));
    }
    const std::string_view num = text.substr(0, eq);
    const std::string_view name = text.substr(eq + 1);
    int button = -1;
    const auto [end, ec] = std::from_chars(num.data(), num.data() + num.size(), button);
    if (ec != std::errc{} || end != num.data() + num.size() || button < 0 ||
        button >= kMaxButtons) {
        return std::unexpected(fmt::format("button binding \"{}\": the button must be 0 to {}",
                                           text, kMaxButtons - 1));
    }
    const auto action = parse_action(name);
    if (!action) {
        std::string names;
        for (const auto& [a, n] : kActionNames) {
            names += names.empty() ? "" : ", ";
            names += n;
        }
        return std::unexpected(fmt::format(
            "button binding \"{}\": unknown action \"{}\" (one of {})", text, name, names));
    }
    map[static_cast<std::size_t>(button)] = *action;
    return {};
}

// ---- The device as a whole ----------------------------------------------------------------

std::expected<SpaceMouse, std::string> SpaceMouse::create(std::unique_ptr<HidSource> source,
                                                          const SpaceMouseSettings& settings,
                                                          const protocol::Camera& camera,
                                                          NowFn now) {
    if (!source) {
        return std::unexpected(std::string("SpaceMouse: no HID source"));
    }
    if (!now) {
        return std::unexpected(std::string("SpaceMouse: no clock"));
    }
    if (auto ok = validate(settings.motion); !ok) {
        return std::unexpected("SpaceMouse settings: " + ok.error());
    }
    return SpaceMouse(std::move(source), settings, camera, std::move(now));
}

SpaceMouse::SpaceMouse(std::unique_ptr<HidSource> source, const SpaceMouseSettings& settings,
                       const protocol::Camera& camera, NowFn now)
    : source_(std::move(source)),
      settings_(settings),
      parser_(settings.motion.full_scale),
      limiter_(settings.motion.max_patch_rate_hz),
      camera_(camera),
      orbit_up_(orbit_axis_for(camera)),
      now_(std::move(now)),
      last_integration_(now_()) {}

bool SpaceMouse::moving() const {
    return !motion_from_axes(parser_.axes(), 1.0, settings_.motion).is_zero();
}

void SpaceMouse::integrate(Clock::time_point now) {
    if (now <= last_integration_) {
        return;
    }
    const double dt = std::min(std::chrono::duration<double>(now - last_integration_).count(),
                               settings_.motion.max_step_s);
    last_integration_ = now;
    if (moving()) {
        limiter_.add(motion_from_axes(parser_.axes(), dt, settings_.motion));
    }
}

std::optional<events::CameraPatch> SpaceMouse::take_patch(Clock::time_point now) {
    const auto m = limiter_.take(now);
    if (!m) {
        return std::nullopt;
    }
    camera_ = apply_motion(camera_, *m, orbit_up_, settings_.motion);
    ++stats_.patches;
    return events::CameraPatch{camera_, *m};
}

void SpaceMouse::set_camera(const protocol::Camera& camera) {
    camera_ = camera;
    orbit_up_ = orbit_axis_for(camera);
    limiter_.clear();
    // A patch already queued was computed from the old camera: it must not undo this one.
    std::erase_if(queue_,
                  [](const Event& e) { return std::holds_alternative<events::CameraPatch>(e); });
    last_integration_ = std::max(last_integration_, now_());
}

Event SpaceMouse::poll(std::chrono::milliseconds timeout) {
    auto pop = [this]() {
        Event e = std::move(queue_.front());
        queue_.pop_front();
        return e;
    };
    if (!queue_.empty()) {
        return pop();
    }
    auto now = now_();
    integrate(now);
    if (auto p = take_patch(now)) {
        return *p;
    }

    // Wait for a report, but while moving no longer than until the next patch may go out (a
    // millisecond when one may go out now: the motion that starts with it, to be sent at once).
    auto wait = std::max(timeout, std::chrono::milliseconds(0));
    if (moving() || !limiter_.pending().is_zero()) {
        const auto due = limiter_.next_allowed();
        const auto until = due > now ? std::chrono::ceil<std::chrono::milliseconds>(due - now)
                                     : std::chrono::milliseconds(1);
        wait = std::min(wait, until);
    }

    auto report = source_->read_report(wait);
    if (!report) {
        if (connected_) {
            integrate(now_());
            connected_ = false;
            parser_.reset();
            queue_.push_back(events::DeviceLost{report.error()});
        }
    } else {
        if (!connected_) {
            connected_ = true;
            parser_.reset();
            queue_.push_back(events::DeviceArrived{source_->description()});
        }
        if (report->has_value()) {
            integrate(now_());  // the axes held so far, before the report changes them
            auto update = parser_.feed(**report);
            if (!update) {
                ++stats_.rejected;
                stats_.last_rejection = std::move(update.error());
            } else {
                ++stats_.reports;
                for (const ButtonEdge& e : update->edges) {
                    if (e.pressed) {
                        queue_.push_back(events::Button{
                            e.button, settings_.buttons[static_cast<std::size_t>(e.button)]});
                    }
                }
            }
        }
    }

    now = now_();
    integrate(now);
    if (auto p = take_patch(now)) {
        queue_.push_back(*p);
    }
    if (queue_.empty()) {
        return events::Nothing{};
    }
    return pop();
}

}  // namespace tc::client::spacemouse
