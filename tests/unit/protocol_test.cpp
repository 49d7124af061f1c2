// Message codec and scene validation: every error names its code and field.
#include "tensorcast/protocol/messages.hpp"
#include "tensorcast/protocol/scene.hpp"
#include "tensorcast/protocol/server_messages.hpp"

#include <gtest/gtest.h>

#include <fstream>
#include <ostream>
#include <sstream>
#include <string>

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
    EXPECT_FALSE(std::get<Render>(*r).level);

    auto rl = parse_client_message(R"({"type":"render","level":"interactive"})");
    ASSERT_TRUE(rl && std::holds_alternative<Render>(*rl));
    EXPECT_EQ(std::get<Render>(*rl).level, Level::interactive);
    EXPECT_FALSE(std::get<Render>(*rl).encoding);

    auto st = parse_client_message(R"({"type":"stream","enabled":true,"lossless":true,"seq":3})");
    ASSERT_TRUE(st && std::holds_alternative<Stream>(*st));
    EXPECT_TRUE(std::get<Stream>(*st).enabled);
    EXPECT_TRUE(std::get<Stream>(*st).lossless);
    EXPECT_EQ(std::get<Stream>(*st).seq, 3u);

    auto a = parse_client_message(R"({"type":"ack","frame":17})");
    ASSERT_TRUE(a && std::holds_alternative<Ack>(*a));
    EXPECT_EQ(std::get<Ack>(*a).frame, 17u);

    auto acc = parse_client_message(R"({"type":"hello","protocol":1,"accept":["png","png"]})");
    ASSERT_TRUE(acc);
    EXPECT_EQ(std::get<Hello>(*acc).accept, std::vector<Encoding>{Encoding::png});
}

TEST(Messages, EncodeDecodeRoundTrip) {
    const std::vector<ClientMessage> messages{
        Hello{1, "cli", std::string("tok"), std::vector<Encoding>{Encoding::jpeg}},
        Load{"phantom", 2},
        Update{3, json{{"dti", {{"weight", 0.5}}}}},
        Render{7, std::nullopt, Encoding::jpeg, 55},
        Render{8, Level::interactive, std::nullopt, std::nullopt},
        Stream{4, true, true},
        Ack{12}};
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
    EXPECT_EQ(parse_error(R"({"type":"render","level":"best"})").field, "level");
    EXPECT_EQ(parse_error(R"({"type":"stream"})").field, "enabled");
    EXPECT_EQ(parse_error(R"({"type":"stream","enabled":1})").field, "enabled");
    EXPECT_EQ(parse_error(R"({"type":"stream","enabled":true,"lossless":"y"})").field, "lossless");
    EXPECT_EQ(parse_error(R"({"type":"ack"})").field, "frame");
    EXPECT_EQ(parse_error(R"({"type":"ack","frame":0})").field, "frame");
    EXPECT_EQ(parse_error(R"({"type":"ack","frame":-3})").field, "frame");
    EXPECT_EQ(parse_error(R"({"type":"ack","frame":1.5})").field, "frame");
    EXPECT_EQ(parse_error(R"({"type":"hello","protocol":1,"accept":[]})").field, "accept");
    EXPECT_EQ(parse_error(R"({"type":"hello","protocol":1,"accept":["gif"]})").field, "accept");
}

TEST(Messages, UnknownMembersAreErrorsNamingThem) {
    // A typo must not be silently ignored: every message type checks its members.
    const std::pair<const char*, const char*> cases[] = {
        {R"({"type":"hello","protocol":1,"tokn":"x"})", "tokn"},
        {R"({"type":"load","dataset":"a","progres":true})", "progres"},
        {R"({"type":"update","seq":2,"scene":{},"sceen":{}})", "sceen"},
        {R"({"type":"render","seq":3,"encodng":"png"})", "encodng"},
        {R"({"type":"stream","enabled":true,"losless":true})", "losless"},
        {R"({"type":"ack","frame":1,"frames":2})", "frames"},
    };
    for (const auto& [text, field] : cases) {
        const auto e = parse_error(text);
        EXPECT_EQ(e.code, ErrorCode::bad_field) << text;
        EXPECT_EQ(e.field, field) << text;
        EXPECT_NE(e.message.find(field), std::string::npos) << e.message;
    }
    EXPECT_EQ(parse_error(R"({"type":"render","seq":3,"x":1})").seq, 3u);
    // The empty name is named too (finding 5 of docs/fuzzing.md: the field was empty, so the
    // reply named nothing), as `""`, in the message and in the field; likewise in a scene patch.
    const auto empty = parse_error(R"({"type":"update","seq":2,"scene":{},"":{}})");
    EXPECT_EQ(empty.field, R"("")");
    EXPECT_NE(empty.message.find(R"(unknown field "" (known)"), std::string::npos) << empty.message;
    auto patched = apply_scene_patch(default_scene_json(), nlohmann::json::parse(R"({"":{}})"));
    ASSERT_FALSE(patched);
    EXPECT_EQ(patched.error().field, R"("")");
    auto nested =
        apply_scene_patch(default_scene_json(), nlohmann::json::parse(R"({"camera":{"":1}})"));
    ASSERT_FALSE(nested);
    EXPECT_EQ(nested.error().field, R"(camera."")");
}

