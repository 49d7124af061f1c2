// The client's SpaceMouse support: device table, report parser, motion mapping, rate limiter,
// the SpaceMouse class over a scripted HID source, and the libusb layer's "no device" path.
// No device is needed.

#include <gtest/gtest.h>
#include <libusb.h>
#include <chrono>
#include <cmath>
#include <deque>
#include <fstream>
#include <memory>
#include <numbers>
#include <sstream>
#include <string>
#include <vector>

#include <glm/geometric.hpp>

#include "spacemouse.hpp"
#include "spacemouse_usb.hpp"
#include "tensorcast/protocol/scene.hpp"

namespace sm = tc::client::spacemouse;
using Bytes = std::vector<std::uint8_t>;
using std::chrono::milliseconds;
using tc::protocol::Camera;

namespace {

constexpr float kPi = std::numbers::pi_v<float>;

float distance(const Camera& c) {
    return glm::length(c.eye - c.target);
}
glm::vec3 forward(const Camera& c) {
    return glm::normalize(c.target - c.eye);
}

Camera front_camera() {
    Camera c;
    c.eye = {0.0f, 0.0f, 400.0f};
    c.target = {0.0f, 0.0f, 0.0f};
    c.up = {0.0f, 1.0f, 0.0f};
    return c;
}

void expect_orthonormal_up(const Camera& c) {
    EXPECT_NEAR(glm::length(c.up), 1.0f, 1e-5f);
    EXPECT_NEAR(glm::dot(c.up, forward(c)), 0.0f, 1e-5f);
}

/// The camera is one the server takes (protocol validation of a camera patch).
void expect_server_accepts(const Camera& c) {
    auto patched = tc::protocol::apply_scene_patch(tc::protocol::default_scene_json(),
                                                   sm::camera_patch_json(c));
    EXPECT_TRUE(patched.has_value())
        << (patched ? "" : patched.error().field + ": " + patched.error().message);
}

}  // namespace

// ---- Device table ----------------------------------------------------------------------------

TEST(SpaceMouseDevices, KnownDevices) {
    auto nav = sm::identify_device(0x046d, 0xc626);
    EXPECT_EQ(nav.support, sm::Support::known);
    ASSERT_NE(nav.info, nullptr);
    EXPECT_EQ(nav.name, "SpaceNavigator");
    EXPECT_EQ(nav.info->style, sm::ReportStyle::split);

    EXPECT_EQ(sm::identify_device(0x046d, 0xc627).name, "SpaceExplorer");
    EXPECT_EQ(sm::identify_device(0x046d, 0xc625).name, "SpacePilot");
    EXPECT_EQ(sm::identify_device(0x046d, 0xc62b).name, "SpaceMouse Pro");
    EXPECT_EQ(sm::identify_device(0x046d, 0xc629).name, "SpacePilot Pro");
    EXPECT_EQ(sm::identify_device(0x046d, 0xc623).name, "SpaceTraveler");
    EXPECT_EQ(sm::identify_device(0x256f, 0xc635).name, "SpaceMouse Compact");
    EXPECT_EQ(sm::identify_device(0x256f, 0xc633).name, "SpaceMouse Enterprise");
    auto receiver = sm::identify_device(0x256f, 0xc652);
    EXPECT_EQ(receiver.support, sm::Support::known);
    EXPECT_EQ(receiver.info->style, sm::ReportStyle::combined);
    for (std::uint16_t pid : {0xc62e, 0xc62f, 0xc631, 0xc632}) {
        EXPECT_EQ(sm::identify_device(0x256f, pid).support, sm::Support::known) << pid;
        EXPECT_TRUE(sm::is_6dof_device(0x256f, pid));
    }
}

TEST(SpaceMouseDevices, UnknownProductsOf3DconnexionAreProbable) {
    auto m = sm::identify_device(0x256f, 0xc6ff);
    EXPECT_EQ(m.support, sm::Support::probable);
    EXPECT_EQ(m.info, nullptr);
    EXPECT_NE(m.name.find("probably supported"), std::string::npos) << m.name;
    EXPECT_NE(m.name.find("256f:c6ff"), std::string::npos) << m.name;
    EXPECT_TRUE(sm::is_6dof_device(0x256f, 0xc6ff));
}

TEST(SpaceMouseDevices, OtherDevicesAreNot) {
    // Logitech's own products (a Unifying receiver, a mouse) share vendor id 046d.
    EXPECT_EQ(sm::identify_device(0x046d, 0xc52b).support, sm::Support::unsupported);
    EXPECT_FALSE(sm::is_6dof_device(0x046d, 0xc077));
    EXPECT_FALSE(sm::is_6dof_device(0x1234, 0xc626));
    EXPECT_FALSE(sm::is_6dof_device(0x0000, 0x0000));
}

TEST(SpaceMouseDevices, TableHasNoDuplicatesAndOnlyTheTwoVendors) {
    const auto table = sm::known_devices();
    EXPECT_GE(table.size(), 15u);
    for (std::size_t i = 0; i < table.size(); ++i) {
        EXPECT_TRUE(table[i].vendor_id == sm::kVendorLogitech ||
                    table[i].vendor_id == sm::kVendor3Dconnexion);
        EXPECT_FALSE(table[i].name.empty());
        for (std::size_t j = i + 1; j < table.size(); ++j) {
            EXPECT_FALSE(table[i].vendor_id == table[j].vendor_id &&
                         table[i].product_id == table[j].product_id)
                << table[i].name << " / " << table[j].name;
        }
    }
}

// ---- The udev rule ---------------------------------------------------------------------------

TEST(SpaceMouseUdev, RuleFileMatchesTheEmbeddedText) {
    const std::string path =
        std::string(TENSORCAST_SOURCE_DIR) + "/deploy/udev/99-tensorcast-spacemouse.rules";
    std::ifstream in(path);
    ASSERT_TRUE(in) << path;
    std::stringstream text;
    text << in.rdbuf();
    EXPECT_EQ(text.str(), std::string(sm::udev_rules_text()));
}

