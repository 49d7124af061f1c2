#pragma once
// 3Dconnexion SpaceMouse support for the client, without libusb: the device table, the HID
// report parser, the motion mapping onto tc::protocol::Camera, the patch rate limiter, the
// button actions, and `SpaceMouse`, which combines them over any `HidSource`. The libusb source
// (`UsbSpaceMouse`) is in spacemouse_usb.hpp.
//
// Raw axes are the device's HID axes: tx + = cap pushed right, ty + = cap pulled towards the
// user, tz + = cap pushed down; rx, ry, rz are rotations about those axes (right-handed): rx + =
// cap tilted towards the user, rz + = cap twisted clockwise seen from above. ry (roll) is parsed
// but does not move the camera.
//
// The mapping is "object mode" (3Dconnexion's default): the volume follows the cap. Pushing the
// cap right moves the volume right on screen (the camera pans left), pushing it forward moves
// the volume up, pushing it down zooms in; twisting it clockwise turns the volume clockwise
// seen from above (the camera orbits to its right), tilting it towards the user tips the
// volume's top towards the viewer (the camera orbits upwards). `MotionSettings::invert` flips
// any axis.

#include <array>
#include <chrono>
#include <cstdint>
#include <deque>
#include <expected>
#include <functional>
#include <memory>
#include <optional>
#include <span>
#include <string>
#include <string_view>
#include <variant>
#include <vector>

#include <glm/vec3.hpp>
#include <nlohmann/json.hpp>

#include "tensorcast/protocol/scene.hpp"

namespace tc::client::spacemouse {

// ---- Devices -------------------------------------------------------------------------------

inline constexpr std::uint16_t kVendorLogitech = 0x046d;     // the older, Logitech-era devices
inline constexpr std::uint16_t kVendor3Dconnexion = 0x256f;  // the newer ones

/// How a device sends its axes: `split` = report 1 translation, report 2 rotation (6 bytes
/// each); `combined` = one report 1 with all six axes (12 bytes). The parser tells them apart
/// by length, so this is only a hint.
enum class ReportStyle { split, combined };

struct DeviceInfo {
    std::uint16_t vendor_id;
    std::uint16_t product_id;
    std::string_view name;
    ReportStyle style;
};

/// The known 3Dconnexion 6-DOF controllers.
std::span<const DeviceInfo> known_devices();

enum class Support {
    known,        // in the table
    probable,     // 3Dconnexion's vendor id, a product id not in the table: probably works
    unsupported,  // not a 3Dconnexion 6-DOF device (Logitech's other products included)
};

struct DeviceMatch {
    Support support = Support::unsupported;
    /// The table entry for `known`; nullptr otherwise.
    const DeviceInfo* info = nullptr;
    /// "SpaceNavigator", "3Dconnexion device 256f:c6ff (not in the table, probably supported)", ...
    std::string name;
};

DeviceMatch identify_device(std::uint16_t vendor_id, std::uint16_t product_id);

/// True for `known` and `probable` devices.
bool is_6dof_device(std::uint16_t vendor_id, std::uint16_t product_id);

// ---- Reports -------------------------------------------------------------------------------

enum Axis : int { tx = 0, ty, tz, rx, ry, rz };
inline constexpr int kAxes = 6;
using Axes = std::array<int, kAxes>;

inline constexpr int kMaxButtons = 32;

struct ButtonEdge {
    int button = 0;  // bit index in the button mask, 0 = the first (left) button
    bool pressed = false;
};

enum class ReportKind {
    translation,  // report 1, 6 bytes: tx, ty, tz
    rotation,     // report 2, 6 bytes: rx, ry, rz
    motion,       // report 1, 12 bytes: all six axes
    buttons,      // report 3: the button mask
    ignored,      // another report id (battery level, LEDs, ...): not an error
};
std::string_view to_string(ReportKind kind);

struct ReportUpdate {
    ReportKind kind = ReportKind::ignored;
    std::uint8_t report_id = 0;
    /// Button presses and releases, in bit order.
    std::vector<ButtonEdge> edges;
};

/// Parses raw HID input reports (first byte the report id) and keeps the state across them:
/// split devices update translation and rotation from separate reports. Axis values are int16
/// little-endian, clamped to [-axis_limit, axis_limit]. Never reads past the report.
class ReportParser {
  public:
    /// `axis_limit` > 0 (values are clamped into it).
    explicit ReportParser(int axis_limit = 350);

    /// An error (with the reason) for an empty report, a report too short for its id, or a
    /// report 1 whose length is neither a translation nor a combined report; the state is then
    /// unchanged.
    std::expected<ReportUpdate, std::string> feed(std::span<const std::uint8_t> report);

    const Axes& axes() const { return axes_; }
    std::uint32_t buttons() const { return buttons_; }
    int axis_limit() const { return axis_limit_; }
    /// Back to rest: axes zero, no button held (no edges are reported).
    void reset();

