// Message codec and scene validation: every error names its code and field.
#include "tensorcast/protocol/messages.hpp"
#include "tensorcast/protocol/scene.hpp"

#include <gtest/gtest.h>

#include <ostream>

namespace tc::protocol {
namespace {

using nlohmann::json;

ProtocolError parse_error(std::string_view text) {
    auto r = parse_client_message(text);
    EXPECT_FALSE(r.has_value()) << text;
    return r ? ProtocolError{} : r.error();
}

TEST(Messages, DecodesEachClientMessage) {
    auto h = parse_client_message(R"({"type":"hello","protocol":1,"client":"t","token":"x"})");
    ASSERT_TRUE(h);
    ASSERT_TRUE(std::holds_alternative<Hello>(*h));
    EXPECT_EQ(std::get<Hello>(*h).client, "t");
    EXPECT_EQ(std::get<Hello>(*h).token, "x");

    auto l = parse_client_message(R"({"type":"load","dataset":"phantom","seq":4})");
    ASSERT_TRUE(l && std::holds_alternative<Load>(*l));
    EXPECT_EQ(std::get<Load>(*l).dataset, "phantom");
    EXPECT_EQ(std::get<Load>(*l).seq, 4u);

    auto u = parse_client_message(R"({"type":"update","seq":9,"scene":{"viewport":{"width":64}}})");
    ASSERT_TRUE(u && std::holds_alternative<Update>(*u));
    EXPECT_EQ(std::get<Update>(*u).seq, 9u);
    EXPECT_EQ(std::get<Update>(*u).scene["viewport"]["width"], 64);

    auto r = parse_client_message(R"({"type":"render","seq":10,"encoding":"jpeg","quality":70})");
    ASSERT_TRUE(r && std::holds_alternative<Render>(*r));
    EXPECT_EQ(std::get<Render>(*r).encoding, Encoding::jpeg);
    EXPECT_EQ(std::get<Render>(*r).quality, 70);
    EXPECT_EQ(std::get<Render>(*r).seq, 10u);
}

TEST(Messages, EncodeDecodeRoundTrip) {
    const std::vector<ClientMessage> messages{
        Hello{1, "cli", std::string("tok")}, Load{"phantom", 2},
        Update{3, json{{"fa_ramp", {{"low", 0.1}}}}}, Render{7, Encoding::jpeg, 55}};
    for (const auto& m : messages) {
        auto back = parse_client_message(to_json(m).dump());
        ASSERT_TRUE(back) << to_json(m).dump();
        EXPECT_EQ(to_json(*back), to_json(m));
    }
}

TEST(Messages, MalformedInputGetsSpecificErrors) {
    EXPECT_EQ(parse_error("{not json").code, ErrorCode::bad_json);
    EXPECT_EQ(parse_error("").code, ErrorCode::bad_json);
    EXPECT_EQ(parse_error("[1,2]").code, ErrorCode::bad_message);
    auto no_type = parse_error(R"({"seq":5})");
    EXPECT_EQ(no_type.code, ErrorCode::bad_message);
    EXPECT_EQ(no_type.seq, 5u);
    EXPECT_EQ(no_type.field, "type");
    auto unknown = parse_error(R"({"type":"explode","seq":6})");
    EXPECT_EQ(unknown.code, ErrorCode::unknown_type);
    EXPECT_EQ(unknown.seq, 6u);
    EXPECT_EQ(parse_error(R"({"type":"hello"})").field, "protocol");
    EXPECT_EQ(parse_error(R"({"type":"load","dataset":""})").field, "dataset");
    EXPECT_EQ(parse_error(R"({"type":"load","dataset":3})").field, "dataset");
    EXPECT_EQ(parse_error(R"({"type":"update","scene":{}})").field, "seq");
    EXPECT_EQ(parse_error(R"({"type":"update","seq":-1,"scene":{}})").field, "seq");
    auto no_scene = parse_error(R"({"type":"update","seq":3})");
    EXPECT_EQ(no_scene.field, "scene");
    EXPECT_EQ(no_scene.seq, 3u);
    EXPECT_EQ(parse_error(R"({"type":"render","encoding":"gif"})").field, "encoding");
    EXPECT_EQ(parse_error(R"({"type":"render","quality":0})").field, "quality");
    EXPECT_EQ(parse_error(R"({"type":"render","seq":"x"})").field, "seq");
}

TEST(Messages, RefusesPathologicalInput) {
    EXPECT_EQ(json_nesting_depth(R"({"a":[1,{"b":[]}]})"), 4);
    EXPECT_EQ(json_nesting_depth(R"({"s":"[[[[{{{{\"]]]"})"), 1);  // brackets in strings
    const std::string deep(40, '[');
    EXPECT_EQ(parse_error(R"({"type":"update","seq":1,"scene":{"x":)" + deep + "}").code,
              ErrorCode::bad_json);
    // A JSON number that does not fit an int must not wrap onto protocol 1.
    auto h = parse_client_message(R"({"type":"hello","protocol":4294967297})");
    ASSERT_TRUE(h);
    EXPECT_NE(std::get<Hello>(*h).protocol, kProtocolVersion);
    // seq 0 is reserved for "no update yet".
    EXPECT_EQ(parse_error(R"({"type":"update","seq":0,"scene":{}})").field, "seq");
}

TEST(Messages, ErrorReplyCarriesCodeFieldAndSeq) {
    const json j = to_json(ProtocolError{ErrorCode::bad_field, "nope", 12, "scene.viewport"});
    EXPECT_EQ(j["type"], "error");
    EXPECT_EQ(j["code"], "bad_field");
    EXPECT_EQ(j["seq"], 12);
    EXPECT_EQ(j["field"], "scene.viewport");
    auto back = error_from_json(j);
    ASSERT_TRUE(back);
    EXPECT_EQ(back->code, ErrorCode::bad_field);
    EXPECT_EQ(back->seq, 12u);
}

TEST(Messages, ServerRepliesRoundTripThroughTheClientDecoders) {
    Welcome w;
    w.server = "tensorcast-server/x";
    w.renderer = "llvmpipe";
    w.gl_version = "4.5";
    w.datasets = {{"phantom", "Phantom"}, {"b", "B"}};
    auto w2 = welcome_from_json(to_json(w));
    ASSERT_TRUE(w2) << w2.error();
    EXPECT_EQ(w2->renderer, "llvmpipe");
    ASSERT_EQ(w2->datasets.size(), 2u);
    EXPECT_EQ(w2->datasets[1].id, "b");
    Loaded l;
    l.id = "phantom";
    l.bounds_min = {-80, -96, -72};
    l.bounds_max = {80, 96, 72};
    l.dims = {80, 96, 72};
    l.spacing_mm = {2, 2, 2};
    l.default_camera.eye = {100, 200, 300};
    l.seq = 5;
    auto l2 = loaded_from_json(to_json(l));
    ASSERT_TRUE(l2) << l2.error();
    EXPECT_EQ(l2->dims, l.dims);
    EXPECT_EQ(l2->bounds_max, l.bounds_max);
    EXPECT_EQ(l2->default_camera.eye, l.default_camera.eye);
    EXPECT_EQ(l2->seq, 5u);
    EXPECT_FALSE(loaded_from_json(nlohmann::json{{"type", "loaded"}}));
    EXPECT_FALSE(welcome_from_json(nlohmann::json{{"type", "error"}}));
    // Wrong types from a broken server are errors, not exceptions.
    EXPECT_FALSE(welcome_from_json(nlohmann::json::parse(R"({"type":"welcome","server":3})")));
    auto bad_dims = nlohmann::json::parse(
        R"({"type":"loaded","bounds":{"min":[0,0,0],"max":[1,1,1]},"dims":["a",2,3]})");
    EXPECT_FALSE(loaded_from_json(bad_dims));
    EXPECT_FALSE(error_from_json(nlohmann::json::parse(R"({"type":"error","code":1})")));
}

TEST(Scene, DefaultsAreValidAndRoundTrip) {
    auto s = scene_from_json(default_scene_json());
    ASSERT_TRUE(s) << s.error().field << ": " << s.error().message;
    EXPECT_EQ(s->viewport.width, 512);
    EXPECT_FALSE(s->camera.has_value());
    EXPECT_EQ(scene_to_json(*s), default_scene_json());
}

struct BadPatch {
    const char* patch;
    const char* field;
};

void PrintTo(const BadPatch& p, std::ostream* os) {
    *os << p.patch;
}

class SceneRejects : public ::testing::TestWithParam<BadPatch> {};

TEST_P(SceneRejects, NamesTheField) {
    const json doc = default_scene_json();
    auto r = apply_scene_patch(doc, json::parse(GetParam().patch));
    ASSERT_FALSE(r) << GetParam().patch;
    EXPECT_EQ(r.error().field, GetParam().field) << r.error().message;
    EXPECT_FALSE(r.error().message.empty());
}

INSTANTIATE_TEST_SUITE_P(
    Patches, SceneRejects,
    ::testing::Values(
        BadPatch{R"({"viewport":{"width":0}})", "viewport.width"},
        BadPatch{R"({"viewport":{"width":4097}})", "viewport.width"},
        BadPatch{R"({"viewport":{"height":1.5}})", "viewport.height"},
        BadPatch{R"({"viewport":{"height":1e30}})", "viewport.height"},
        BadPatch{R"({"viewport":{"depth":3}})", "viewport.depth"},
        BadPatch{R"({"viewport":7})", "viewport"}, BadPatch{R"({"colour":"red"})", "colour"},
        BadPatch{R"({"camera":{"eye":[0,0,1]}})", "camera.target"},
        BadPatch{R"({"camera":{"eye":[0,0,1],"target":[0,0,0],"up":[0,0,1]}})", "camera.up"},
        BadPatch{R"({"camera":{"eye":[0,0,0],"target":[0,0,0],"up":[0,1,0]}})", "camera.target"},
        BadPatch{R"({"camera":{"eye":[0,"a",1],"target":[0,0,0],"up":[0,1,0]}})", "camera.eye[1]"},
        BadPatch{R"({"camera":{"eye":[0,0,1],"target":[0,0,0],"up":[0,1,0],"fov_deg":180}})",
                 "camera.fov_deg"},
        BadPatch{R"({"fa_ramp":{"low":0.8,"high":0.2}})", "fa_ramp.high"},
        BadPatch{R"({"fa_ramp":{"max_opacity":2}})", "fa_ramp.max_opacity"},
        BadPatch{R"({"samples_per_voxel":0})", "samples_per_voxel"},
        BadPatch{R"({"background":[0,0,0]})", "background"},
        BadPatch{R"({"background":[0,0,2,1]})", "background[2]"}));

TEST(Scene, PatchMergesAndNullRemovesTheCamera) {
    json doc = default_scene_json();
    auto a = apply_scene_patch(
        doc, json::parse(R"({"camera":{"eye":[0,0,300],"target":[0,0,0],"up":[0,1,0]}})"));
    ASSERT_TRUE(a);
    ASSERT_TRUE(a->scene.camera);
    EXPECT_FLOAT_EQ(a->scene.camera->eye.z, 300.0f);
    auto b = apply_scene_patch(a->doc, json::parse(R"({"camera":{"eye":[0,0,200]}})"));
    ASSERT_TRUE(b);
    EXPECT_FLOAT_EQ(b->scene.camera->eye.z, 200.0f);
    EXPECT_FLOAT_EQ(b->scene.camera->up.y, 1.0f);  // kept from the earlier state
    auto c = apply_scene_patch(b->doc, json::parse(R"({"camera":null})"));
    ASSERT_TRUE(c);
    EXPECT_FALSE(c->scene.camera);
}

TEST(Scene, RejectedPatchLeavesTheDocumentUnchanged) {
    const json doc = default_scene_json();
    const json before = doc;
    auto r = apply_scene_patch(doc, json::parse(R"({"viewport":{"width":-5}})"));
    EXPECT_FALSE(r);
    EXPECT_EQ(doc, before);
}

}  // namespace
}  // namespace tc::protocol
