// The client's view of a review session: the state kept from the server's messages (floor,
// participants, state seq, camera) and the one line each message is told as.
#include <gtest/gtest.h>

#include <nlohmann/json.hpp>

#include "drive_control.hpp"
#include "session_events.hpp"

namespace {

using nlohmann::json;
using tc::cli::SessionState;

/// A server message's text decoded as the client decodes it (parse_server_message).
tc::protocol::ServerMessage decoded(const std::string& text) {
    auto m = tc::protocol::parse_server_message(std::string_view(text));
    EXPECT_TRUE(m) << m.error() << " in " << text;
    return m ? *m : tc::protocol::ServerMessage(std::monostate{});
}

/// What `s` tells of the message `text`.
std::string tell(SessionState& s, const std::string& text) {
    return s.apply(decoded(text));
}

tc::protocol::SessionDescription session_message() {
    return std::get<tc::protocol::SessionDescription>(
        decoded(R"({"type":"session","id":"k3p9abcdef","name":"tracts","dataset":"phantom",
      "created_by":"dr-chen","you":2,"rejoined":false,"state_seq":3,
      "participants":[
        {"id":1,"user":"dr-chen","role":"presenter","present":true,"following":true,"tier":"full"},
        {"id":2,"user":"dr-lee","role":"viewer","present":true,"following":true,"tier":"small"}],
      "floor":{"holder":1,"requests":[]},
      "scene":{"camera":{"eye":[0,-300,0],"target":[0,0,0],"up":[0,0,1],"fov_deg":35}},
      "annotations":[]})"));
}

TEST(ClientSession, TheSessionMessageGivesTheStateAndTheDescription) {
    const SessionState s(session_message());
    EXPECT_EQ(s.id(), "k3p9abcdef");
    EXPECT_EQ(s.you(), 2u);
    EXPECT_EQ(s.holder(), 1u);
    EXPECT_FALSE(s.driving());
    EXPECT_EQ(s.state_seq(), 3u);
    ASSERT_TRUE(s.camera());
    EXPECT_EQ(s.camera()->eye.y, -300.0f);
    EXPECT_FALSE(s.camera_changed);
    EXPECT_EQ(s.present(), 2u);
    EXPECT_EQ(s.who(1), "dr-chen (1)");
    EXPECT_EQ(s.who(2), "you (2)");
    EXPECT_EQ(s.who(9), "participant 9");
    EXPECT_EQ(s.describe(),
              "session k3p9abcdef \"tracts\" on phantom: you are 2; 2 present; floor: dr-chen (1)");
}

TEST(ClientSession, FloorEventsAreToldAndTracked) {
    SessionState s(session_message());
    EXPECT_EQ(
        tell(
            s,
            R"({"type":"participant","session":"k3p9abcdef","event":"joined","participant":{"id":3,"user":"dr-park","role":"viewer","tier":"low"}})"),
        "participant joined: dr-park (3), viewer, tier low");
    EXPECT_EQ(s.present(), 3u);
    EXPECT_EQ(
        tell(
            s,
            R"({"type":"floor_state","session":"k3p9abcdef","event":"requested","by":3,"subject":3,"floor":{"holder":1,"requests":[3,2]}})"),
        "floor: dr-park (3) asks for it (held by dr-chen (1))");
    EXPECT_EQ(s.oldest_requester(), 3u);
    EXPECT_EQ(
        tell(
            s,
            R"({"type":"floor_state","session":"k3p9abcdef","event":"handed_over","by":1,"from":1,"to":2,"floor":{"holder":2,"requests":[3]}})"),
        "floor: handed over from dr-chen (1) to you (2) (you have the floor)");
    EXPECT_TRUE(s.driving());
    EXPECT_EQ(
        tell(
            s,
            R"({"type":"floor_state","session":"k3p9abcdef","event":"taken","by":1,"from":2,"to":1,"floor":{"holder":1,"requests":[3]}})"),
        "floor: taken by dr-chen (1) from you (2) (you no longer have the floor)");
    EXPECT_FALSE(s.driving());
    EXPECT_EQ(
        tell(
            s,
            R"({"type":"floor_state","session":"k3p9abcdef","event":"released","by":1,"from":1,"floor":{"holder":null,"requests":[]}})"),
        "floor: released by dr-chen (1)");
    EXPECT_FALSE(s.holder());
    EXPECT_FALSE(s.oldest_requester());
    EXPECT_EQ(
        tell(
            s,
            R"({"type":"participant","session":"k3p9abcdef","event":"left","participant":{"id":3,"user":"dr-park","role":"viewer","present":false}})"),
        "participant left: dr-park (3)");
    EXPECT_EQ(s.present(), 2u);
}

TEST(ClientSession, ScenesPointersAnnotationsAndBookmarksAreToldAsText) {
    SessionState s(session_message());
    EXPECT_EQ(
        tell(
            s,
            R"({"type":"scene","session":"k3p9abcdef","by":1,"state_seq":7,"patch":{"camera":{"eye":[10,-300,0],"target":[0,0,0],"up":[0,0,1]}}})"),
        "scene: state seq 7 by dr-chen (1): camera");
    EXPECT_EQ(s.state_seq(), 7u);
    EXPECT_TRUE(s.camera_changed);
    EXPECT_EQ(s.camera()->eye.x, 10.0f);
    EXPECT_EQ(
        tell(
            s,
            R"({"type":"pointer","session":"k3p9abcdef","from":1,"user":"dr-chen","visible":true,"screen":[0.25,0.75],"label":"here"})"),
        "pointer: dr-chen (1) at [0.25, 0.75] on screen \"here\"");
    EXPECT_EQ(tell(s, R"({"type":"pointer","session":"k3p9abcdef","from":1,"visible":false})"),
              "pointer: dr-chen (1) hidden");
    EXPECT_EQ(
        tell(
            s,
            R"({"type":"annotation","session":"k3p9abcdef","id":4,"by":1,"user":"dr-chen","world":[1.5,-2,30],"label":"genu"})"),
        "annotation 4 by dr-chen (1) at [1.5, -2, 30] mm \"genu\"");
    EXPECT_EQ(tell(s, R"({"type":"annotation_removed","session":"k3p9abcdef","id":4,"by":2})"),
              "annotation 4 removed by you (2)");
    EXPECT_EQ(
        tell(
            s,
            R"({"type":"bookmark","session":"k3p9abcdef","bookmark":{"id":5,"name":"cc","created_by":"dr-chen","session":"k3p9abcdef","dataset":"phantom","created_at_ms":1766000000000}})"),
        "bookmark 5 saved: \"cc\" by dr-chen");
    EXPECT_EQ(
        tell(
            s,
            R"({"type":"scene","session":"k3p9abcdef","by":1,"state_seq":9,"restored":5,"scene":{"camera":{"eye":[0,-200,0],"target":[0,0,0],"up":[0,0,1]}}})"),
        "scene: bookmark 5 restored by dr-chen (1), state seq 9");
    EXPECT_EQ(s.camera()->eye.y, -200.0f);
    // Not a session event: nothing to tell.
    EXPECT_EQ(tell(s, R"({"type":"progress","dataset":"phantom","stage":"upload","fraction":0.5})"),
              "");
    EXPECT_EQ(s.apply(tc::protocol::ServerMessage(std::monostate{})), "");
    // A type this client does not know decodes to nothing, which tells nothing; garbage of a
    // known type is an error of the decoder, not an exception.
    EXPECT_EQ(tell(s, R"({"type":"from_a_newer_server","x":1})"), "");
    using tc::protocol::parse_server_message;
    EXPECT_FALSE(parse_server_message(std::string_view("[1]")));
    EXPECT_FALSE(parse_server_message(std::string_view("{\"type\":")));
    auto bad = parse_server_message(
        std::string_view(R"({"type":"floor_state","session":"k3p9abcdef","floor":7,"by":"x"})"));
    ASSERT_FALSE(bad);
    EXPECT_NE(bad.error().find("malformed"), std::string::npos) << bad.error();
    EXPECT_FALSE(parse_server_message(
        std::string_view(R"({"type":"participant","session":"k3p9abcdef","participant":[1]})")));
    EXPECT_FALSE(parse_server_message(std::string_view(
        R"({"type":"floor_state","session":"k3p9abcdef","event":"stolen","by":1,"floor":{"holder":null,"requests":[]}})")));
    EXPECT_FALSE(s.left);
    EXPECT_EQ(tell(s, R"({"type":"session_left","session":"k3p9abcdef"})"),
              "left session k3p9abcdef");
    EXPECT_TRUE(s.left);
}

TEST(ClientSession, TheReviewKeysAreInDrivesTable) {
    using tc::cli::Action;
    EXPECT_EQ(tc::cli::action_for_key('b'), Action::save_bookmark);
    EXPECT_EQ(tc::cli::action_for_key('g'), Action::grant_floor);
    EXPECT_EQ(tc::cli::action_for_key('t'), Action::take_floor);
    EXPECT_NE(tc::cli::key_help().find("grant the floor"), std::string::npos);
    EXPECT_TRUE(tc::cli::is_camera_action(Action::orbit_left));
    EXPECT_TRUE(tc::cli::is_camera_action(Action::reset_view));
    EXPECT_FALSE(tc::cli::is_camera_action(Action::toggle_lens));
    EXPECT_FALSE(tc::cli::is_camera_action(Action::save_bookmark));
}

}  // namespace