TEST(Messages, FatalErrorsAndCloseCodes) {
    for (auto c :
         {ErrorCode::unauthorized, ErrorCode::timeout, ErrorCode::flood, ErrorCode::not_reading}) {
        EXPECT_TRUE(is_fatal(c)) << to_string(c);
        EXPECT_GE(close_code_for(c), 1000) << to_string(c);
    }
    EXPECT_EQ(close_code_for(ErrorCode::unauthorized), 4001);
    EXPECT_EQ(close_code_for(ErrorCode::timeout), 4008);
    EXPECT_EQ(close_code_for(ErrorCode::flood), 1008);
    for (auto c : {ErrorCode::bad_json, ErrorCode::bad_field, ErrorCode::rate_limited,
                   ErrorCode::busy, ErrorCode::shutting_down, ErrorCode::internal}) {
        EXPECT_FALSE(is_fatal(c)) << to_string(c);
    }
    EXPECT_EQ(to_json(ProtocolError{ErrorCode::unauthorized, "x", {}, {}})["fatal"], true);
    EXPECT_EQ(to_json(ProtocolError{ErrorCode::bad_field, "x", {}, {}})["fatal"], false);
    EXPECT_EQ(error_code_from_string("flood"), ErrorCode::flood);
    EXPECT_FALSE(error_code_from_string("nope"));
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

TEST(Messages, ErrorsEchoABoundedPartOfTheInput) {
    // A 60 KB unknown member used to come back whole, twice (in message and field).
    const std::string name(60000, 'x');
    const auto e = parse_error(R"({"type":"render","seq":3,")" + name + R"(":1})");
    EXPECT_EQ(e.code, ErrorCode::bad_field);
    const std::string reply = to_json(e).dump();
    EXPECT_LT(reply.size(), 1024u) << "the reply is " << reply.size() << " bytes";
    EXPECT_NE(reply.find("xxxx\u2026"), std::string::npos) << reply.substr(0, 300);
    // The same in a scene patch (scene validation names the path).
    auto r = parse_client_message(R"({"type":"update","seq":2,"scene":{"camera":{")" + name +
                                  R"(":1}}})");
    ASSERT_TRUE(r);
    json doc = default_scene_json();
    auto patched = apply_scene_patch(doc, std::get<Update>(*r).scene);
    ASSERT_FALSE(patched);
    EXPECT_LE(patched.error().field.size(), kMaxEchoedNameBytes + 16);

    // A cut never splits a UTF-8 sequence: the reply stays valid JSON text.
    std::string wide;
    for (int i = 0; i < 1000; ++i)
        wide += "\u00e9\u6f22";  // 2 and 3 bytes
    for (std::size_t max : {1u, 4u, 5u, 6u, 7u, 64u, 1023u}) {
        const std::string cut = truncate_utf8(wide, max);
        EXPECT_LE(cut.size(), std::max<std::size_t>(max, 3)) << max;
        EXPECT_NO_THROW((void)json(cut).dump()) << max;
        EXPECT_TRUE(cut.ends_with("\u2026")) << max;
    }
    EXPECT_EQ(truncate_utf8("short", 64), "short");
    const json big = to_json(ProtocolError{ErrorCode::internal, wide, std::nullopt, wide});
    EXPECT_LE(big["message"].get<std::string>().size(), kMaxErrorMessageBytes);
    EXPECT_LE(big["field"].get<std::string>().size(), kMaxErrorFieldBytes);
}

TEST(Messages, ANulByteOrAnOverlongClientNameIsRefused) {
    using namespace std::string_literals;
    EXPECT_EQ(parse_error("{\"type\":\"render\"}\0junk"s).code, ErrorCode::bad_json);
    EXPECT_TRUE(parse_client_message(R"({"type":"hello","protocol":1,"client":")" +
                                     std::string(kMaxClientNameBytes, 'c') + "\"}"));
    const auto e = parse_error(R"({"type":"hello","protocol":1,"client":")" +
                               std::string(kMaxClientNameBytes + 1, 'c') + "\"}");
    EXPECT_EQ(e.code, ErrorCode::bad_field);
    EXPECT_EQ(e.field, "client");
}

TEST(Messages, ClientDecodersRefuseNumbersOutsideTheirTypes) {
    // Found by fuzz_messages: get<int>() of 4.2e23 and a float of 1e300 are undefined behaviour.
    Loaded l;
    l.id = "x";
    l.bounds_max = {1, 1, 1};
    nlohmann::json j = to_json(l);
    j["dims"] = {4.2e23, 2, 3};
    EXPECT_FALSE(loaded_from_json(j));
    j["dims"] = {2, 2, 3};
    j["bounds"]["max"] = {1e300, 1, 1};
    EXPECT_FALSE(loaded_from_json(j));
    j["bounds"]["max"] = {1, 1, 1};
    j["mri"] = {{"dims", {1, -4.2e23, 1}}};
    EXPECT_FALSE(loaded_from_json(j));
    Welcome w;
    nlohmann::json wj = to_json(w);
    wj["capabilities"]["max_viewport"] = {4.2e23, 4.2e23};
    EXPECT_FALSE(welcome_from_json(wj));
}

TEST(Messages, EveryIntegerFieldOfTheClientDecodersIsCheckedForItsRange) {
    // Found by fuzz_messages' third long run (finding 7): the other integer fields used
    // json::value<T>, whose get<T>() of 6.6e48 (max_message_bytes, a size_t) is undefined
    // behaviour too. Each is now an integer in its type's range or a decoding error.
    const nlohmann::json welcome = to_json(Welcome{});
    ASSERT_TRUE(welcome_from_json(welcome));
    const std::pair<const char*, const char*> welcome_fields[] = {
        {"limits", "max_message_bytes"},        {"limits", "max_frames_in_flight"},
        {"limits", "max_renders_in_flight"},    {"ladder", "settle_ms"},
        {"ladder", "interactive_jpeg_quality"}, {"ladder", "full_jpeg_quality"},
    };
    for (const nlohmann::json& bad :
         {nlohmann::json(6.6e48), nlohmann::json(-1), nlohmann::json(2.5), nlohmann::json(1e300),
          nlohmann::json("7")}) {
        for (const auto& [group, field] : welcome_fields) {
            if (bad == -1 && std::string_view(field) != "max_message_bytes")
                continue;  // negative is in int's range: a value for the caller to judge
            nlohmann::json j = welcome;
            j["capabilities"][group][field] = bad;
            auto w = welcome_from_json(j);
            ASSERT_FALSE(w) << group << "." << field << " = " << bad.dump();
            if (!bad.is_string()) {
                EXPECT_NE(w.error().find(field), std::string::npos) << w.error();
            }
        }
        nlohmann::json j = welcome;
        j["protocol"] = bad;
        if (bad != -1) {
            EXPECT_FALSE(welcome_from_json(j)) << "protocol = " << bad.dump();
        }
    }
    // In range, written as a float with an integral value: accepted.
    nlohmann::json j = welcome;
    j["capabilities"]["limits"]["max_message_bytes"] = 65536.0;
    auto w = welcome_from_json(j);
    ASSERT_TRUE(w) << w.error();
    EXPECT_EQ(w->capabilities.max_message_bytes, 65536u);

    Loaded l;
    l.id = "x";
    l.bounds_max = {1, 1, 1};
    const nlohmann::json loaded = to_json(l);
    ASSERT_TRUE(loaded_from_json(loaded));
    for (const nlohmann::json& bad :
         {nlohmann::json(6.6e48), nlohmann::json(-1), nlohmann::json(0.5)}) {
        nlohmann::json lj = loaded;
        lj["non_finite_voxels"] = bad;
        EXPECT_FALSE(loaded_from_json(lj)) << "non_finite_voxels = " << bad.dump();
        lj = loaded;
        lj["memory"]["gpu_bytes"] = bad;
        EXPECT_FALSE(loaded_from_json(lj)) << "memory.gpu_bytes = " << bad.dump();
    }
    nlohmann::json lj = loaded;
    lj["memory"]["cpu_bytes"] = 18446744073709551615u;  // the largest uint64: in range
    auto ok = loaded_from_json(lj);
    ASSERT_TRUE(ok) << ok.error();
    EXPECT_EQ(ok->cpu_bytes, 18446744073709551615u);
    lj["memory"]["cpu_bytes"] = 18446744073709551616.0;  // 2^64: one past
    EXPECT_FALSE(loaded_from_json(lj));
}

