#pragma once
// A window that shows frames (SDL2), for `tensorcast drive` where a display exists. Its keys map
// to the same Actions as the terminal's; mouse drags and the wheel move the camera. Built
// without SDL2 (TENSORCAST_HAVE_SDL2 unset), open() always fails and drive saves frames.

#include <expected>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "codec/image.hpp"
#include "drive_control.hpp"

namespace tc::cli {

struct WindowEvents {
    std::vector<Action> actions;
    double orbit_dx = 0.0, orbit_dy = 0.0;       // degrees, from left-button drags
    double pan_dx = 0.0, pan_dy = 0.0;           // fractions of the view height, right-button drags
    int wheel = 0;                               // > 0: zoom in
    std::optional<std::pair<int, int>> resized;  // the window's new size in pixels
    bool closed = false;
};

class FrameWindow {
  public:
    /// Opens a window when a display is there ($DISPLAY or $WAYLAND_DISPLAY) and SDL2 can use
    /// it; the error says why not.
    static std::expected<std::unique_ptr<FrameWindow>, std::string> open(const std::string& title,
                                                                         int width, int height);
    ~FrameWindow();
    FrameWindow(const FrameWindow&) = delete;
    FrameWindow& operator=(const FrameWindow&) = delete;

    /// Shows an RGBA image, scaled to the window.
    void show(const Image& image);
    void set_title(const std::string& title);
    /// Collects the events since the last call (never blocks).
    WindowEvents poll();
    /// The video driver in use ("x11", "wayland", ...).
    std::string driver() const;

  private:
    FrameWindow();
    struct Impl;
    std::unique_ptr<Impl> impl_;
};

}  // namespace tc::cli