TEST(SpaceMouseUdev, RuleCoversBothVendorsAndEveryLogitechEraDevice) {
    const std::string rules(sm::udev_rules_text());
    EXPECT_NE(rules.find("ATTR{idVendor}==\"256f\""), std::string::npos);
    EXPECT_NE(rules.find("ATTR{idVendor}==\"046d\""), std::string::npos);
    EXPECT_NE(rules.find("MODE=\"0660\""), std::string::npos);
    EXPECT_NE(rules.find("GROUP=\"plugdev\""), std::string::npos);
    EXPECT_NE(rules.find("TAG+=\"uaccess\""), std::string::npos);
    EXPECT_NE(rules.find("udevadm control --reload-rules && udevadm trigger"), std::string::npos);
    // The 046d line lists exactly the table's 046d products (not all of Logitech's).
    const auto line_start = rules.find("ATTR{idVendor}==\"046d\"");
    const std::string line = rules.substr(line_start, rules.find('\n', line_start) - line_start);
    for (const sm::DeviceInfo& d : sm::known_devices()) {
        if (d.vendor_id == sm::kVendorLogitech) {
            char pid[8];
            std::snprintf(pid, sizeof(pid), "%04x", d.product_id);
            EXPECT_NE(line.find(pid), std::string::npos) << d.name;
        }
    }
    const std::string help = sm::permission_help();
    EXPECT_NE(help.find("udevadm control --reload-rules && udevadm trigger"), std::string::npos);
    EXPECT_NE(help.find(rules), std::string::npos);
}

// ---- Report parser ---------------------------------------------------------------------------

TEST(SpaceMouseParser, SplitReportsKeepStateAcrossReports) {
    // A SpaceNavigator (046d:c626). The at-rest translation report and the tilt (ry = -30) are
    // byte for byte as a public usbmon capture of one shows them; the pushes (tx = +350, then
    // ty -100 and tz +200 added) are written in the same layout. Byte 0 is the report id.
    const Bytes at_rest_translation{0x01, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00};
    const Bytes push_right{0x01, 0x5e, 0x01, 0x00, 0x00, 0x00, 0x00};         // tx = 0x015e = 350
    const Bytes tilt{0x02, 0x00, 0x00, 0xe2, 0xff, 0x00, 0x00};               // ry = 0xffe2 = -30
    const Bytes pushed_down_right{0x01, 0x5e, 0x01, 0x9c, 0xff, 0xc8, 0x00};  // ty -100, tz 200

    sm::ReportParser p;
    auto u = p.feed(at_rest_translation);
    ASSERT_TRUE(u) << u.error();
    EXPECT_EQ(u->kind, sm::ReportKind::translation);
    EXPECT_EQ(p.axes(), (sm::Axes{0, 0, 0, 0, 0, 0}));

    ASSERT_TRUE(p.feed(push_right));
    EXPECT_EQ(p.axes(), (sm::Axes{350, 0, 0, 0, 0, 0}));
    u = p.feed(tilt);
    ASSERT_TRUE(u);
    EXPECT_EQ(u->kind, sm::ReportKind::rotation);
    EXPECT_EQ(p.axes(), (sm::Axes{350, 0, 0, 0, -30, 0}));  // translation kept
    ASSERT_TRUE(p.feed(pushed_down_right));
    EXPECT_EQ(p.axes(), (sm::Axes{350, -100, 200, 0, -30, 0}));  // rotation kept
}

TEST(SpaceMouseParser, CombinedReport) {
    // A SpaceMouse Wireless (256f:c62e) sends one report 1 with all six axes (layout as in
    // the open-source drivers; not captured here): the cap pulled back a little (ty = +120),
    // twisted anticlockwise (rz = -310), tilted (rx = +45).
    const Bytes twist{0x01,         // report id
                      0x00, 0x00,   // tx 0
                      0x78, 0x00,   // ty +120
                      0xfb, 0xff,   // tz -5
                      0x2d, 0x00,   // rx +45
                      0x00, 0x00,   // ry 0
                      0xca, 0xfe};  // rz 0xfeca = -310
    sm::ReportParser p;
    auto u = p.feed(twist);
    ASSERT_TRUE(u) << u.error();
    EXPECT_EQ(u->kind, sm::ReportKind::motion);
    EXPECT_EQ(p.axes(), (sm::Axes{0, 120, -5, 45, 0, -310}));

    // Padding after the 12 axis bytes (a full 64-byte packet) is accepted.
    Bytes padded = twist;
    padded.resize(64, 0);
    padded[1] = 0x10;  // tx 16
    ASSERT_TRUE(p.feed(padded));
    EXPECT_EQ(p.axes()[sm::tx], 16);
}

TEST(SpaceMouseParser, ButtonEdges) {
    // SpaceNavigator buttons, as the usbmon capture shows them (report 3, 2 data bytes): left
    // down, both down, left up, right up.
    const Bytes left_down{0x03, 0x01, 0x00};
    const Bytes both_down{0x03, 0x03, 0x00};
    const Bytes left_up{0x03, 0x02, 0x00};
    const Bytes all_up{0x03, 0x00, 0x00};
    sm::ReportParser p;
    auto u = p.feed(left_down);
    ASSERT_TRUE(u);
    EXPECT_EQ(u->kind, sm::ReportKind::buttons);
    ASSERT_EQ(u->edges.size(), 1u);
    EXPECT_EQ(u->edges[0].button, 0);
    EXPECT_TRUE(u->edges[0].pressed);

    u = p.feed(both_down);
    ASSERT_EQ(u->edges.size(), 1u);
    EXPECT_EQ(u->edges[0].button, 1);
    EXPECT_TRUE(u->edges[0].pressed);
    EXPECT_EQ(p.buttons(), 3u);

    u = p.feed(both_down);  // a repeat: no edges
    EXPECT_TRUE(u->edges.empty());

    u = p.feed(left_up);
    ASSERT_EQ(u->edges.size(), 1u);
    EXPECT_EQ(u->edges[0].button, 0);
    EXPECT_FALSE(u->edges[0].pressed);

    u = p.feed(all_up);
    ASSERT_EQ(u->edges.size(), 1u);
    EXPECT_EQ(u->edges[0].button, 1);
    EXPECT_FALSE(u->edges[0].pressed);

    // A SpaceMouse Pro's 4-byte mask (little-endian): bit 31 and bit 8 together; extra bytes
    // beyond four are ignored.
    u = p.feed(Bytes{0x03, 0x00, 0x01, 0x00, 0x80, 0xff});
    ASSERT_EQ(u->edges.size(), 2u);
    EXPECT_EQ(u->edges[0].button, 8);
    EXPECT_EQ(u->edges[1].button, 31);
    EXPECT_EQ(p.buttons(), 0x80000100u);
}