TEST(Scene, AValueThatRoundsToZeroIsOutsideAnOpenRange) {
    // Found by fuzz_scene_patch: 1e-50 passed the (0, 1] check as a double, was kept as the float
    // 0, and the canonical document of the scene was then refused.
    auto patched =
        apply_scene_patch(default_scene_json(),
                          nlohmann::json::parse(R"({"dti":{"filters":[{"sharpness":1e-50}]}})"));
    ASSERT_FALSE(patched);
    EXPECT_EQ(patched.error().field, "dti.filters[0].sharpness");
    auto ok =
        apply_scene_patch(default_scene_json(),
                          nlohmann::json::parse(R"({"dti":{"filters":[{"sharpness":1e-30}]}})"));
    ASSERT_TRUE(ok);
    EXPECT_TRUE(scene_from_json(scene_to_json(ok->scene)));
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
        BadPatch{R"({"fa_ramp":{"low":0.2}})", "fa_ramp"},  // the walking skeleton's, gone
        BadPatch{R"({"samples_per_voxel":2})", "samples_per_voxel"},  // now under quality
        BadPatch{R"({"background":[0,0,0]})", "background"},
        BadPatch{R"({"background":[0,0,2,1]})", "background[2]"}));

INSTANTIATE_TEST_SUITE_P(
    Limits, SceneRejects,
    ::testing::Values(
        // DTI layer
        BadPatch{R"({"dti":7})", "dti"}, BadPatch{R"({"dti":{"enabled":"yes"}})", "dti.enabled"},
        BadPatch{R"({"dti":{"measure":"adc"}})", "dti.measure"},
        BadPatch{R"({"dti":{"weight":1.5}})", "dti.weight"},
        BadPatch{R"({"dti":{"context":-0.1}})", "dti.context"},
        BadPatch{R"({"dti":{"fa_clip":2}})", "dti.fa_clip"},
        BadPatch{R"({"dti":{"colour":1}})", "dti.colour"},
        BadPatch{R"({"dti":{"transfer":{"gamma":1}}})", "dti.transfer.gamma"},
        BadPatch{R"({"dti":{"transfer":{"opacity":[]}}})", "dti.transfer.opacity"},
        BadPatch{R"({"dti":{"transfer":{"opacity":[[0.5,0],[0.5,1]]}}})",
                 "dti.transfer.opacity[1][0]"},
        BadPatch{R"({"dti":{"transfer":{"opacity":[[0.5,0],[0.4,1]]}}})",
                 "dti.transfer.opacity[1][0]"},
        BadPatch{R"({"dti":{"transfer":{"opacity":[[0,1.5]]}}})", "dti.transfer.opacity[0][1]"},
        BadPatch{R"({"dti":{"transfer":{"opacity":[[0,-0.5]]}}})", "dti.transfer.opacity[0][1]"},
        BadPatch{R"({"dti":{"transfer":{"opacity":[[2000,0]]}}})", "dti.transfer.opacity[0][0]"},
        BadPatch{R"({"dti":{"transfer":{"opacity":[[0,0,0]]}}})", "dti.transfer.opacity[0]"},
        BadPatch{R"({"dti":{"transfer":{"opacity":[["a",0]]}}})", "dti.transfer.opacity[0][0]"},
        BadPatch{R"({"dti":{"transfer":{"brightness":[[0,2.5]]}}})",
                 "dti.transfer.brightness[0][1]"},
        BadPatch{R"({"dti":{"filters":{}}})", "dti.filters"},
        BadPatch{R"({"dti":{"filters":[{},{},{},{},{},{},{},{},{}]}})", "dti.filters"},
        BadPatch{R"({"dti":{"filters":[{},{},{"cutoff_deg":0}]}})", "dti.filters[2].cutoff_deg"},
        BadPatch{R"({"dti":{"filters":[{"cutoff_deg":90.5}]}})", "dti.filters[0].cutoff_deg"},
        BadPatch{R"({"dti":{"filters":[{"sharpness":0}]}})", "dti.filters[0].sharpness"},
        BadPatch{R"({"dti":{"filters":[{"sharpness":1.01}]}})", "dti.filters[0].sharpness"},
        BadPatch{R"({"dti":{"filters":[{"direction":[0,0,0]}]}})", "dti.filters[0].direction"},
        BadPatch{R"({"dti":{"filters":[{"direction":[1,0]}]}})", "dti.filters[0].direction"},
        BadPatch{R"({"dti":{"filters":[{"kind":"quintic"}]}})", "dti.filters[0].kind"},
        BadPatch{R"({"dti":{"filters":[{"hide":1}]}})", "dti.filters[0].hide"},
        BadPatch{R"({"dti":{"filters":[{},{"mirror":true}]}})", "dti.filters[1].mirror"},
        // MRI layer
        BadPatch{R"({"mri":{"kind":"t2"}})", "mri.kind"},
        BadPatch{R"({"mri":{"weight":-1}})", "mri.weight"},
        BadPatch{R"({"mri":{"transfer":{"opacity":[[0,2]]}}})", "mri.transfer.opacity[0][1]"},
        BadPatch{R"({"mri":{"enabled":true,"kind":"value_fa"}})", "mri.transfer2d"},
        BadPatch{R"({"mri":{"enabled":true,"kind":"value_gradient"}})", "mri.transfer2d"},
        BadPatch{R"({"mri":{"transfer2d":{"x":[0],"y":[0,1],"opacity":[[0],[1]]}}})",
                 "mri.transfer2d.x"},
        BadPatch{R"({"mri":{"transfer2d":{"x":[0,0],"y":[0,1],"opacity":[[0,0],[1,1]]}}})",
                 "mri.transfer2d.x[1]"},
        BadPatch{R"({"mri":{"transfer2d":{"x":[0,1],"y":[1,0],"opacity":[[0,0],[1,1]]}}})",
                 "mri.transfer2d.y[1]"},
        BadPatch{R"({"mri":{"transfer2d":{"x":[0,1],"opacity":[[0,0],[1,1]]}}})",
                 "mri.transfer2d.y"},
        BadPatch{R"({"mri":{"transfer2d":{"x":[0,1],"y":[0,1],"opacity":[[0,0]]}}})",
                 "mri.transfer2d.opacity"},
        BadPatch{R"({"mri":{"transfer2d":{"x":[0,1],"y":[0,1],"opacity":[[0,0],[1]]}}})",
                 "mri.transfer2d.opacity[1]"},
        BadPatch{R"({"mri":{"transfer2d":{"x":[0,1],"y":[0,1],"opacity":[[0,1.5],[1,1]]}}})",
                 "mri.transfer2d.opacity[0][1]"},
        BadPatch{R"({"mri":{"transfer2d":{"x":[0,1],"y":[0,1],"opacity":[[0,0],[1,1]],"z":1}}})",
                 "mri.transfer2d.z"},
        BadPatch{R"({"mri":{"shading":{"ambient":2.5}}})", "mri.shading.ambient"},
        BadPatch{R"({"mri":{"shading":{"diffuse":-0.1}}})", "mri.shading.diffuse"},
        BadPatch{R"({"mri":{"shading":{"specular":3}}})", "mri.shading.specular"},
        BadPatch{R"({"mri":{"shading":{"shininess":0.5}}})", "mri.shading.shininess"},
        BadPatch{R"({"mri":{"shading":{"shininess":300}}})", "mri.shading.shininess"},
        BadPatch{R"({"mri":{"shading":{"light_dir":[0,0,0]}}})", "mri.shading.light_dir"},
        BadPatch{R"({"mri":{"shading":{"headlight":"on"}}})", "mri.shading.headlight"},
        // Compositing and lens
        BadPatch{R"({"compositing":"additive"})", "compositing"},
        BadPatch{R"({"importance_strength":1.5})", "importance_strength"},
        BadPatch{R"({"lens":{"centre":[0.5]}})", "lens.centre"},
        BadPatch{R"({"lens":{"centre":[2.5,0.5]}})", "lens.centre[0]"},
        BadPatch{R"({"lens":{"centre":[0.5,-1.5]}})", "lens.centre[1]"},
        BadPatch{R"({"lens":{"radius":0}})", "lens.radius"},
        BadPatch{R"({"lens":{"radius":4.5}})", "lens.radius"},
        BadPatch{R"({"lens":{"edge":-0.01}})", "lens.edge"},
        BadPatch{R"({"lens":{"edge":0.3}})", "lens.edge"},     // beyond the default radius 0.2
        BadPatch{R"({"lens":{"radius":0.01}})", "lens.edge"},  // now below the default edge
        BadPatch{R"({"lens":{"model":"xray"}})", "lens.model"},
        BadPatch{R"({"lens":{"dti_weight":2}})", "lens.dti_weight"},
        BadPatch{R"({"lens":{"mri_weight":-1}})", "lens.mri_weight"},
        BadPatch{R"({"lens":{"contour_exponent":0.2}})", "lens.contour_exponent"},
        BadPatch{R"({"lens":{"contour_exponent":17}})", "lens.contour_exponent"},
        BadPatch{R"({"lens":{"dti_transfer":{}}})", "lens.dti_transfer.opacity"},
        BadPatch{R"({"lens":{"mri_transfer":{"opacity":[[0,0],[0,1]]}}})",
                 "lens.mri_transfer.opacity[1][0]"},
        BadPatch{R"({"lens":{"mri_transfer2d":{"x":[0,1]}}})", "lens.mri_transfer2d.y"},
        // Clip planes
        BadPatch{R"({"clip_planes":[{},{},{},{},{},{},{}]})", "clip_planes"},
        BadPatch{R"({"clip_planes":[{"normal":[0,0,0]}]})", "clip_planes[0].normal"},
        BadPatch{R"({"clip_planes":[{},{"offset_mm":2e4}]})", "clip_planes[1].offset_mm"},
        BadPatch{R"({"clip_planes":[{"d":1}]})", "clip_planes[0].d"},
        BadPatch{R"({"clip_planes":[3]})", "clip_planes[0]"},
        // Quality
        BadPatch{R"({"quality":{"preset":"ultra"}})", "quality.preset"},
        BadPatch{R"({"quality":{"samples_per_voxel":0.2}})", "quality.samples_per_voxel"},
        BadPatch{R"({"quality":{"samples_per_voxel":17}})", "quality.samples_per_voxel"},
        BadPatch{R"({"quality":{"resolution_scale":0.1}})", "quality.resolution_scale"},
        BadPatch{R"({"quality":{"resolution_scale":1.5}})", "quality.resolution_scale"},
        BadPatch{R"({"quality":{"solver":"jacobi"}})", "quality.solver"},
        BadPatch{R"({"quality":{"precision":"fp64"}})", "quality.precision"},
        BadPatch{R"({"quality":{"termination":0.4}})", "quality.termination"},
        BadPatch{R"({"quality":{"termination":1.01}})", "quality.termination"},
        BadPatch{R"({"quality":{"jitter":"no"}})", "quality.jitter"},
        BadPatch{R"({"quality":{"empty_space_skipping":0}})", "quality.empty_space_skipping"},
        BadPatch{R"({"quality":{"speed":1}})", "quality.speed"}));

