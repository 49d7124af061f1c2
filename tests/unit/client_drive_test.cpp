// tensorcast drive's controls (client_cli/drive_control.hpp): keys to actions, camera moves,
// and the merge patches the actions make.
#include <gtest/gtest.h>

#include <cmath>

#include <glm/geometric.hpp>
#include <glm/trigonometric.hpp>

#include "drive_control.hpp"
#include "tensorcast/protocol/scene.hpp"

namespace {

using tc::cli::Action;
using tc::protocol::Camera;

TEST(ClientDrive, KeysAndArrowSequencesBecomeActions) {
    tc::cli::KeyDecoder d;
    auto a = d.feed("aaww+q");
    const std::vector<Action> want{Action::orbit_left, Action::orbit_left, Action::orbit_up,
                                   Action::orbit_up,   Action::zoom_in,    Action::quit};
    EXPECT_EQ(a, want);
    // Arrows: ESC [ A..D and ESC O A..D; unknown sequences and keys are skipped.
    a = d.feed("\x1b[A\x1b[B\x1bOC\x1b[D\x1b[15~x1");
    const std::vector<Action> arrows{Action::orbit_up, Action::orbit_down, Action::orbit_right,
                                     Action::orbit_left, Action::toggle_filter_x};
    EXPECT_EQ(a, arrows);
    // A sequence split across two reads.
    EXPECT_TRUE(d.feed("\x1b").empty());
    EXPECT_TRUE(d.feed("[").empty());
    EXPECT_EQ(d.feed("C"), std::vector<Action>{Action::orbit_right});
    EXPECT_EQ(d.feed("\x1b"
                     "d"),
              std::vector<Action>{Action::orbit_right})
        << "a lone ESC";
    EXPECT_EQ(tc::cli::action_for_key('o'), Action::toggle_lens);
    EXPECT_EQ(tc::cli::action_for_key('m'), Action::toggle_mri);
    EXPECT_EQ(tc::cli::action_for_key(']'), Action::next_preset);
    EXPECT_FALSE(tc::cli::action_for_key('#'));
    EXPECT_EQ(tc::cli::to_string(Action::toggle_filter_mode), "toggle_filter_mode");
    EXPECT_NE(tc::cli::key_help().find("q, Ctrl-C"), std::string::npos);
}

Camera start() {
    Camera c;
    c.eye = {0, -300, 0};
    c.target = {0, 0, 0};
    c.up = {0, 0, 1};
    c.fov_deg = 35;
    return c;
}

double distance(const Camera& c) {
    return glm::length(glm::dvec3(c.eye) - glm::dvec3(c.target));
}

TEST(ClientDrive, OrbitKeepsTheDistanceAndTurnsAboutTheTarget) {
    const Camera c = start();
    const Camera r = tc::cli::orbit(c, 90, 0);
    EXPECT_NEAR(distance(r), 300, 1e-3);
    EXPECT_NEAR(r.eye.z, 0, 1e-3);
    EXPECT_NEAR(std::abs(r.eye.x), 300, 1e-3) << "a quarter turn about the up axis";
    EXPECT_EQ(r.target, c.target);
    // Turning right then left returns.
    const Camera back = tc::cli::orbit(r, -90, 0);
    EXPECT_NEAR(glm::length(glm::dvec3(back.eye) - glm::dvec3(c.eye)), 0, 1e-3);
    // Pitch raises the eye; up never becomes parallel to the view, even over the pole.
    Camera p = c;
    for (int i = 0; i < 12; ++i) {
        p = tc::cli::orbit(p, 0, 15);
        const glm::dvec3 view = glm::normalize(glm::dvec3(p.target) - glm::dvec3(p.eye));
        EXPECT_LT(std::abs(glm::dot(view, glm::normalize(glm::dvec3(p.up)))), 0.99) << i;
        EXPECT_NEAR(distance(p), 300, 1e-2);
    }
    EXPECT_GT(tc::cli::orbit(c, 0, 30).eye.z, 100);
}

TEST(ClientDrive, PanMovesEyeAndTargetAndZoomChangesTheDistance) {
    const Camera c = start();
    const Camera p = tc::cli::pan(c, 0.1, 0);
    const double h = 2 * 300 * std::tan(glm::radians(35.0) / 2);
    EXPECT_NEAR(glm::length(glm::dvec3(p.target) - glm::dvec3(c.target)), 0.1 * h, 1e-3);
    EXPECT_NEAR(p.eye.x - c.eye.x, p.target.x - c.target.x, 1e-4);
    EXPECT_NEAR(std::abs(p.target.x), 0.1 * h, 1e-3) << "right is along x for this view";
    const Camera up = tc::cli::pan(c, 0, 0.1);
    EXPECT_NEAR(up.target.z, 0.1 * h, 1e-3);
    EXPECT_NEAR(distance(tc::cli::zoom(c, 2.0)), 150, 1e-3);
    EXPECT_NEAR(distance(tc::cli::zoom(c, 0.5)), 600, 1e-3);
    EXPECT_NEAR(distance(tc::cli::zoom(c, 1e9)), 1.0, 1e-3) << "never closer than 1 mm";
    EXPECT_NEAR(distance(tc::cli::fit_aspect(c, 0.5)), 600, 1e-3);
    EXPECT_NEAR(distance(tc::cli::fit_aspect(c, 2.0)), 300, 1e-3);
}

TEST(ClientDrive, ActionsMakeMergePatchesOfTheScene) {
    tc::cli::DriveScene s(start());
    auto p = s.apply(Action::toggle_filter_x);
    ASSERT_EQ(p["dti"]["filters"].size(), 1u);
    EXPECT_EQ(p["dti"]["filters"][0]["direction"], nlohmann::json::parse("[1.0,0.0,0.0]"));
    EXPECT_EQ(p["dti"]["filters"][0]["hide"], false);
    p = s.apply(Action::toggle_filter_z);
    ASSERT_EQ(p["dti"]["filters"].size(), 2u);
    p = s.apply(Action::toggle_filter_mode);
    EXPECT_EQ(p["dti"]["filters"][1]["hide"], true);
    EXPECT_EQ(s.describe(), "filters x,z hide | lens off | mri off | preset balanced");
    p = s.apply(Action::clear_filters);
    EXPECT_TRUE(p["dti"]["filters"].empty());
    EXPECT_EQ(s.apply(Action::toggle_lens), nlohmann::json::parse(R"({"lens":{"enabled":true}})"));
    EXPECT_EQ(s.apply(Action::toggle_mri), nlohmann::json::parse(R"({"mri":{"enabled":true}})"));
    EXPECT_EQ(s.apply(Action::next_preset)["quality"]["preset"], "refined");
    EXPECT_EQ(s.apply(Action::next_preset)["quality"]["preset"], "reference");
    EXPECT_EQ(s.apply(Action::next_preset)["quality"]["preset"], "interactive");
    EXPECT_EQ(s.apply(Action::previous_preset)["quality"]["preset"], "reference");
    EXPECT_TRUE(s.apply(Action::quit).is_null());
    EXPECT_TRUE(s.apply(Action::orbit_left).is_null()) << "camera moves go through set_camera";
    EXPECT_TRUE(s.set_preset("balanced"));
    EXPECT_FALSE(s.set_preset("best"));
    // Every patch is a valid scene change.
    tc::cli::DriveScene t(start());
    nlohmann::json doc = tc::protocol::default_scene_json();
    for (Action a : {Action::toggle_filter_y, Action::toggle_filter_mode, Action::toggle_lens,
                     Action::toggle_mri, Action::next_preset}) {
        auto r = tc::protocol::apply_scene_patch(doc, t.apply(a));
        ASSERT_TRUE(r) << tc::cli::to_string(a) << ": " << r.error().message;
        doc = r->doc;
    }
    auto cam = tc::protocol::apply_scene_patch(doc, t.set_camera(t.moved(Action::orbit_up)));
    ASSERT_TRUE(cam) << cam.error().message;
    // Camera actions move from the current camera; reset returns home.
    tc::cli::DriveScene u(start());
    u.set_camera(u.moved(Action::zoom_in));
    EXPECT_NEAR(distance(u.camera()), 300 / 1.15, 1e-2);
    u.set_camera(u.moved(Action::reset_view));
    EXPECT_NEAR(distance(u.camera()), 300, 1e-3);
}

}  // namespace