TEST(SpaceMouseParser, RejectsShortAndGarbledReports) {
    sm::ReportParser p;
    ASSERT_TRUE(p.feed(Bytes{0x01, 0x10, 0x00, 0x20, 0x00, 0x30, 0x00}));
    ASSERT_TRUE(p.feed(Bytes{0x03, 0x01}));
    const sm::Axes before = p.axes();

    struct Case {
        Bytes bytes;
        std::string reason;  // a part of the message
    };
    const std::vector<Case> cases = {
        {{}, "empty"},
        {{0x01}, "too short"},
        {{0x01, 0x10, 0x00, 0x20}, "too short"},
        {{0x01, 0x10, 0x00, 0x20, 0x00, 0x30, 0x00, 0x40, 0x00}, "garbled"},
        {{0x01, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0}, "garbled"},  // 11 bytes: one short of combined
        {{0x02, 0x00, 0x00, 0x00}, "too short"},
        {{0x02, 0x00, 0x00, 0x00, 0x00, 0x00}, "too short"},
        {{0x03}, "no data"},
    };
    for (const Case& c : cases) {
        auto u = p.feed(c.bytes);
        ASSERT_FALSE(u) << "accepted " << c.bytes.size() << " bytes";
        EXPECT_NE(u.error().find(c.reason), std::string::npos) << u.error();
        EXPECT_EQ(p.axes(), before) << "state changed by a rejected report";
        EXPECT_EQ(p.buttons(), 1u);
    }
}

TEST(SpaceMouseParser, OtherReportIdsAreIgnored) {
    // A wireless device's battery level (report 0x17) and an unknown id.
    sm::ReportParser p;
    for (const Bytes& b : {Bytes{0x17, 0x5a}, Bytes{0x1c}, Bytes{0x00, 0x01, 0x02}}) {
        auto u = p.feed(b);
        ASSERT_TRUE(u);
        EXPECT_EQ(u->kind, sm::ReportKind::ignored);
        EXPECT_EQ(u->report_id, b[0]);
    }
    EXPECT_EQ(p.axes(), (sm::Axes{}));
}

TEST(SpaceMouseParser, ClampsToTheConfiguredRange) {
    // Extremes of int16: 0x7fff and 0x8000.
    const Bytes extreme{0x01, 0xff, 0x7f, 0x00, 0x80, 0xf4, 0x01};  // tx 32767, ty -32768, tz 500
    sm::ReportParser p350(350);
    ASSERT_TRUE(p350.feed(extreme));
    EXPECT_EQ(p350.axes()[sm::tx], 350);
    EXPECT_EQ(p350.axes()[sm::ty], -350);
    EXPECT_EQ(p350.axes()[sm::tz], 350);

    sm::ReportParser p512(512);
    ASSERT_TRUE(p512.feed(extreme));
    EXPECT_EQ(p512.axes()[sm::tx], 512);
    EXPECT_EQ(p512.axes()[sm::ty], -512);
    EXPECT_EQ(p512.axes()[sm::tz], 500);

    p512.reset();
    EXPECT_EQ(p512.axes(), (sm::Axes{}));
    EXPECT_EQ(p512.buttons(), 0u);
}

// ---- Motion mapping --------------------------------------------------------------------------

TEST(SpaceMouseMotion, DeadZone) {
    sm::MotionSettings s;
    s.dead_zone = {20, 20, 20, 50, 20, 20};
    EXPECT_EQ(sm::normalize_axis(0, sm::tx, s), 0.0f);
    EXPECT_EQ(sm::normalize_axis(20, sm::tx, s), 0.0f);
    EXPECT_EQ(sm::normalize_axis(-20, sm::tx, s), 0.0f);
    EXPECT_GT(sm::normalize_axis(21, sm::tx, s), 0.0f);
    EXPECT_LT(sm::normalize_axis(21, sm::tx, s), 0.01f);  // no jump at the edge
    EXPECT_FLOAT_EQ(sm::normalize_axis(350, sm::tx, s), 1.0f);
    EXPECT_FLOAT_EQ(sm::normalize_axis(-350, sm::tx, s), -1.0f);
    EXPECT_FLOAT_EQ(sm::normalize_axis(185, sm::tx, s), 0.5f);  // (185-20)/(350-20)
    EXPECT_FLOAT_EQ(sm::normalize_axis(2000, sm::tx, s), 1.0f);
    // Per axis: rx has a wider dead zone.
    EXPECT_EQ(sm::normalize_axis(40, sm::rx, s), 0.0f);
    EXPECT_GT(sm::normalize_axis(40, sm::ry, s), 0.0f);

    // Raw values in the dead zone move nothing at all.
    const sm::Axes small{15, -20, 10, 49, 5, -19};
    EXPECT_TRUE(sm::motion_from_axes(small, 1.0, s).is_zero());
}

TEST(SpaceMouseMotion, FullDeflectionRates) {
    sm::MotionSettings s;
    const double dt = 0.5;
    const auto push_right = sm::motion_from_axes({350, 0, 0, 0, 0, 0}, dt, s);
    EXPECT_FLOAT_EQ(push_right.pan_right, -0.5f * s.pan_per_s);  // the volume follows the cap
    EXPECT_EQ(push_right.pan_up, 0.0f);
    const auto pull_back = sm::motion_from_axes({0, 350, 0, 0, 0, 0}, dt, s);
    EXPECT_FLOAT_EQ(pull_back.pan_up, 0.5f * s.pan_per_s);
    const auto push_down = sm::motion_from_axes({0, 0, 350, 0, 0, 0}, dt, s);
    EXPECT_FLOAT_EQ(push_down.zoom, 0.5f * s.zoom_per_s);  // closer
    const auto twist = sm::motion_from_axes({0, 0, 0, 0, 0, 350}, dt, s);
    EXPECT_FLOAT_EQ(twist.yaw, 0.5f * s.orbit_deg_per_s * kPi / 180.0f);
    const auto tilt = sm::motion_from_axes({0, 0, 0, 350, 0, 0}, dt, s);
    EXPECT_FLOAT_EQ(tilt.pitch, 0.5f * s.orbit_deg_per_s * kPi / 180.0f);
    // Roll (ry) does not move the camera; no time, no motion.
    EXPECT_TRUE(sm::motion_from_axes({0, 0, 0, 0, 350, 0}, dt, s).is_zero());
    EXPECT_TRUE(sm::motion_from_axes({350, 350, 350, 350, 350, 350}, 0.0, s).is_zero());
    EXPECT_TRUE(sm::motion_from_axes({350, 350, 350, 350, 350, 350}, -1.0, s).is_zero());
}