std::string field_of(const json& patch) {
    auto r = apply_scene_patch(default_scene_json(), patch);
    return r ? std::string("(accepted)") : r.error().field;
}

TEST(Scene, CountLimitsAreInclusive) {
    json curve = json::array();
    for (std::size_t i = 0; i < kMaxTfPoints; ++i)
        curve.push_back({static_cast<double>(i) / kMaxTfPoints, 0.5});
    EXPECT_EQ(field_of({{"dti", {{"transfer", {{"opacity", curve}}}}}}), "(accepted)");
    curve.push_back({2.0, 0.5});
    EXPECT_EQ(field_of({{"dti", {{"transfer", {{"opacity", curve}}}}}}), "dti.transfer.opacity");

    json axis = json::array(), row = json::array(), rows = json::array();
    for (std::size_t i = 0; i < kMaxTf2dPoints; ++i) {
        axis.push_back(static_cast<double>(i));
        row.push_back(0.25);
    }
    for (std::size_t i = 0; i < kMaxTf2dPoints; ++i)
        rows.push_back(row);
    json tf2d{{"x", axis}, {"y", axis}, {"opacity", rows}};
    EXPECT_EQ(field_of({{"mri", {{"transfer2d", tf2d}}}}), "(accepted)");
    tf2d["x"].push_back(1000.0);
    EXPECT_EQ(field_of({{"mri", {{"transfer2d", tf2d}}}}), "mri.transfer2d.x");

    EXPECT_EQ(field_of({{"dti", {{"filters", json::array()}}}}), "(accepted)");
    json filters = json::array();
    for (std::size_t i = 0; i < kMaxFilters; ++i)
        filters.push_back(json::object());
    EXPECT_EQ(field_of({{"dti", {{"filters", filters}}}}), "(accepted)");
    filters.push_back(json::object());
    EXPECT_EQ(field_of({{"dti", {{"filters", filters}}}}), "dti.filters");

    json planes = json::array();
    for (std::size_t i = 0; i < kMaxClipPlanes; ++i)
        planes.push_back(json::object());
    EXPECT_EQ(field_of({{"clip_planes", planes}}), "(accepted)");
    planes.push_back(json::object());
    EXPECT_EQ(field_of({{"clip_planes", planes}}), "clip_planes");
}

