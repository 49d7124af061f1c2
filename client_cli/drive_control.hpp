#pragma once
// `tensorcast drive`: what the inputs can do, independent of where they come from. Keys (the
// terminal, a window) become Actions; every camera change, whatever its source, goes through
// DriveControl::apply_camera; devices beside the keyboard (a 6-DOF SpaceMouse, say) implement
// InputDevice and are polled by the drive loop. DriveScene turns actions into merge patches of
// the scene document. Everything here is pure (no I/O) and unit-tested.

#include <cstdint>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include <nlohmann/json.hpp>

#include "tensorcast/protocol/scene.hpp"

namespace tc::cli {

// X(name, description)
#define TC_DRIVE_ACTIONS(X)                                                       \
    X(orbit_left, "orbit left (the camera turns about its up axis)")              \
    X(orbit_right, "orbit right")                                                 \
    X(orbit_up, "orbit up (about the camera's right axis)")                       \
    X(orbit_down, "orbit down")                                                   \
    X(pan_left, "pan left (camera and target move together)")                     \
    X(pan_right, "pan right")                                                     \
    X(pan_up, "pan up")                                                           \
    X(pan_down, "pan down")                                                       \
    X(zoom_in, "zoom in (closer to the target)")                                  \
    X(zoom_out, "zoom out")                                                       \
    X(reset_view, "back to the starting view")                                    \
    X(toggle_filter_x, "directional filter left-right (x, red) on/off")           \
    X(toggle_filter_y, "directional filter anterior-posterior (y, green) on/off") \
    X(toggle_filter_z, "directional filter superior-inferior (z, blue) on/off")   \
    X(toggle_filter_mode, "filters keep or hide what they select")                \
    X(clear_filters, "remove every filter")                                       \
    X(toggle_lens, "magic lens on/off (with the MRI on it shows the DTI inside)") \
    X(toggle_mri, "structural MRI layer on/off")                                  \
    X(next_preset, "next quality preset")                                         \
    X(previous_preset, "previous quality preset")                                 \
    X(toggle_lossless, "ask for a lossless PNG after each settled frame")         \
    X(save_bookmark, "save a bookmark of the shared view (review sessions)")      \
    X(grant_floor, "grant the floor to the oldest requester (review sessions)")   \
    X(take_floor, "take the floor back (review sessions, presenters)")            \
    X(help, "print the keys")                                                     \
    X(quit, "quit")

enum class Action {
#define TC_X(name, text) name,
    TC_DRIVE_ACTIONS(TC_X)
#undef TC_X
};
std::string_view to_string(Action a);
std::string_view describe(Action a);

/// The terminal's keys (also what the window maps its keys to).
std::optional<Action> action_for_key(char key);
/// Whether an action moves the camera (orbit, pan, zoom, reset): what a detached review-session
/// participant may do.
bool is_camera_action(Action a);
/// The key table for --help and the `?` key.
std::string key_help();

/// Splits terminal input into actions: single keys and the arrow keys' escape sequences
/// (ESC [ A..D, ESC O A..D). Unknown bytes and sequences are skipped. A sequence split across
/// two reads is completed by the second.
class KeyDecoder {
  public:
    std::vector<Action> feed(std::string_view bytes);

  private:
    std::string pending_;
};

// ---- camera moves (world mm, RAS) -----------------------------------------------------------

/// Turns the eye about the target: `yaw_deg` about the camera's up vector (> 0: the eye moves to
/// the right), then `pitch_deg` about its right axis (> 0: the eye rises). The up vector stays
/// (a turntable) until the view comes within about 11 degrees of it; then the turned up is taken,
/// so it never becomes parallel to the view direction.
protocol::Camera orbit(const protocol::Camera& c, double yaw_deg, double pitch_deg);
/// Moves eye and target together by fractions of the view's height at the target's distance
/// (+x right, +y up on the screen).
protocol::Camera pan(const protocol::Camera& c, double dx, double dy);
/// Moves the eye towards the target by `factor` (> 1: closer); the distance stays >= 1 mm.
protocol::Camera zoom(const protocol::Camera& c, double factor);
/// The dataset's default camera (made for a square viewport) moved back along its direction so
/// the same content fits a viewport of this aspect ratio (width / height), as the server does
/// when no camera is set.
protocol::Camera fit_aspect(const protocol::Camera& c, double aspect);

// ---- the controls' interface (for input devices) --------------------------------------------

/// What an input device may do to the view. The drive loop implements it.
class DriveControl {
  public:
    virtual ~DriveControl() = default;
    /// The camera as last set (what the next update carries).
    virtual const protocol::Camera& camera() const = 0;
    /// Sets the camera: the one hook every camera change goes through (keys, the window's
    /// mouse, a 6-DOF device). Changes are coalesced into at most one update per frame interval.
    virtual void apply_camera(const protocol::Camera& camera) = 0;
    /// Performs a key action.
    virtual void apply(Action action) = 0;
    /// Every update sent so far has been shown by a frame (scripted input waits for this).
    virtual bool caught_up() const = 0;
};

/// An input beside the terminal's keys, polled on every turn of the drive loop (every few ms).
/// A 6-DOF device reads its events without blocking and calls control.apply_camera() with the
/// camera moved by them (and control.apply() for its buttons).
class InputDevice {
  public:
    virtual ~InputDevice() = default;
    virtual std::string_view name() const = 0;
    virtual void poll(DriveControl& control) = 0;
};

// ---- the scene state drive controls ---------------------------------------------------------

struct DriveSteps {
    double orbit_deg = 10.0;  // per key
    double pan = 0.05;        // fraction of the view height per key
    double zoom = 1.15;       // factor per key
};

/// The part of the scene drive changes, and the merge patches that change it.
class DriveScene {
  public:
    /// `home`: the starting camera (reset_view returns to it).
    DriveScene(protocol::Camera home, DriveSteps steps = {});

    const protocol::Camera& camera() const { return camera_; }
    /// Sets the camera; returns the patch {"camera": ...}.
    nlohmann::json set_camera(const protocol::Camera& c);
    /// The camera an action moves to (the current one for actions that do not move it).
    protocol::Camera moved(Action a) const;
    /// Applies a non-camera action to the scene state; returns the patch to send, or null when
    /// the scene does not change (help, quit, toggle_lossless, camera actions).
    nlohmann::json apply(Action a);

    bool lossless() const { return lossless_; }
    void set_lossless(bool on) { lossless_ = on; }
    /// Whether the filters hide (true) or keep what they select.
    bool hide() const { return hide_; }
    bool lens() const { return lens_; }
    bool mri() const { return mri_; }
    std::string_view preset() const;
    /// Sets the preset by name (from --preset); false when unknown.
    bool set_preset(std::string_view name);
    /// "filters x,z keep | lens off | mri on | preset balanced"
    std::string describe() const;
    /// The dti.filters array for the filters that are on.
    nlohmann::json filters_json() const;

  private:
    protocol::Camera home_;
    protocol::Camera camera_;
    DriveSteps steps_;
    bool filter_[3] = {false, false, false};
    bool hide_ = false;
    bool lens_ = false;
    bool mri_ = false;
    bool lossless_ = false;
    int preset_ = 1;  // balanced
};

}  // namespace tc::cli