  private:
    int axis_limit_;
    Axes axes_{};
    std::uint32_t buttons_ = 0;
};

// ---- Motion ------------------------------------------------------------------------------

struct MotionSettings {
    /// Per axis (tx, ty, tz, rx, ry, rz), in raw units: |value| <= dead_zone counts as 0; above
    /// it the response starts from 0 (no jump).
    std::array<int, kAxes> dead_zone{20, 20, 20, 20, 20, 20};
    /// The raw deflection that counts as full (|normalised| = 1); also the parser's clamp.
    int full_scale = 350;
    /// Multipliers on the rates below (0 turns translation or rotation off).
    float translation_sensitivity = 1.0f;
    float rotation_sensitivity = 1.0f;
    /// Flip an axis (tx, ty, tz, rx, ry, rz).
    std::array<bool, kAxes> invert{};
    /// At most this many camera patches per second; motion in between is merged, not lost.
    double max_patch_rate_hz = 30.0;

    /// Rates at full deflection and sensitivity 1.
    float orbit_deg_per_s = 120.0f;  // rotation
    float pan_per_s = 1.0f;          // pan, in eye-target distances per second
    float zoom_per_s = 1.0f;         // dolly: the distance changes by a factor e per second

    /// Limits on the camera that results.
    float min_distance = 1.0f;      // mm, eye to target
    float max_distance = 1.0e5f;    // mm
    float max_coordinate = 1.0e5f;  // mm, |target| per component (the server takes 1e6)
    float pole_margin_deg = 1.0f;   // the orbit stops this short of the up axis's poles
    /// A longer gap between two integrations (a stalled loop) counts as this long.
    double max_step_s = 0.1;
};

/// Checks ranges: dead zones in [0, full_scale), full_scale in [1, 32767], sensitivities finite
/// and >= 0, max_patch_rate_hz in (0, 1000], rates finite and >= 0, 0 < min_distance <=
/// max_distance, max_coordinate > 0, pole_margin_deg in (0, 45], max_step_s > 0.
std::expected<void, std::string> validate(const MotionSettings& settings);

/// One raw axis to [-1, 1]: dead zone removed, scaled by full_scale, inversion applied.
float normalize_axis(int raw, int axis, const MotionSettings& settings);

/// A camera change, additive: merging two motions is adding them. Angles in radians.
struct CameraMotion {
    float yaw = 0.0f;        // orbit about the up axis; + = the eye moves towards camera right
    float pitch = 0.0f;      // orbit about camera right; + = the eye moves up
    float pan_right = 0.0f;  // the camera moves right, in eye-target distances
    float pan_up = 0.0f;     // the camera moves up, in eye-target distances
    float zoom = 0.0f;       // log of the distance ratio; + = closer (distance * e^-zoom)

    CameraMotion& operator+=(const CameraMotion& o);
    bool is_zero() const;
};
CameraMotion operator+(CameraMotion a, const CameraMotion& b);

/// The motion of holding `axes` (raw, as the parser gives them) for `dt_s` seconds.
CameraMotion motion_from_axes(const Axes& axes, double dt_s, const MotionSettings& settings);

/// A usable orbit axis for `camera`: its up normalised, or (when up is zero or parallel to the
/// view direction) some axis perpendicular to the view direction.
glm::vec3 orbit_axis_for(const protocol::Camera& camera);

/// Applies `motion` to `camera`: yaw about `orbit_up` and pitch about the camera's right axis
/// (orbits around the target, distance kept, the pitch stopped pole_margin_deg short of the
/// poles, so the view never flips), then pan (eye and target move together in the view plane,
/// scaled by the distance), then zoom (the eye moves along the view direction, the distance
/// clamped to [min_distance, max_distance]). The result's up is orthonormal to the view
/// direction (in the plane of it and `orbit_up`); fov_deg is kept. A camera with eye == target
/// is looked at along -z.
protocol::Camera apply_motion(const protocol::Camera& camera, const CameraMotion& motion,
                              const glm::vec3& orbit_up, const MotionSettings& settings);

/// `{"camera": {...}}`: a scene merge patch for the camera.
nlohmann::json camera_patch_json(const protocol::Camera& camera);

/// At most one patch per 1 / max_rate_hz: motion added in between is summed into the next one.
class PatchRateLimiter {
  public:
    using Clock = std::chrono::steady_clock;
    /// max_rate_hz > 0.
    explicit PatchRateLimiter(double max_rate_hz);

    void add(const CameraMotion& motion) { pending_ += motion; }
    /// The merged motion when some is pending and the last patch is at least a period old
    /// (or there was none); it is then no longer pending.
    std::optional<CameraMotion> take(Clock::time_point now);
    /// The earliest time a patch may go out (now or earlier when one may go out at once).
    Clock::time_point next_allowed() const;
    const CameraMotion& pending() const { return pending_; }
    Clock::duration period() const { return period_; }
    void clear() { pending_ = {}; }