TEST(Scene, BoundsAreInclusiveWhereDocumented) {
    for (const char* ok : {
             R"({"dti":{"filters":[{"cutoff_deg":90,"sharpness":1}]}})",
             R"({"dti":{"filters":[{"cutoff_deg":0.01,"sharpness":0.01}]}})",
             R"({"dti":{"transfer":{"opacity":[[-1000,0],[1000,1]],"brightness":[[0,2]]}}})",
             R"({"dti":{"measure":"md","transfer":{"opacity":[[0.0005,0],[0.002,0.4]]}}})",
             R"({"lens":{"radius":4,"edge":4,"centre":[-1,2],"contour_exponent":16}})",
             R"({"lens":{"radius":0.1,"edge":0}})",
             R"({"mri":{"shading":{"ambient":0,"diffuse":2,"specular":2,"shininess":256}}})",
             R"({"clip_planes":[{"offset_mm":-1e4},{"offset_mm":1e4}]})",
             R"({"quality":{"samples_per_voxel":0.25,"resolution_scale":0.125,"termination":0.5}})",
             R"({"quality":{"samples_per_voxel":16,"resolution_scale":1,"termination":1}})",
             R"({"mri":{"enabled":false,"kind":"value_fa"}})",  // not needed while disabled
         }) {
        EXPECT_EQ(field_of(json::parse(ok)), "(accepted)") << ok;
    }
}

TEST(Scene, TwoDimensionalMriKindsNeedATransfer2d) {
    auto r = apply_scene_patch(default_scene_json(),
                               json::parse(R"({"mri":{"enabled":true,"kind":"value_fa"}})"));
    ASSERT_FALSE(r);
    EXPECT_EQ(r.error().field, "mri.transfer2d");
    EXPECT_EQ(r.error().field + " " + r.error().message,
              "mri.transfer2d is required for kind value_fa (an object with x, y and opacity)");
    auto g = apply_scene_patch(
        default_scene_json(),
        json::parse(R"({"mri":{"enabled":true,"kind":"value_gradient","transfer2d":
            {"x":[0.2,0.8],"y":[0,0.05],"opacity":[[0,0],[0,0.3]]}}})"));
    ASSERT_TRUE(g) << g.error().field << ": " << g.error().message;
    EXPECT_EQ(g->scene.mri.kind, MriTransferKind::value_gradient);
    EXPECT_EQ(g->scene.mri.transfer2d.opacity, (std::vector<float>{0, 0, 0, 0.3f}));
    // Removing the 2-D function by null while the kind needs it is an error again.
    auto n = apply_scene_patch(g->doc, json::parse(R"({"mri":{"transfer2d":null}})"));
    ASSERT_FALSE(n);
    EXPECT_EQ(n.error().message.find("value_gradient") != std::string::npos, true);
}

TEST(Scene, EveryFieldRoundTrips) {
    const json doc = json::parse(R"({
        "viewport": {"width": 640, "height": 480},
        "camera": {"eye": [0, -300, 20], "target": [0, 0, 10], "up": [0, 0, 1], "fov_deg": 30},
        "background": [0.1, 0.2, 0.3, 0.5],
        "dti": {"enabled": false, "measure": "cl",
                "transfer": {"opacity": [[0.1, 0], [0.4, 0.3], [0.9, 0.6]],
                             "brightness": [[0, 0.5], [1, 1.5]]},
                "weight": 0.8,
                "filters": [{"direction": [0, 0, 2], "cutoff_deg": 25, "sharpness": 0.25,
                             "kind": "degree9", "hide": false, "mirrored": true},
                            {"direction": [1, 0, 0], "cutoff_deg": 40, "sharpness": 1,
                             "kind": "cubic", "hide": true, "mirrored": false}],
                "context": 0.1, "fa_clip": 0.15},
        "mri": {"enabled": true, "kind": "value_fa",
                "transfer": {"opacity": [[0.2, 0], [0.9, 0.1]]},
                "transfer2d": {"x": [0, 0.5, 1], "y": [0, 1],
                               "opacity": [[0, 0.1, 0.2], [0.3, 0.4, 0.5]]},
                "weight": 0.7,
                "shading": {"enabled": true, "headlight": false, "light_dir": [0, 3, 4],
                            "ambient": 0.2, "diffuse": 0.9, "specular": 0.5, "shininess": 40}},
        "compositing": "importance", "importance_strength": 0.6,
        "lens": {"enabled": true, "centre": [0.3, 0.7], "radius": 0.25, "edge": 0.05,
                 "model": "contour", "dti_weight": 0.4, "mri_weight": 0.9,
                 "dti_transfer": {"opacity": [[0.3, 0], [0.6, 0.8]]},
                 "mri_transfer": {"opacity": [[0.1, 0.2]], "brightness": [[0, 1]]},
                 "mri_transfer2d": {"x": [0, 1], "y": [0, 1], "opacity": [[0, 1], [1, 0]]},
                 "contour_exponent": 3},
        "clip_planes": [{"normal": [0, 1, 0], "offset_mm": -10}, {"normal": [-1, 0, 0]}],
        "quality": {"preset": "refined", "samples_per_voxel": 3, "solver": "hasan",
                    "jitter": false}
    })");
    auto s = scene_from_json(doc);
    ASSERT_TRUE(s) << s.error().field << ": " << s.error().message;
    EXPECT_EQ(s->viewport.width, 640);
    EXPECT_FALSE(s->dti.enabled);
    EXPECT_EQ(s->dti.measure, Measure::cl);
    ASSERT_EQ(s->dti.filters.size(), 2u);
    EXPECT_EQ(s->dti.filters[0].direction, glm::vec3(0, 0, 1));  // normalised
    EXPECT_EQ(s->dti.filters[0].kind, SmoothStepKind::degree9);
    EXPECT_TRUE(s->dti.filters[1].hide);
    EXPECT_FLOAT_EQ(s->mri.shading.light_dir.y, 0.6f);
    EXPECT_FLOAT_EQ(s->mri.shading.light_dir.z, 0.8f);
    EXPECT_EQ(s->compositing, Compositing::importance);
    EXPECT_EQ(s->lens.model, LensModel::contour);
    ASSERT_TRUE(s->lens.mri_transfer && s->lens.mri_transfer->brightness);
    EXPECT_FALSE(s->lens.dti_transfer->brightness);
    EXPECT_EQ(s->clip_planes[1].normal, glm::vec3(-1, 0, 0));
    EXPECT_FLOAT_EQ(s->clip_planes[1].offset_mm, 0.0f);
    EXPECT_EQ(s->quality.preset, Preset::refined);
    EXPECT_FLOAT_EQ(s->quality.samples_per_voxel, 3.0f);  // explicit
    EXPECT_EQ(s->quality.precision, Precision::fp32);     // from the preset
    EXPECT_FLOAT_EQ(s->quality.termination, 0.995f);      // from the preset
    EXPECT_EQ(s->quality.solver, Solver::hasan);
    EXPECT_FALSE(s->quality.jitter);

    const json out = scene_to_json(*s);
    auto back = scene_from_json(out);
    ASSERT_TRUE(back) << back.error().field << ": " << back.error().message;
    EXPECT_EQ(scene_to_json(*back), out);
    EXPECT_EQ(back->dti, s->dti);
    EXPECT_EQ(back->mri, s->mri);
    EXPECT_EQ(back->lens, s->lens);
    EXPECT_EQ(back->clip_planes, s->clip_planes);
    EXPECT_EQ(back->quality, s->quality);
    // Numbers are written in their short form, and only the overriding quality knobs.
    EXPECT_EQ(out["background"], json::parse("[0.1, 0.2, 0.3, 0.5]"));
    EXPECT_EQ(out["dti"]["filters"][0]["direction"], json::parse("[0, 0, 1]"));
    EXPECT_EQ(out["quality"], json::parse(R"({"preset":"refined","samples_per_voxel":3,
                                              "solver":"hasan","jitter":false})"));
}

