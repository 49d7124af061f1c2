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
#include "tensorcast/protocol/messages.hpp"
#include "tensorcast/protocol/scene.hpp"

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
}

}  // namespace

int main(int argc, char** argv) {
    const std::string_view mode = argc == 2 ? argv[1] : "";
    if (mode == "server") {
        print_server_messages();
        return 0;
    }
    if (mode != "scene" && mode != "patch" && mode != "client") {
        std::fputs(
            "usage: scene_check scene|patch|client < documents (one a line)\n"
            "       scene_check server\n",
            stderr);
        return 2;
    }
    std::string line;
    while (std::getline(std::cin, line)) {
        if (mode == "client") {
            std::cout << check_client(line) << '\n';
        } else {
            std::cout << check_scene(line, mode == "patch") << '\n';
        }
    }
    return 0;
}