TEST(SpaceMouseMotion, Sensitivity) {
    sm::MotionSettings s;
    const sm::Axes axes{200, -150, 100, 120, 0, -250};
    const auto base = sm::motion_from_axes(axes, 0.1, s);
    s.translation_sensitivity = 2.0f;
    const auto fast_t = sm::motion_from_axes(axes, 0.1, s);
    EXPECT_FLOAT_EQ(fast_t.pan_right, 2.0f * base.pan_right);
    EXPECT_FLOAT_EQ(fast_t.pan_up, 2.0f * base.pan_up);
    EXPECT_FLOAT_EQ(fast_t.zoom, 2.0f * base.zoom);
    EXPECT_FLOAT_EQ(fast_t.yaw, base.yaw);  // rotation untouched
    EXPECT_FLOAT_EQ(fast_t.pitch, base.pitch);

    s.translation_sensitivity = 1.0f;
    s.rotation_sensitivity = 0.5f;
    const auto slow_r = sm::motion_from_axes(axes, 0.1, s);
    EXPECT_FLOAT_EQ(slow_r.yaw, 0.5f * base.yaw);
    EXPECT_FLOAT_EQ(slow_r.pitch, 0.5f * base.pitch);
    EXPECT_FLOAT_EQ(slow_r.pan_right, base.pan_right);

    s.rotation_sensitivity = 0.0f;
    const auto off = sm::motion_from_axes(axes, 0.1, s);
    EXPECT_EQ(off.yaw, 0.0f);
    EXPECT_EQ(off.pitch, 0.0f);
    EXPECT_NE(off.pan_right, 0.0f);
}

TEST(SpaceMouseMotion, Inversion) {
    sm::MotionSettings s;
    const sm::Axes axes{200, -150, 100, 120, 0, -250};
    const auto base = sm::motion_from_axes(axes, 0.1, s);
    s.invert[sm::tx] = true;
    s.invert[sm::rz] = true;
    const auto inv = sm::motion_from_axes(axes, 0.1, s);
    EXPECT_FLOAT_EQ(inv.pan_right, -base.pan_right);
    EXPECT_FLOAT_EQ(inv.yaw, -base.yaw);
    EXPECT_FLOAT_EQ(inv.pan_up, base.pan_up);
    EXPECT_FLOAT_EQ(inv.pitch, base.pitch);
    EXPECT_FLOAT_EQ(inv.zoom, base.zoom);
    EXPECT_FLOAT_EQ(sm::normalize_axis(350, sm::tx, s), -1.0f);
}

TEST(SpaceMouseMotion, OrbitKeepsDistanceAndUpOrthonormal) {
    const sm::MotionSettings s;
    const Camera c0 = front_camera();
    const glm::vec3 orbit_up = sm::orbit_axis_for(c0);

    sm::CameraMotion yaw;
    yaw.yaw = 0.3f;
    const Camera c1 = sm::apply_motion(c0, yaw, orbit_up, s);
    EXPECT_NEAR(distance(c1), 400.0f, 1e-3f);
    EXPECT_EQ(c1.target, c0.target);
    EXPECT_GT(c1.eye.x, 0.0f);  // + yaw: the eye moves towards the camera's right (+x here)
    EXPECT_NEAR(c1.eye.y, 0.0f, 1e-4f);
    expect_orthonormal_up(c1);
    EXPECT_EQ(c1.fov_deg, c0.fov_deg);

    sm::CameraMotion pitch;
    pitch.pitch = 0.4f;
    const Camera c2 = sm::apply_motion(c1, pitch, orbit_up, s);
    EXPECT_NEAR(distance(c2), 400.0f, 1e-3f);
    EXPECT_GT(c2.eye.y, 0.0f);  // + pitch: the eye moves up
    EXPECT_NEAR(std::asin(c2.eye.y / 400.0f), 0.4f, 1e-4f);
    expect_orthonormal_up(c2);
    expect_server_accepts(c2);

    // A camera whose up was not orthogonal to the view comes out with an orthonormal one.
    Camera tilted = c0;
    tilted.up = {0.0f, 1.0f, 0.5f};
    const Camera c3 = sm::apply_motion(tilted, yaw, sm::orbit_axis_for(tilted), s);
    expect_orthonormal_up(c3);
}

TEST(SpaceMouseMotion, OrbitStopsShortOfThePoles) {
    sm::MotionSettings s;
    s.pole_margin_deg = 1.0f;
    const Camera c0 = front_camera();
    const glm::vec3 orbit_up = sm::orbit_axis_for(c0);
    const float limit = (90.0f - s.pole_margin_deg) * kPi / 180.0f;
    for (float sign : {1.0f, -1.0f}) {
        Camera c = c0;
        float previous_elevation = 0.0f;
        sm::CameraMotion step;
        step.pitch = sign * 10.0f * kPi / 180.0f;
        step.yaw = 0.05f;
        for (int i = 0; i < 40; ++i) {  // 400 degrees of pitch asked for
            c = sm::apply_motion(c, step, orbit_up, s);
            const glm::vec3 dir = glm::normalize(c.eye - c.target);
            const float elevation = std::asin(glm::dot(dir, orbit_up));
            EXPECT_LE(std::abs(elevation), limit + 1e-4f);
            EXPECT_GE(sign * elevation, sign * previous_elevation - 1e-5f)
                << "turned back at " << i;
            previous_elevation = elevation;
            EXPECT_GT(glm::dot(c.up, orbit_up), 0.0f) << "flipped at step " << i;
            EXPECT_NEAR(distance(c), 400.0f, 1e-2f);
            expect_orthonormal_up(c);
        }
        EXPECT_NEAR(std::abs(previous_elevation), limit, 1e-4f);
        expect_server_accepts(c);
    }
}

TEST(SpaceMouseMotion, PanMovesEyeAndTargetEqually) {
    const sm::MotionSettings s;
    Camera c0 = front_camera();
    c0.target = {10.0f, -5.0f, 3.0f};
    c0.eye = {10.0f, -5.0f, 203.0f};  // distance 200
    sm::CameraMotion pan;
    pan.pan_right = 0.1f;
    pan.pan_up = -0.05f;
    const Camera c1 = sm::apply_motion(c0, pan, sm::orbit_axis_for(c0), s);
    const glm::vec3 d_eye = c1.eye - c0.eye;
    const glm::vec3 d_target = c1.target - c0.target;
    EXPECT_NEAR(glm::length(d_eye - d_target), 0.0f, 1e-4f);
    EXPECT_NEAR(d_target.x, 20.0f, 1e-3f);   // 0.1 distances to the right (+x)
    EXPECT_NEAR(d_target.y, -10.0f, 1e-3f);  // 0.05 distances down
    EXPECT_NEAR(d_target.z, 0.0f, 1e-4f);    // in the view plane
    EXPECT_NEAR(distance(c1), 200.0f, 1e-3f);
    EXPECT_NEAR(glm::dot(forward(c1), forward(c0)), 1.0f, 1e-6f);

    // Pan is clamped to the coordinate limit (eye and target still move together).
    sm::MotionSettings tight = s;
    tight.max_coordinate = 50.0f;
    sm::CameraMotion far;
    far.pan_right = 10.0f;
    const Camera c2 = sm::apply_motion(c0, far, sm::orbit_axis_for(c0), tight);
    EXPECT_FLOAT_EQ(c2.target.x, 50.0f);
    EXPECT_NEAR(glm::length((c2.eye - c0.eye) - (c2.target - c0.target)), 0.0f, 1e-4f);
}