TEST(Scene, NullRemovesOptionalTransferFunctions) {
    auto a = apply_scene_patch(default_scene_json(), json::parse(R"({
        "dti": {"transfer": {"brightness": [[0, 1], [1, 2]]}},
        "lens": {"dti_transfer": {"opacity": [[0, 1]]}}})"));
    ASSERT_TRUE(a) << a.error().field << ": " << a.error().message;
    EXPECT_TRUE(a->scene.dti.transfer.brightness);
    EXPECT_EQ(a->scene.dti.transfer.opacity, DtiLayer{}.transfer.opacity);  // kept
    EXPECT_TRUE(a->scene.lens.dti_transfer);
    auto b = apply_scene_patch(
        a->doc,
        json::parse(R"({"dti":{"transfer":{"brightness":null}},"lens":{"dti_transfer":null}})"));
    ASSERT_TRUE(b);
    EXPECT_FALSE(b->scene.dti.transfer.brightness);
    EXPECT_FALSE(b->scene.lens.dti_transfer);
    EXPECT_EQ(scene_to_json(b->scene), default_scene_json());
}

TEST(Scene, DefaultDocumentNamesOnlyThePreset) {
    const json doc = default_scene_json();
    EXPECT_EQ(doc["quality"], json::parse(R"({"preset":"balanced"})"));
    EXPECT_FALSE(doc.contains("camera"));
    EXPECT_FALSE(doc["mri"].contains("transfer2d"));
    EXPECT_EQ(doc["dti"]["transfer"]["opacity"], json::parse("[[0.25, 0], [0.7, 0.5]]"));
    auto s = scene_from_json(doc);
    ASSERT_TRUE(s);
    EXPECT_EQ(s->quality, Quality{});
    EXPECT_EQ(s->dti, DtiLayer{});
    EXPECT_EQ(s->mri, MriLayer{});
    EXPECT_EQ(s->lens, Lens{});
    // The empty document is the default scene too.
    auto e = scene_from_json(json::object());
    ASSERT_TRUE(e);
    EXPECT_EQ(scene_to_json(*e), doc);
}

TEST(Scene, PresetsHaveTheirKnobs) {
    EXPECT_EQ(Quality{}, preset_quality(Preset::balanced));
    const Quality i = preset_quality(Preset::interactive);
    EXPECT_EQ(i.preset, Preset::interactive);
    EXPECT_EQ(i.samples_per_voxel, 1.0f);
    EXPECT_EQ(i.resolution_scale, 0.5f);
    EXPECT_EQ(i.precision, Precision::fp16);
    EXPECT_EQ(i.termination, 0.95f);
    EXPECT_TRUE(i.jitter);
    const Quality b = preset_quality(Preset::balanced);
    EXPECT_EQ(b.samples_per_voxel, 2.0f);
    EXPECT_EQ(b.resolution_scale, 1.0f);
    EXPECT_EQ(b.precision, Precision::fp16);
    EXPECT_EQ(b.termination, 0.99f);
    const Quality r = preset_quality(Preset::refined);
    EXPECT_EQ(r.samples_per_voxel, 4.0f);
    EXPECT_EQ(r.precision, Precision::fp32);
    EXPECT_EQ(r.termination, 0.995f);
    EXPECT_TRUE(r.jitter);
    const Quality f = preset_quality(Preset::reference);
    EXPECT_EQ(f.samples_per_voxel, 8.0f);
    EXPECT_EQ(f.resolution_scale, 1.0f);
    EXPECT_EQ(f.precision, Precision::fp32);
    EXPECT_EQ(f.termination, 0.999f);
    EXPECT_FALSE(f.jitter);
    for (Preset p : {Preset::interactive, Preset::balanced, Preset::refined, Preset::reference}) {
        const Quality q = preset_quality(p);
        EXPECT_EQ(q.solver, Solver::robust);
        EXPECT_TRUE(q.empty_space_skipping);
        EXPECT_EQ(parse_preset(to_string(p)), p);
        // In JSON the preset alone gives exactly its knobs.
        auto s = scene_from_json({{"quality", {{"preset", to_string(p)}}}});
        ASSERT_TRUE(s);
        EXPECT_EQ(s->quality, q);
    }
    EXPECT_FALSE(parse_preset("Balanced"));
    EXPECT_EQ(to_string(Solver::hasan), "hasan");
    EXPECT_EQ(to_string(Precision::fp16), "fp16");
    for (Measure m : {Measure::fa, Measure::ra, Measure::cl, Measure::cp, Measure::cs, Measure::md})
        EXPECT_EQ(parse_measure(to_string(m)), m);
    EXPECT_EQ(to_string(Measure::md), "md");
    EXPECT_FALSE(parse_measure("adc"));
}

TEST(Scene, PresetChangeByPatchTakesEffect) {
    // The stored document names only the preset, so a later preset patch moves every knob.
    auto a = apply_scene_patch(default_scene_json(),
                               json::parse(R"({"quality":{"preset":"interactive"}})"));
    ASSERT_TRUE(a);
    EXPECT_EQ(a->scene.quality, preset_quality(Preset::interactive));
    auto b = apply_scene_patch(a->doc, json::parse(R"({"quality":{"preset":"refined"}})"));
    ASSERT_TRUE(b);
    EXPECT_EQ(b->scene.quality, preset_quality(Preset::refined));
    // Also when the document was written back by scene_to_json.
    auto c = apply_scene_patch(scene_to_json(b->scene),
                               json::parse(R"({"quality":{"preset":"reference"}})"));
    ASSERT_TRUE(c);
    EXPECT_EQ(c->scene.quality, preset_quality(Preset::reference));
}

