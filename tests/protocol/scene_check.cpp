// scene_check: runs JSON documents through the C++ validators, for the schema agreement test
// (tests/protocol/schema_test.py). Reads one document per line on stdin and prints one line per
// document: "ok", or "error FIELD CODE" (FIELD "-" when none).
//
//   scene_check scene    scene_from_json (a complete scene document)
//   scene_check patch    apply_scene_patch on the default scene (an update's scene)
//   scene_check client   parse_client_message; then what the server checks next without any
//                        state: hello.protocol (protocol_mismatch) and an update's scene as a
//                        patch of the default scene (bad_field "scene.<field>")
//   scene_check server   ignores stdin; prints server messages from the encoders, one a line
//   scene_check decode   parse_server_message, then to_json of what it decoded: one line of
//                        JSON (a round trip), or "error MESSAGE"
#include "tensorcast/protocol/messages.hpp"
#include "tensorcast/protocol/scene.hpp"
#include "tensorcast/protocol/server_messages.hpp"

#include <cstdio>
#include <iostream>
#include <string>
#include <string_view>
#include <variant>

namespace {

using nlohmann::json;
namespace tp = tc::protocol;

std::string field_or_dash(const std::string& field) {
    return field.empty() ? std::string("-") : field;
}

std::string check_scene(const std::string& line, bool patch) {
    const json doc = json::parse(line, nullptr, /*allow_exceptions=*/false);
    if (doc.is_discarded()) {
        return "error - bad_json";
    }
    if (patch) {
        auto r = tp::apply_scene_patch(tp::default_scene_json(), doc);
        return r ? "ok" : "error " + field_or_dash(r.error().field) + " bad_field";
    }
    auto r = tp::scene_from_json(doc);
    return r ? "ok" : "error " + field_or_dash(r.error().field) + " bad_field";
}

std::string check_client(const std::string& line) {
    auto m = tp::parse_client_message(line);
    if (!m) {
        return "error " + field_or_dash(m.error().field) + " " +
               std::string(tp::to_string(m.error().code));
    }
    if (const auto* h = std::get_if<tp::Hello>(&*m); h && h->protocol != tp::kProtocolVersion) {
        return "error protocol protocol_mismatch";
    }
    if (const auto* u = std::get_if<tp::Update>(&*m)) {
        auto r = tp::apply_scene_patch(tp::default_scene_json(), u->scene);
        if (!r) {
            return "error scene." + r.error().field + " bad_field";
        }
    }
    return "ok";
}

void print_server_messages() {
    tp::Welcome w;
    w.server = "tensorcast-server/test";
    w.renderer = "llvmpipe";
    w.gl_version = "4.5";
    w.user = "anonymous";
    w.role = "admin";
    w.datasets = {{"phantom", "Synthetic brain phantom"}};
    w.capabilities.encodings = {tp::Encoding::jpeg, tp::Encoding::png};
    w.capabilities.features = {"merge_patch", "render", "stream"};
    w.capabilities.rate_per_s = 240;
    w.capabilities.rate_burst = 480;
    w.capabilities.idle_timeout_s = 300;
    std::cout << tp::to_json(w).dump() << '\n';
    w.capabilities.interactive_subsampled = false;
    w.capabilities.encodings.clear();
    w.datasets.clear();
    std::cout << tp::to_json(w).dump() << '\n';

    tp::Loaded l;
    l.id = "phantom";
    l.title = "Phantom";
    l.dims = {80, 96, 72};
    std::cout << tp::to_json(l).dump() << '\n';
    l.seq = 3;
    l.mri_dims = std::array<int, 3>{160, 192, 144};
    l.warnings = {"suspicious"};
    std::cout << tp::to_json(l).dump() << '\n';

    std::cout << tp::to_json(tp::Progress{"phantom", "fit", 0.42, std::nullopt}).dump() << '\n';
    std::cout << tp::to_json(tp::Progress{"phantom", "read tensors", 1.0, 7}).dump() << '\n';
    std::cout << tp::to_json(tp::Shutdown{"the server is shutting down", 5000}).dump() << '\n';

#define TC_X(name, fatal, text)                                                                  \
    std::cout                                                                                    \
        << tp::to_json(tp::ProtocolError{tp::ErrorCode::name, text, std::nullopt, {}}).dump()    \
        << '\n'                                                                                  \
        << tp::to_json(tp::ProtocolError{tp::ErrorCode::name, text, 7, "scene.viewport"}).dump() \
        << '\n';
    TC_PROTOCOL_ERRORS(TC_X)
#undef TC_X

    // Review sessions: one of each, with and without the optional members.
    const std::string sid = "k3p9abcdefgh";
    tp::ParticipantInfo p{1,    "dr-lee",       "presenter", "viewer/1.0", true,
                          true, tp::Tier::full, false,       true};
    tp::ParticipantInfo q{2, "b", "viewer", "", false, false, tp::Tier::small, true, false};
    tp::SessionDescription s;
    s.id = sid;
    s.name = "Tumour board";
    s.dataset = "phantom";
    s.created_by = "dr-lee";
    s.you = 2;
    s.participants = {p, q};
    s.floor = {1, {2}};
    s.scene = tp::default_scene_json();
    s.state_seq = 4;
    s.limits = {64, 30.0, 4};
    std::cout << tp::to_json(s).dump() << '\n';
    s.rejoined = true;
    s.floor = {std::nullopt, {}};
    s.annotations = {{1, 2, "b", {.screen = std::array{0.25, 0.75}}, "here"},
                     {4, 1, "dr-lee", {.world = std::array{10.5, -20.0, 30.0}}, "there"}};
    s.from_bookmark = 17;
    s.seq = 5;
    std::cout << tp::to_json(s).dump() << '\n';
    for (auto e :
         {tp::ParticipantChange::joined, tp::ParticipantChange::left, tp::ParticipantChange::away,
          tp::ParticipantChange::back, tp::ParticipantChange::changed})
        std::cout << tp::to_json(tp::ParticipantEvent{sid, e, q}).dump() << '\n';
    for (auto e : {tp::FloorEvent::granted, tp::FloorEvent::requested, tp::FloorEvent::cancelled,
                   tp::FloorEvent::released, tp::FloorEvent::handed_over, tp::FloorEvent::taken,
                   tp::FloorEvent::denied})
        std::cout << tp::to_json(tp::FloorState{sid, e, 1, 1, 2, 2, {2, {1}}}).dump() << '\n';
    std::cout << tp::to_json(tp::FloorState{sid,
                                            tp::FloorEvent::released,
                                            1,
                                            1,
                                            std::nullopt,
                                            std::nullopt,
                                            {std::nullopt, {}}})
                     .dump()
              << '\n';
    std::cout << tp::to_json(tp::SceneChange{.session = sid,
                                             .by = 1,
                                             .state_seq = 7,
                                             .patch = json{{"camera", {{"fov_deg", 30}}}}})
                     .dump()
              << '\n';
    std::cout << tp::to_json(tp::SceneChange{.session = sid,
                                             .by = 2,
                                             .state_seq = 7,
                                             .restored = 17,
                                             .scene = tp::default_scene_json(),
                                             .seq = 9})
                     .dump()
              << '\n';
    std::cout << tp::to_json(
                     tp::PointerEvent{
                         sid, 2, "b", true, {.screen = std::array{0.5, 0.5}}, "optic chiasm"})
                     .dump()
              << '\n';
    std::cout << tp::to_json(
                     tp::PointerEvent{sid, 2, "b", true, {.world = std::array{1.0, 2.0, 3.0}}, ""})
                     .dump()
              << '\n';
    std::cout << tp::to_json(tp::PointerEvent{sid, 2, "b", false, {}, ""}).dump() << '\n';
    const tp::AnnotationItem note{3, 2, "b", {.screen = std::array{0.0, 1.0}}, "here"};
    std::cout << tp::to_json(tp::AnnotationEvent{sid, note, std::nullopt}).dump() << '\n';
    std::cout << tp::to_json(tp::AnnotationEvent{sid, note, 4}).dump() << '\n';
    std::cout << tp::to_json(tp::AnnotationRemoved{sid, 3, 1, std::nullopt}).dump() << '\n';
    std::cout << tp::to_json(tp::AnnotationRemoved{sid, 3, 1, 0}).dump() << '\n';
    const tp::BookmarkItem bm{17, sid, "phantom", "corpus callosum", "dr-lee", 1767225600000};
    std::cout << tp::to_json(tp::BookmarkSaved{sid, bm, std::nullopt}).dump() << '\n';
    std::cout << tp::to_json(tp::BookmarkSaved{sid, bm, 12}).dump() << '\n';
    std::cout << tp::to_json(tp::BookmarkListing{{}, std::nullopt}).dump() << '\n';
    std::cout << tp::to_json(tp::BookmarkListing{{bm, bm}, 3}).dump() << '\n';
    std::cout << tp::to_json(tp::SessionLeft{sid, std::nullopt}).dump() << '\n';
    std::cout << tp::to_json(tp::SessionLeft{sid, 2}).dump() << '\n';
}

std::string round_trip(const std::string& line) {
    auto m = tp::parse_server_message(std::string_view(line));
    if (!m)
        return "error " + m.error();
    return tp::to_json(*m).dump();
}

}  // namespace

int main(int argc, char** argv) {
    const std::string_view mode = argc == 2 ? argv[1] : "";
    if (mode == "server") {
        print_server_messages();
        return 0;
    }
    if (mode != "scene" && mode != "patch" && mode != "client" && mode != "decode") {
        std::fputs(
            "usage: scene_check scene|patch|client|decode < documents (one a line)\n"
            "       scene_check server\n",
            stderr);
        return 2;
    }
    std::string line;
    while (std::getline(std::cin, line)) {
        if (mode == "client") {
            std::cout << check_client(line) << '\n';
        } else if (mode == "decode") {
            std::cout << round_trip(line) << '\n';
        } else {
            std::cout << check_scene(line, mode == "patch") << '\n';
        }
    }
    return 0;
}