TEST(SpaceMouseMotion, ZoomDolliesAndClamps) {
    sm::MotionSettings s;
    s.min_distance = 5.0f;
    s.max_distance = 1000.0f;
    const Camera c0 = front_camera();
    const glm::vec3 up = sm::orbit_axis_for(c0);
    sm::CameraMotion in;
    in.zoom = std::log(2.0f);
    const Camera c1 = sm::apply_motion(c0, in, up, s);
    EXPECT_NEAR(distance(c1), 200.0f, 1e-3f);
    EXPECT_EQ(c1.target, c0.target);
    EXPECT_NEAR(glm::dot(forward(c1), forward(c0)), 1.0f, 1e-6f);

    in.zoom = 100.0f;
    const Camera c2 = sm::apply_motion(c0, in, up, s);
    EXPECT_NEAR(distance(c2), 5.0f, 1e-4f);
    EXPECT_GT(c2.eye.z, 0.0f);  // never through the target
    expect_server_accepts(c2);

    sm::CameraMotion out;
    out.zoom = -100.0f;
    const Camera c3 = sm::apply_motion(c0, out, up, s);
    EXPECT_NEAR(distance(c3), 1000.0f, 1e-2f);

    // eye == target (not a valid camera): looked at along -z from min_distance.
    Camera degenerate = c0;
    degenerate.eye = degenerate.target;
    const Camera c4 = sm::apply_motion(degenerate, sm::CameraMotion{}, up, s);
    EXPECT_NEAR(distance(c4), 5.0f, 1e-4f);
    expect_server_accepts(c4);
}

TEST(SpaceMouseMotion, OrbitAxisForDegenerateUp) {
    Camera c = front_camera();
    c.up = {0.0f, 0.0f, 1.0f};  // parallel to the view direction
    const glm::vec3 axis = sm::orbit_axis_for(c);
    EXPECT_NEAR(glm::length(axis), 1.0f, 1e-6f);
    EXPECT_NEAR(glm::dot(axis, forward(c)), 0.0f, 1e-6f);
    sm::CameraMotion m;
    m.yaw = 0.2f;
    m.pitch = 0.2f;
    const Camera out = sm::apply_motion(c, m, axis, sm::MotionSettings{});
    expect_orthonormal_up(out);
    expect_server_accepts(out);
}

TEST(SpaceMouseMotion, CameraPatchJson) {
    const auto j = sm::camera_patch_json(front_camera());
    ASSERT_TRUE(j.contains("camera"));
    EXPECT_EQ(j["camera"]["eye"][2], 400.0);
    EXPECT_EQ(j.size(), 1u);
    expect_server_accepts(front_camera());
}

TEST(SpaceMouseMotion, SettingsValidation) {
    EXPECT_TRUE(sm::validate(sm::MotionSettings{}));
    auto bad = [](auto change) {
        sm::MotionSettings s;
        change(s);
        return sm::validate(s);
    };
    EXPECT_FALSE(bad([](sm::MotionSettings& s) { s.dead_zone[2] = 350; }));
    EXPECT_FALSE(bad([](sm::MotionSettings& s) { s.dead_zone[0] = -1; }));
    EXPECT_FALSE(bad([](sm::MotionSettings& s) { s.full_scale = 0; }));
    EXPECT_FALSE(bad([](sm::MotionSettings& s) { s.translation_sensitivity = -1.0f; }));
    EXPECT_FALSE(bad([](sm::MotionSettings& s) { s.rotation_sensitivity = NAN; }));
    EXPECT_FALSE(bad([](sm::MotionSettings& s) { s.max_patch_rate_hz = 0.0; }));
    EXPECT_FALSE(bad([](sm::MotionSettings& s) { s.max_patch_rate_hz = 5000.0; }));
    EXPECT_FALSE(bad([](sm::MotionSettings& s) { s.min_distance = 0.0f; }));
    EXPECT_FALSE(bad([](sm::MotionSettings& s) { s.max_distance = 0.5f; }));
    EXPECT_FALSE(bad([](sm::MotionSettings& s) { s.pole_margin_deg = 0.0f; }));
    auto msg = bad([](sm::MotionSettings& s) { s.dead_zone[3] = 400; });
    ASSERT_FALSE(msg);
    EXPECT_NE(msg.error().find("dead_zone[3]"), std::string::npos) << msg.error();
}

// ---- Rate limiter ----------------------------------------------------------------------------

TEST(SpaceMouseRateLimiter, MergesMotionAndCapsTheRate) {
    using Clock = sm::PatchRateLimiter::Clock;
    sm::PatchRateLimiter limiter(30.0);
    const Clock::time_point t0{};    // an injected clock: no sleeps
    EXPECT_FALSE(limiter.take(t0));  // nothing pending

    // 1000 motion samples over one second (one per millisecond), a patch asked for each time.
    sm::CameraMotion added, emitted;
    int patches = 0;
    Clock::time_point last_patch{};
    for (int i = 0; i < 1000; ++i) {
        const auto now = t0 + std::chrono::milliseconds(i);
        sm::CameraMotion m;
        m.yaw = 0.001f;
        m.pan_right = 0.002f * static_cast<float>(i % 7);
        m.zoom = -0.0005f;
        limiter.add(m);
        added += m;
        if (auto p = limiter.take(now)) {
            if (patches > 0) {
                EXPECT_GE(now - last_patch, limiter.period());
            }
            last_patch = now;
            ++patches;
            emitted += *p;
        }
    }
    EXPECT_EQ(patches, 30);  // at 0, 34, 67, ... ms
    // What has not gone out yet is still pending; nothing is lost.
    emitted += limiter.pending();
    EXPECT_NEAR(emitted.yaw, added.yaw, 1e-4f);
    EXPECT_NEAR(emitted.pan_right, added.pan_right, 1e-4f);
    EXPECT_NEAR(emitted.zoom, added.zoom, 1e-5f);
    EXPECT_NEAR(added.yaw, 1.0f, 1e-3f);

    // The first motion after a pause goes out at once.
    sm::PatchRateLimiter fresh(10.0);
    sm::CameraMotion m;
    m.pitch = 0.1f;
    fresh.add(m);
    ASSERT_TRUE(fresh.take(t0 + std::chrono::seconds(5)));
    fresh.add(m);
    EXPECT_FALSE(fresh.take(t0 + std::chrono::seconds(5) + std::chrono::milliseconds(99)));
    EXPECT_EQ(fresh.next_allowed(), t0 + std::chrono::seconds(5) + std::chrono::milliseconds(100));
    auto p = fresh.take(t0 + std::chrono::seconds(5) + std::chrono::milliseconds(100));
    ASSERT_TRUE(p);
    EXPECT_FLOAT_EQ(p->pitch, 0.1f);
}