TEST(Scene, ExplicitKnobSurvivesPatchesOfOtherFields) {
    auto a = apply_scene_patch(default_scene_json(),
                               json::parse(R"({"quality":{"samples_per_voxel":5}})"));
    ASSERT_TRUE(a);
    EXPECT_FLOAT_EQ(a->scene.quality.samples_per_voxel, 5.0f);
    auto b = apply_scene_patch(a->doc, json::parse(R"({"viewport":{"width":100}})"));
    ASSERT_TRUE(b);
    EXPECT_FLOAT_EQ(b->scene.quality.samples_per_voxel, 5.0f);
    // A preset change keeps the override and takes the preset's other knobs...
    auto c = apply_scene_patch(b->doc, json::parse(R"({"quality":{"preset":"reference"}})"));
    ASSERT_TRUE(c);
    EXPECT_FLOAT_EQ(c->scene.quality.samples_per_voxel, 5.0f);
    EXPECT_FLOAT_EQ(c->scene.quality.termination, 0.999f);
    EXPECT_FALSE(c->scene.quality.jitter);
    // ...and the override goes with null.
    auto d = apply_scene_patch(c->doc, json::parse(R"({"quality":{"samples_per_voxel":null}})"));
    ASSERT_TRUE(d);
    EXPECT_EQ(d->scene.quality, preset_quality(Preset::reference));
    // A knob equal to its preset's is not written back as an override.
    Quality q = preset_quality(Preset::refined);
    q.jitter = false;
    Scene s;
    s.quality = q;
    EXPECT_EQ(scene_to_json(s)["quality"], json::parse(R"({"preset":"refined","jitter":false})"));
}

// The example scenes of PROTOCOL.md.
constexpr const char* kRemoveLeftRight = R"({
  "dti": {"filters": [{"direction": [1, 0, 0], "cutoff_deg": 30, "sharpness": 0.5, "hide": true}],
          "context": 0}
})";

constexpr const char* kPyramidalTract = R"({
  "dti": {"filters": [{"direction": [0, 0, 1], "cutoff_deg": 25, "sharpness": 0.4,
                       "kind": "degree9", "mirrored": true}],
          "context": 0.1, "fa_clip": 0.2},
  "mri": {"enabled": true, "transfer": {"opacity": [[0.3, 0], [0.8, 0.05]]},
          "shading": {"enabled": true}},
  "compositing": "importance", "importance_strength": 0.8
})";

TEST(Scene, ExampleRemoveTheLeftRightDirection) {
    auto r = apply_scene_patch(default_scene_json(), json::parse(kRemoveLeftRight));
    ASSERT_TRUE(r) << r.error().field << ": " << r.error().message;
    ASSERT_EQ(r->scene.dti.filters.size(), 1u);
    const DirectionFilter& f = r->scene.dti.filters[0];
    EXPECT_TRUE(f.hide);
    EXPECT_FALSE(f.mirrored);
    EXPECT_EQ(f.direction, glm::vec3(1, 0, 0));
    EXPECT_FLOAT_EQ(f.cutoff_deg, 30.0f);
    EXPECT_EQ(f.kind, SmoothStepKind::cubic);
    EXPECT_EQ(r->scene.dti.context, 0.0f);
}

TEST(Scene, ExampleHighlightThePyramidalTract) {
    auto r = apply_scene_patch(default_scene_json(), json::parse(kPyramidalTract));
    ASSERT_TRUE(r) << r.error().field << ": " << r.error().message;
    ASSERT_EQ(r->scene.dti.filters.size(), 1u);
    EXPECT_FALSE(r->scene.dti.filters[0].hide);
    EXPECT_TRUE(r->scene.dti.filters[0].mirrored);
    EXPECT_EQ(r->scene.dti.filters[0].direction, glm::vec3(0, 0, 1));
    EXPECT_FLOAT_EQ(r->scene.dti.context, 0.1f);
    EXPECT_FLOAT_EQ(r->scene.dti.fa_clip, 0.2f);
    EXPECT_TRUE(r->scene.mri.enabled);
    EXPECT_EQ(r->scene.mri.kind, MriTransferKind::value);
    EXPECT_TRUE(r->scene.mri.shading.enabled);
    EXPECT_EQ(r->scene.compositing, Compositing::importance);
    EXPECT_FLOAT_EQ(r->scene.importance_strength, 0.8f);
}

// Every JSON example in PROTOCOL.md's scene section is a valid patch of the default scene
// (and the two examples above are among them, verbatim).
TEST(Scene, ProtocolDocumentExamplesAreValid) {
    std::ifstream in(TENSORCAST_SOURCE_DIR "/protocol/PROTOCOL.md");
    ASSERT_TRUE(in);
    std::stringstream text;
    text << in.rdbuf();
    const std::string doc = text.str();
    const auto begin = doc.find("\n## The scene document");
    ASSERT_NE(begin, std::string::npos);
    const auto end = doc.find("\n## ", begin + 1);
    const std::string section = doc.substr(begin, end - begin);
    int examples = 0;
    for (auto at = section.find("```json\n"); at != std::string::npos;
         at = section.find("```json\n", at)) {
        const auto body = at + 8;
        const auto close = section.find("```", body);
        ASSERT_NE(close, std::string::npos);
        const std::string block = section.substr(body, close - body);
        auto j = json::parse(block, nullptr, false);
        ASSERT_FALSE(j.is_discarded()) << block;
        auto r = apply_scene_patch(default_scene_json(), j);
        EXPECT_TRUE(r) << block << "\n" << (r ? "" : r.error().field + ": " + r.error().message);
        ++examples;
        at = close + 3;
    }
    EXPECT_GE(examples, 3);
    EXPECT_NE(section.find(kRemoveLeftRight), std::string::npos);
    EXPECT_NE(section.find(kPyramidalTract), std::string::npos);
}

TEST(SceneTransfer, CurveEvalIsPiecewiseLinearAndConstantBeyondTheEnds) {
    EXPECT_EQ(Curve{}.eval(0.5), 0.0);
    const Curve one{{{0.4f, 0.3f}}};
    EXPECT_DOUBLE_EQ(one.eval(-5.0), 0.3f);
    EXPECT_DOUBLE_EQ(one.eval(0.4), 0.3f);
    EXPECT_DOUBLE_EQ(one.eval(7.0), 0.3f);
    const Curve c{{{0.0f, 0.0f}, {0.5f, 1.0f}, {1.0f, 0.5f}}};
    EXPECT_DOUBLE_EQ(c.eval(-1.0), 0.0);   // before the first point
    EXPECT_DOUBLE_EQ(c.eval(0.0), 0.0);    // at a point
    EXPECT_DOUBLE_EQ(c.eval(0.25), 0.5);   // between
    EXPECT_DOUBLE_EQ(c.eval(0.5), 1.0);    // at an inner point
    EXPECT_DOUBLE_EQ(c.eval(0.75), 0.75);  // on the falling segment
    EXPECT_DOUBLE_EQ(c.eval(1.0), 0.5);    // at the last point
    EXPECT_DOUBLE_EQ(c.eval(3.0), 0.5);    // beyond it
    // The default DTI ramp.
    const Curve& ramp = DtiLayer{}.transfer.opacity;
    EXPECT_DOUBLE_EQ(ramp.eval(0.1), 0.0);
    EXPECT_NEAR(ramp.eval(0.475), 0.25, 1e-6);
    EXPECT_DOUBLE_EQ(ramp.eval(0.9), 0.5);
}

