// libFuzzer target: the client message decoder, protocol::parse_client_message, over every
// client message type (the input is one text message as the server receives it), and the
// client's decoders of server messages (welcome, loaded, progress, error) over the same text
// when it is JSON. Invariants, each a crash when broken:
//   - nothing throws (parse_client_message and the *_from_json decoders promise it);
//   - a refusal carries a known, non-fatal error code and a message; a bad_field or
//     unknown_type error names its field; the error's JSON (what the server sends) decodes back
//     to the same code and seq and encodes to the same JSON again;
//   - a message that parses encodes (to_json) to a message of the same type that parses again
//     and encodes to the same JSON (to_json is a fixed point after one round);
//   - an update's scene, applied to the default scene as the server applies it, is accepted or
//     refused naming a field;
//   - a server message that decodes encodes (the server's to_json) to JSON that decodes and
//     encodes to the same JSON again.

#include <cstddef>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <exception>
#include <string>
#include <string_view>
#include <variant>

#include "tensorcast/protocol/messages.hpp"
#include "tensorcast/protocol/scene.hpp"

namespace {

using nlohmann::json;
namespace tp = tc::protocol;

[[noreturn]] void broken(const char* what, std::string_view detail = {}) {
    std::fprintf(stderr, "fuzz_messages: invariant broken: %s\n%.*s\n", what,
                 static_cast<int>(detail.size()), detail.data());
    std::abort();
}

void check(bool ok, const char* what, std::string_view detail = {}) {
    if (!ok)
        broken(what, detail);
}

/// The type name a decoded message was decoded from (the X-macro's list order).
std::string_view decoded_type(const tp::ClientMessage& m) {
    std::size_t i = 0;
#define TC_X(name, type)  \
    if (m.index() == i++) \
        return #name;
    TC_CLIENT_MESSAGES(TC_X)
#undef TC_X
    return {};
}

void check_error(const tp::ProtocolError& e, std::string_view text) {
    const std::string_view code = tp::to_string(e.code);
    check(tp::error_code_from_string(code) == e.code, "an error code without a name", text);
    check(!e.fatal(), "a decoding error is fatal (the server would close)", text);
    check(!e.message.empty(), "an error without a message", text);
    // (A member is named as it is spelled: an unknown member "" gives the field "", which the
    // reply then leaves out. Allowed; docs/fuzzing.md lists it.)
    if (e.code == tp::ErrorCode::bad_field || e.code == tp::ErrorCode::unknown_type)
        check(!e.field.empty() || json::parse(text, nullptr, false).contains(""),
              "a bad_field/unknown_type error names no field", text);
    // What the server sends (to_json may shorten the message and field it echoes), as the
    // client reads it.
    const json j = tp::to_json(e);
    auto back = tp::error_from_json(json::parse(j.dump()));
    check(back.has_value(), "the error reply does not decode", j.dump());
    check(back->code == e.code && back->seq == e.seq && back->field.empty() == e.field.empty(),
          "the error reply decodes to another error", j.dump());
    check(tp::to_json(*back) == j, "the error reply is not a fixed point of to_json", j.dump());
}

void check_message(const tp::ClientMessage& m, const json& in, std::string_view text) {
    check(!std::holds_alternative<std::monostate>(m), "parsed to no message", text);
    const json out = tp::to_json(m);
    check(out.is_object() && out.value("type", "") == in.at("type").get<std::string>() &&
              out.value("type", "") == decoded_type(m),
          "to_json changes the message type", out.dump());
    const std::string again_text = out.dump();
    auto again = tp::parse_client_message(again_text);
    if (!again)
        broken("to_json of a parsed message does not parse",
               again_text + "\n" + again.error().message);
    check(again->index() == m.index(), "to_json round trip changes the message type", again_text);
    check(tp::to_json(*again) == out, "to_json is not a fixed point", again_text);

    if (const auto* u = std::get_if<tp::Update>(&m)) {
        // As the server applies it to a fresh connection's scene.
        auto r = tp::apply_scene_patch(tp::default_scene_json(), u->scene);
        // (An unknown member is named as spelled: the member "" gives the field "".)
        if (!r)
            check((!r.error().field.empty() || r.error().message == "unknown field") &&
                      !r.error().message.empty(),
                  "a refused update names no field", text);
    }
}

/// A server-message decoder and encoder: decode, encode, decode again, encode again.
template <class T>
void check_server_message(std::expected<T, std::string> (*decode)(const json&), const json& j) {
    auto first = decode(j);
    if (!first)
        return;
    const json out = tp::to_json(*first);
    auto second = decode(json::parse(out.dump()));
    check(second.has_value(), "a server message's to_json does not decode", out.dump());
    check(tp::to_json(*second) == out, "server message to_json is not a fixed point", out.dump());
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
    const std::string_view text(reinterpret_cast<const char*>(data), size);
    try {
        auto parsed = tp::parse_client_message(text);
        if (!parsed) {
            check_error(parsed.error(), text);
        } else {
            check_message(*parsed, json::parse(text), text);
        }
        // The client side: the same bytes as a server message (depth-limited as the server
        // limits what it reads).
        if (tp::json_nesting_depth(text) <= tp::kMaxJsonDepth) {
            const json j = json::parse(text, nullptr, /*allow_exceptions=*/false);
            if (!j.is_discarded()) {
                check_server_message(tp::welcome_from_json, j);
                check_server_message(tp::loaded_from_json, j);
                check_server_message(tp::progress_from_json, j);
                check_server_message(tp::error_from_json, j);
            }
        }
    } catch (const std::exception& e) {
        broken("an exception escaped", e.what());
    }
    return 0;
}