// ---- Buttons ---------------------------------------------------------------------------------

TEST(SpaceMouseButtons, DefaultMapAndBindings) {
    auto map = sm::default_button_map();
    EXPECT_EQ(map[0], sm::Action::next_preset);
    EXPECT_EQ(map[1], sm::Action::reset_view);
    EXPECT_EQ(map[2], sm::Action::none);

    ASSERT_TRUE(sm::parse_button_binding("2=toggle_lens", map));
    EXPECT_EQ(map[2], sm::Action::toggle_lens);
    ASSERT_TRUE(sm::parse_button_binding("0=none", map));
    EXPECT_EQ(map[0], sm::Action::none);
    EXPECT_FALSE(sm::parse_button_binding("2", map));
    EXPECT_FALSE(sm::parse_button_binding("32=snapshot", map));
    EXPECT_FALSE(sm::parse_button_binding("-1=snapshot", map));
    EXPECT_FALSE(sm::parse_button_binding("x=snapshot", map));
    auto unknown = sm::parse_button_binding("3=explode", map);
    ASSERT_FALSE(unknown);
    EXPECT_NE(unknown.error().find("reset_view"), std::string::npos) << unknown.error();

    for (auto a : {sm::Action::none, sm::Action::next_preset, sm::Action::previous_preset,
                   sm::Action::reset_view, sm::Action::toggle_lens, sm::Action::snapshot}) {
        EXPECT_EQ(sm::parse_action(sm::to_string(a)), a);
    }
}

// ---- SpaceMouse over a scripted source -------------------------------------------------------

namespace {

using Clock = sm::SpaceMouse::Clock;

/// A HID source that plays a script and moves an injected clock: a report takes 1 ms (or its
/// delay, at most the wait), a
/// timeout (or an empty script) the whole wait, an error the whole wait too; after an error it
/// stays away (errors) until the next report, as the USB source does while the device is away.
class ScriptedSource final : public sm::HidSource {
  public:
    struct Step {
        enum Kind { report, timeout, error } kind = timeout;
        Bytes bytes;
        std::string message;
        milliseconds delay{1};  // a report arrives after this (at most the wait)
    };

    explicit ScriptedSource(std::shared_ptr<Clock::time_point> clock) : clock_(std::move(clock)) {}

    void push_report(Bytes b, milliseconds delay = milliseconds(1)) {
        steps_.push_back({Step::report, std::move(b), {}, delay});
    }
    void push_error(std::string m) { steps_.push_back({Step::error, {}, std::move(m), {}}); }

    std::expected<std::optional<std::vector<std::uint8_t>>, std::string> read_report(
        milliseconds timeout) override {
        waits.push_back(timeout);
        if (steps_.empty()) {
            *clock_ += timeout;
            if (away_) {  // still unplugged
                return std::unexpected(std::string("not connected"));
            }
            return std::optional<Bytes>{};
        }
        Step s = std::move(steps_.front());
        steps_.pop_front();
        switch (s.kind) {
            case Step::report:
                away_ = false;
                *clock_ += std::min(s.delay, timeout);
                return std::optional<Bytes>{std::move(s.bytes)};
            case Step::error:
                away_ = true;
                *clock_ += timeout;
                return std::unexpected(s.message);
            case Step::timeout:
                break;
        }
        *clock_ += timeout;
        return std::optional<Bytes>{};
    }
    std::string description() const override { return "scripted SpaceNavigator"; }

    std::vector<milliseconds> waits;

  private:
    std::shared_ptr<Clock::time_point> clock_;
    std::deque<Step> steps_;
    bool away_ = false;  // after an error, until the next report
};

struct Rig {
    std::shared_ptr<Clock::time_point> clock =
        std::make_shared<Clock::time_point>(Clock::time_point{} + std::chrono::hours(1));
    ScriptedSource* source = nullptr;
    std::optional<sm::SpaceMouse> mouse;

    explicit Rig(sm::SpaceMouseSettings settings = {}, Camera camera = front_camera()) {
        auto src = std::make_unique<ScriptedSource>(clock);
        source = src.get();
        auto created =
            sm::SpaceMouse::create(std::move(src), settings, camera, [c = clock] { return *c; });
        EXPECT_TRUE(created) << (created ? "" : created.error());
        mouse.emplace(std::move(*created));
    }
};

// SpaceNavigator reports (split style).
const Bytes kPushDown{0x01, 0x00, 0x00, 0x00, 0x00, 0x5e, 0x01};  // tz = +350: zoom in
const Bytes kTranslationAtRest{0x01, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00};
const Bytes kTwist{0x02, 0x00, 0x00, 0x00, 0x00, 0x5e, 0x01};  // rz = +350
const Bytes kRotationAtRest{0x02, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00};
const Bytes kLeftDown{0x03, 0x01, 0x00};
const Bytes kButtonsUp{0x03, 0x00, 0x00};
const Bytes kRightDown{0x03, 0x02, 0x00};

/// Polls until a camera patch comes (at most `polls` times).
std::optional<sm::events::CameraPatch> poll_for_patch(sm::SpaceMouse& mouse, int polls,
                                                      milliseconds timeout) {
    for (int i = 0; i < polls; ++i) {
        sm::Event e = mouse.poll(timeout);
        if (auto* p = std::get_if<sm::events::CameraPatch>(&e)) {
            return *p;
        }
        EXPECT_TRUE(std::holds_alternative<sm::events::Nothing>(e)) << e.index();
    }
    return std::nullopt;
}

}  // namespace