  private:
    Clock::duration period_;
    std::optional<Clock::time_point> last_;
    CameraMotion pending_;
};

// ---- Buttons -----------------------------------------------------------------------------

/// What a button press asks the drive command to do.
enum class Action {
    none,             // unmapped
    next_preset,      // the next quality preset
    previous_preset,  // the previous quality preset
    reset_view,       // back to the initial (or the dataset's default) camera
    toggle_lens,      // lens.enabled on / off
    snapshot,         // save the current frame at full quality
};
std::string_view to_string(Action action);
std::optional<Action> parse_action(std::string_view name);

using ButtonMap = std::array<Action, kMaxButtons>;
/// Button 0 (left) -> next_preset, button 1 (right) -> reset_view, the rest none.
ButtonMap default_button_map();
/// "BUTTON=ACTION" (e.g. "2=toggle_lens") into `map`; an error names what is wrong.
std::expected<void, std::string> parse_button_binding(std::string_view text, ButtonMap& map);

// ---- The device as a whole ----------------------------------------------------------------

/// Where raw reports come from: the USB device, or a test's script.
class HidSource {
  public:
    virtual ~HidSource() = default;
    /// The next input report (first byte the report id); nullopt when none came within
    /// `timeout` (0: do not wait). An error when the device is not there (gone, or not back yet);
    /// a source that can reconnect keeps being asked and answers with data again once it is.
    virtual std::expected<std::optional<std::vector<std::uint8_t>>, std::string> read_report(
        std::chrono::milliseconds timeout) = 0;
    virtual std::string description() const = 0;
};

struct SpaceMouseSettings {
    MotionSettings motion;
    ButtonMap buttons = default_button_map();
};

namespace events {
struct Nothing {};
/// The camera moved: send camera_patch_json(camera).
struct CameraPatch {
    protocol::Camera camera;
    CameraMotion motion;  // the merged motion it applied
};
struct Button {
    int button = 0;
    Action action = Action::none;  // none: the button is not mapped
};
struct DeviceLost {
    std::string reason;
};
struct DeviceArrived {
    std::string description;
};
}  // namespace events
using Event = std::variant<events::Nothing, events::CameraPatch, events::Button, events::DeviceLost,
                           events::DeviceArrived>;

struct SpaceMouseStats {
    std::uint64_t reports = 0;   // parsed
    std::uint64_t rejected = 0;  // short or garbled (skipped)
    std::string last_rejection;  // its reason
    std::uint64_t patches = 0;
};

/// A source, the parser and the mapping: poll() it from the drive loop. Single-threaded.
class SpaceMouse {
  public:
    using Clock = std::chrono::steady_clock;
    using NowFn = std::function<Clock::time_point()>;

    /// Validates the settings. `camera` is where motion starts; its up is the orbit axis. `now`
    /// is the clock (tests inject one). The source is taken to be connected at first.
    static std::expected<SpaceMouse, std::string> create(std::unique_ptr<HidSource> source,
                                                         const SpaceMouseSettings& settings,
                                                         const protocol::Camera& camera,
                                                         NowFn now = &Clock::now);

    /// What happened, one thing per call: a camera patch (at most max_patch_rate_hz of them),
    /// a button press, the device lost or back, or nothing. Reads at most one report, waiting at
    /// most `timeout` (less when a patch falls due sooner). Rejected reports are skipped
    /// (counted in stats()). When the device is lost the axes return to rest.
    Event poll(std::chrono::milliseconds timeout);

    /// The camera changed otherwise (reset, a preset, the keyboard): motion continues from
    /// `camera`, whose up becomes the orbit axis. Pending motion and camera patches not yet
    /// returned are dropped.
    void set_camera(const protocol::Camera& camera);
    const protocol::Camera& camera() const { return camera_; }

    bool connected() const { return connected_; }
    std::string description() const { return source_->description(); }
    const Axes& axes() const { return parser_.axes(); }
    const SpaceMouseStats& stats() const { return stats_; }
    const SpaceMouseSettings& settings() const { return settings_; }

  private:
    SpaceMouse(std::unique_ptr<HidSource> source, const SpaceMouseSettings& settings,
               const protocol::Camera& camera, NowFn now);
    void integrate(Clock::time_point now);
    bool moving() const;
    std::optional<events::CameraPatch> take_patch(Clock::time_point now);

    std::unique_ptr<HidSource> source_;
    SpaceMouseSettings settings_;
    ReportParser parser_;
    PatchRateLimiter limiter_;
    protocol::Camera camera_;
    glm::vec3 orbit_up_;
    NowFn now_;
    Clock::time_point last_integration_;
    bool connected_ = true;
    std::deque<Event> queue_;
    SpaceMouseStats stats_;
};

}  // namespace tc::client::spacemouse