TEST(SceneTransfer, Tf2dEvalIsBilinearAndClampedAtTheEdges) {
    EXPECT_EQ(Tf2d{}.eval(0.5, 0.5), 0.0);
    Tf2d tf;
    tf.x = {0.0f, 1.0f, 3.0f};
    tf.y = {0.0f, 2.0f};
    tf.opacity = {0.0f, 0.2f, 0.6f,            // y = 0
                  0.4f, 0.6f, 1.0f};           // y = 2
    EXPECT_DOUBLE_EQ(tf.eval(0.0, 0.0), 0.0);  // at grid points
    EXPECT_NEAR(tf.eval(1.0, 0.0), 0.2, 1e-7);
    EXPECT_NEAR(tf.eval(3.0, 2.0), 1.0, 1e-7);
    EXPECT_NEAR(tf.eval(0.5, 0.0), 0.1, 1e-7);  // along x
    EXPECT_NEAR(tf.eval(2.0, 0.0), 0.4, 1e-7);  // the second cell
    EXPECT_NEAR(tf.eval(0.0, 1.0), 0.2, 1e-7);  // along y
    // Bilinear in the cell [1, 3] x [0, 2]: corners 0.2, 0.6 / 0.6, 1.0.
    EXPECT_NEAR(tf.eval(2.0, 1.0), 0.6, 1e-7);
    EXPECT_NEAR(tf.eval(1.5, 0.5), 0.2 + 0.25 * 0.4 + 0.25 * 0.4, 1e-7);
    // Constant beyond the edges: clamped per axis.
    EXPECT_NEAR(tf.eval(-4.0, -4.0), 0.0, 1e-7);
    EXPECT_NEAR(tf.eval(10.0, -1.0), 0.6, 1e-7);
    EXPECT_NEAR(tf.eval(10.0, 10.0), 1.0, 1e-7);
    EXPECT_NEAR(tf.eval(-1.0, 10.0), 0.4, 1e-7);
    EXPECT_NEAR(tf.eval(0.5, 5.0), 0.5, 1e-7);
    EXPECT_NEAR(tf.eval(5.0, 1.0), 0.8, 1e-7);
}

TEST(Scene, DirectionsAreNormalised) {
    auto r = apply_scene_patch(default_scene_json(), json::parse(R"({
        "dti": {"filters": [{"direction": [3, 0, 4]}]},
        "clip_planes": [{"normal": [0, -2, 0], "offset_mm": 5}]})"));
    ASSERT_TRUE(r);
    EXPECT_FLOAT_EQ(r->scene.dti.filters[0].direction.x, 0.6f);
    EXPECT_FLOAT_EQ(r->scene.dti.filters[0].direction.z, 0.8f);
    EXPECT_EQ(r->scene.clip_planes[0].normal, glm::vec3(0, -1, 0));
    auto zero = apply_scene_patch(default_scene_json(),
                                  json::parse(R"({"clip_planes":[{"normal":[0,0,0]}]})"));
    ASSERT_FALSE(zero);
    EXPECT_EQ(zero.error().message, "must not be the zero vector");
}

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

namespace tc::protocol {
namespace {

TEST(SceneNeeds, WhatAFrameReadsIsDecidedOnce) {
    Scene s;  // the default: the DTI layer only
    SceneNeeds n = scene_needs(s, true);
    EXPECT_TRUE(n.tensors);
    EXPECT_FALSE(n.mri);
    EXPECT_FALSE(n.gradients);
    s.dti.enabled = false;
    s.mri.enabled = true;
    n = scene_needs(s, true);
    EXPECT_TRUE(n.mri);
    EXPECT_FALSE(n.tensors) << "the MRI by value alone";
    EXPECT_FALSE(n.gradients);
    EXPECT_FALSE(scene_needs(s, false).mri) << "no MRI in the dataset";
    s.mri.kind = MriTransferKind::value_fa;
    EXPECT_TRUE(scene_needs(s, true).tensors) << "coloured by FA";
    EXPECT_FALSE(scene_needs(s, false).tensors) << "not drawn without an MRI";
    s.mri.kind = MriTransferKind::value_gradient;
    EXPECT_TRUE(scene_needs(s, true).gradients);
    s.mri.kind = MriTransferKind::value;
    s.mri.shading.enabled = true;
    EXPECT_TRUE(scene_needs(s, true).gradients);
    EXPECT_FALSE(scene_needs(s, false).gradients);
    s.mri.shading.enabled = false;
    s.lens.enabled = true;
    s.lens.model = LensModel::weights;
    EXPECT_FALSE(scene_needs(s, true).gradients);
    s.lens.model = LensModel::contour;
    EXPECT_TRUE(scene_needs(s, true).gradients);
    s.lens.enabled = false;
    EXPECT_FALSE(scene_needs(s, true).gradients) << "a contour model without the lens";
}

}  // namespace
}  // namespace tc::protocol

namespace {

TEST(MessageLists, TypeNamesAndSeqsComeFromTheDeclaredLists) {
    namespace tp = tc::protocol;
    // Every client message's name is its "type" on the wire.
#define TC_X(name, type)                                            \
    EXPECT_EQ(tp::type_name(tp::ClientMessage(tp::type{})), #name); \
    EXPECT_EQ(tp::to_json(tp::ClientMessage(tp::type{})).value("type", ""), #name);
    TC_CLIENT_MESSAGES(TC_X)
#undef TC_X
    EXPECT_EQ(tp::type_name(tp::ClientMessage(std::monostate{})), "none");
    // And every server message's, and each decodes to the alternative it was encoded from.
#define TC_X(name, type)                                         \
    {                                                            \
        const tp::ServerMessage m(std::in_place_type<tp::type>); \
        EXPECT_EQ(tp::type_name(m), #name);                      \
        EXPECT_EQ(tp::to_json(m).value("type", ""), #name);      \
    }
    TC_SERVER_MESSAGES(TC_X)
#undef TC_X
    EXPECT_EQ(tp::seq_of(tp::ClientMessage(tp::Render{.seq = 7})), 7u);
    EXPECT_EQ(tp::seq_of(tp::ClientMessage(tp::Ack{9})), std::nullopt);
    EXPECT_EQ(tp::seq_of(tp::ServerMessage(tp::SessionLeft{"s", 3})), 3u);
    EXPECT_EQ(tp::seq_of(tp::ServerMessage(tp::Welcome{})), std::nullopt);
}

}  // namespace