TEST(SpaceMouseEndToEnd, HoldingTheCapZoomsAtTheCappedPatchRate) {
    sm::SpaceMouseSettings settings;
    settings.motion.max_patch_rate_hz = 10.0;
    Rig rig(settings);
    rig.source->push_report(kPushDown);

    int patches = 0;
    float zoom = 0.0f;
    Camera last = rig.mouse->camera();
    const auto start = *rig.clock;
    while (*rig.clock - start < std::chrono::seconds(1)) {
        sm::Event e = rig.mouse->poll(milliseconds(50));
        if (auto* p = std::get_if<sm::events::CameraPatch>(&e)) {
            ++patches;
            zoom += p->motion.zoom;
            EXPECT_LT(distance(p->camera), distance(last));
            EXPECT_EQ(p->camera.target, glm::vec3(0.0f));
            last = p->camera;
        } else {
            EXPECT_TRUE(std::holds_alternative<sm::events::Nothing>(e)) << e.index();
        }
    }
    EXPECT_GE(patches, 9);
    EXPECT_LE(patches, 11);  // 10 Hz over one second
    // The camera moved by all the motion the patches carried; while the cap is held the polls
    // waited only until the next patch was due.
    EXPECT_NEAR(distance(rig.mouse->camera()), 400.0f * std::exp(-zoom), 1e-2f);
    EXPECT_NEAR(zoom, 1.0f, 0.15f);  // ~1 s at full deflection, zoom_per_s 1
    for (std::size_t i = 1; i < rig.source->waits.size(); ++i) {
        EXPECT_LE(rig.source->waits[i], milliseconds(100));
    }

    // Let go: the last motion goes out, then nothing.
    rig.source->push_report(kTranslationAtRest);
    for (int i = 0; i < 5; ++i) {
        rig.mouse->poll(milliseconds(50));
    }
    const Camera rest = rig.mouse->camera();
    for (int i = 0; i < 5; ++i) {
        EXPECT_TRUE(std::holds_alternative<sm::events::Nothing>(rig.mouse->poll(milliseconds(50))));
    }
    EXPECT_EQ(rig.mouse->camera().eye, rest.eye);
    EXPECT_EQ(rig.mouse->stats().reports, 2u);
}

TEST(SpaceMouseEndToEnd, ButtonsAndADisconnect) {
    Rig rig;
    rig.source->push_report(kLeftDown);
    auto e = rig.mouse->poll(milliseconds(10));
    auto* b = std::get_if<sm::events::Button>(&e);
    ASSERT_NE(b, nullptr) << e.index();
    EXPECT_EQ(b->button, 0);
    EXPECT_EQ(b->action, sm::Action::next_preset);

    rig.source->push_report(kButtonsUp);  // a release: no event
    EXPECT_TRUE(std::holds_alternative<sm::events::Nothing>(rig.mouse->poll(milliseconds(10))));
    rig.source->push_report(kRightDown);
    e = rig.mouse->poll(milliseconds(10));
    b = std::get_if<sm::events::Button>(&e);
    ASSERT_NE(b, nullptr);
    EXPECT_EQ(b->action, sm::Action::reset_view);

    // Twisting, then the device goes away mid-motion: reported once, the axes back at rest.
    rig.source->push_report(kTwist);
    ASSERT_TRUE(poll_for_patch(*rig.mouse, 3, milliseconds(10)));
    EXPECT_EQ(rig.mouse->axes()[sm::rz], 350);
    rig.source->push_error("SpaceMouse unplugged");
    bool lost = false;
    for (int i = 0; i < 6; ++i) {
        auto ev = rig.mouse->poll(milliseconds(40));
        if (auto* l = std::get_if<sm::events::DeviceLost>(&ev)) {
            EXPECT_FALSE(lost) << "lost reported twice";
            EXPECT_EQ(l->reason, "SpaceMouse unplugged");
            lost = true;
        }
    }
    EXPECT_TRUE(lost);
    EXPECT_FALSE(rig.mouse->connected());
    EXPECT_EQ(rig.mouse->axes(), (sm::Axes{}));
    const Camera after_loss = rig.mouse->camera();
    for (int i = 0; i < 3; ++i) {
        EXPECT_TRUE(std::holds_alternative<sm::events::Nothing>(rig.mouse->poll(milliseconds(40))));
    }
    EXPECT_EQ(rig.mouse->camera().eye, after_loss.eye);  // no motion while it is away

    // Back: arrived, then its first report (a button held while plugging in) is handled.
    rig.source->push_report(kLeftDown);
    e = rig.mouse->poll(milliseconds(10));
    auto* arrived = std::get_if<sm::events::DeviceArrived>(&e);
    ASSERT_NE(arrived, nullptr) << e.index();
    EXPECT_EQ(arrived->description, "scripted SpaceNavigator");
    EXPECT_TRUE(rig.mouse->connected());
    e = rig.mouse->poll(milliseconds(10));
    ASSERT_TRUE(std::holds_alternative<sm::events::Button>(e)) << e.index();
}

TEST(SpaceMouseEndToEnd, GarbledReportsAreSkipped) {
    Rig rig;
    rig.source->push_report(Bytes{0x01, 0x10});  // short
    rig.source->push_report(Bytes{});            // empty
    rig.source->push_report(kLeftDown);
    EXPECT_TRUE(std::holds_alternative<sm::events::Nothing>(rig.mouse->poll(milliseconds(10))));
    EXPECT_TRUE(std::holds_alternative<sm::events::Nothing>(rig.mouse->poll(milliseconds(10))));
    EXPECT_TRUE(std::holds_alternative<sm::events::Button>(rig.mouse->poll(milliseconds(10))));
    EXPECT_EQ(rig.mouse->stats().rejected, 2u);
    EXPECT_EQ(rig.mouse->stats().reports, 1u);
    EXPECT_NE(rig.mouse->stats().last_rejection.find("empty"), std::string::npos);
    EXPECT_TRUE(rig.mouse->connected());
}

TEST(SpaceMouseEndToEnd, SetCameraDropsStalePatches) {
    sm::SpaceMouseSettings settings;
    settings.motion.max_patch_rate_hz = 5.0;
    Rig rig(settings);
    rig.source->push_report(kTwist);
    ASSERT_TRUE(poll_for_patch(*rig.mouse, 3, milliseconds(10)));
    // The right button (reset_view) pressed while twisting, just as the next patch falls due:
    // the button comes first, the patch is queued behind it.
    rig.source->push_report(kRightDown, milliseconds(1000));
    auto e = rig.mouse->poll(milliseconds(1000));
    ASSERT_TRUE(std::holds_alternative<sm::events::Button>(e)) << e.index();
    // The drive command resets the view: the queued patch must not undo it.
    Camera reset = front_camera();
    reset.eye = {0.0f, -300.0f, 0.0f};
    reset.up = {0.0f, 0.0f, 1.0f};
    rig.mouse->set_camera(reset);
    rig.source->push_report(kRotationAtRest, milliseconds(0));  // let go at once
    for (int i = 0; i < 5; ++i) {
        auto ev = rig.mouse->poll(milliseconds(100));
        EXPECT_FALSE(std::holds_alternative<sm::events::CameraPatch>(ev)) << i;
    }
    EXPECT_EQ(rig.mouse->camera().eye, reset.eye);

    // Motion continues from the new camera, orbiting about its up (+z).
    rig.source->push_report(kTwist);
    auto moved = poll_for_patch(*rig.mouse, 10, milliseconds(50));
    ASSERT_TRUE(moved);
    EXPECT_NEAR(moved->camera.eye.z, 0.0f, 1e-3f);
    EXPECT_NEAR(glm::length(moved->camera.eye), 300.0f, 1e-2f);
    EXPECT_NEAR(moved->camera.up.z, 1.0f, 1e-5f);
}

TEST(SpaceMouseEndToEnd, CreateChecksItsArguments) {
    auto clock = std::make_shared<Clock::time_point>();
    sm::SpaceMouseSettings bad;
    bad.motion.max_patch_rate_hz = -1.0;
    auto m = sm::SpaceMouse::create(std::make_unique<ScriptedSource>(clock), bad, front_camera());
    ASSERT_FALSE(m);
    EXPECT_NE(m.error().find("max_patch_rate_hz"), std::string::npos) << m.error();
    EXPECT_FALSE(sm::SpaceMouse::create(nullptr, {}, front_camera()));
}

// ---- The libusb layer ------------------------------------------------------------------------

TEST(SpaceMouseUsb, FindsTheHidInterruptInEndpoint) {
    // A composite device: a vendor-specific interface with a bulk IN endpoint, then a HID
    // interface with an interrupt OUT and an interrupt IN endpoint.
    libusb_endpoint_descriptor vendor_eps[1] = {};
    vendor_eps[0].bEndpointAddress = 0x82;
    vendor_eps[0].bmAttributes = LIBUSB_TRANSFER_TYPE_BULK;
    libusb_endpoint_descriptor hid_eps[2] = {};
    hid_eps[0].bEndpointAddress = 0x01;  // OUT
    hid_eps[0].bmAttributes = LIBUSB_TRANSFER_TYPE_INTERRUPT;
    hid_eps[1].bEndpointAddress = 0x83;  // IN
    hid_eps[1].bmAttributes = LIBUSB_TRANSFER_TYPE_INTERRUPT;
    hid_eps[1].wMaxPacketSize = 16;

    libusb_interface_descriptor alts[2] = {};
    alts[0].bInterfaceNumber = 0;
    alts[0].bInterfaceClass = LIBUSB_CLASS_VENDOR_SPEC;
    alts[0].bNumEndpoints = 1;
    alts[0].endpoint = vendor_eps;
    alts[1].bInterfaceNumber = 1;
    alts[1].bInterfaceClass = LIBUSB_CLASS_HID;
    alts[1].bNumEndpoints = 2;
    alts[1].endpoint = hid_eps;
    libusb_interface interfaces[2] = {};
    interfaces[0].altsetting = &alts[0];
    interfaces[0].num_altsetting = 1;
    interfaces[1].altsetting = &alts[1];
    interfaces[1].num_altsetting = 1;
    libusb_config_descriptor config = {};
    config.bNumInterfaces = 2;
    config.interface = interfaces;

    auto ep = sm::find_hid_endpoint(config);
    ASSERT_TRUE(ep);
    EXPECT_EQ(ep->interface_number, 1);
    EXPECT_EQ(ep->address, 0x83);
    EXPECT_EQ(ep->max_packet_size, 16);

    // Without an interrupt IN endpoint there is none.
    alts[1].bNumEndpoints = 1;
    EXPECT_FALSE(sm::find_hid_endpoint(config));
    config.bNumInterfaces = 0;
    config.interface = nullptr;
    EXPECT_FALSE(sm::find_hid_endpoint(config));
}

TEST(SpaceMouseUsb, NoDeviceIsAClearError) {
    auto listed = sm::list_usb_devices();
    if (!listed) {
        EXPECT_EQ(listed.error().kind, sm::UsbError::Kind::init_failed) << listed.error().message;
        EXPECT_NE(listed.error().message.find("libusb_init failed"), std::string::npos)
            << listed.error().message;
        GTEST_SKIP() << "libusb_init fails on this machine, so the no-device path cannot run: "
                     << listed.error().message;
    }
    if (!listed->empty()) {
        GTEST_SKIP() << "a 3Dconnexion device is attached (" << listed->front().match.name
                     << "), so the no-device path cannot run";
    }

    auto opened = sm::UsbSpaceMouse::open();
    ASSERT_FALSE(opened) << "opened " << (*opened)->description();
    EXPECT_EQ(opened.error().kind, sm::UsbError::Kind::no_device)
        << sm::to_string(opened.error().kind) << ": " << opened.error().message;
    const std::string& msg = opened.error().message;
    EXPECT_NE(msg.find("no 3Dconnexion 6-DOF controller found"), std::string::npos) << msg;
    EXPECT_NE(msg.find("046d"), std::string::npos) << msg;
    EXPECT_NE(msg.find("256f"), std::string::npos) << msg;
    EXPECT_NE(msg.find("udevadm control --reload-rules && udevadm trigger"), std::string::npos)
        << msg;
    EXPECT_NE(msg.find(std::string(sm::udev_rules_text())), std::string::npos) << msg;

    // The convenience opener passes the same message on.
    auto whole = sm::open_spacemouse({}, {}, front_camera());
    ASSERT_FALSE(whole);
    EXPECT_EQ(whole.error(), msg);
}

TEST(SpaceMouseUsb, WaitingForADeviceReturnsWithinTheTimeout) {
    auto listed = sm::list_usb_devices();
    if (!listed) {
        GTEST_SKIP() << "libusb_init fails here: " << listed.error().message;
    }
    if (!listed->empty()) {
        GTEST_SKIP() << "a 3Dconnexion device is attached";
    }
    sm::UsbOptions options;
    options.require_device = false;
    auto src = sm::UsbSpaceMouse::open(options);
    ASSERT_TRUE(src) << src.error().message;
    EXPECT_FALSE((*src)->connected());
    EXPECT_NE((*src)->description().find("not connected"), std::string::npos)
        << (*src)->description();
    const auto t0 = std::chrono::steady_clock::now();
    auto r = (*src)->read_report(milliseconds(0));
    auto r2 = (*src)->read_report(milliseconds(30));
    const auto elapsed = std::chrono::steady_clock::now() - t0;
    ASSERT_FALSE(r);
    ASSERT_FALSE(r2);
    EXPECT_NE(r2.error().find("not connected"), std::string::npos) << r2.error();
    EXPECT_LT(elapsed, std::chrono::seconds(2));
}
