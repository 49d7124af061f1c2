#pragma once
// Server-to-client control messages, declared once (TC_SERVER_MESSAGES below) like the client's:
// the server builds each as its struct and encodes it with to_json; the client decodes any of
// them with parse_server_message and visits the variant instead of matching "type" strings.
// messages.schema.json ($defs) is the wire form of every one; the tests check both against it.

#include <cstdint>
#include <expected>
#include <optional>
#include <string>
#include <string_view>
#include <variant>
#include <vector>

#include <nlohmann/json.hpp>

#include "tensorcast/protocol/messages.hpp"

namespace tc::protocol {

// ---- review sessions (PROTOCOL.md, "Review sessions") ----------------------------------

/// A participant as session.participants and participant events list it.
struct ParticipantInfo {
    std::uint64_t id = 0;
    std::string user;
    std::string role;  // viewer, presenter or admin
    std::string client;
    bool present = true;  // false while away (its connection dropped; the place is kept)
    bool following = true;
    Tier tier = Tier::full;
    bool lossless = false;
    bool driver = false;  // holds the floor
};

/// Who holds the floor (none: it is free) and who asked for it, oldest first.
struct FloorStatus {
    std::optional<std::uint64_t> holder = std::nullopt;
    std::vector<std::uint64_t> requests;
};

struct AnnotationItem {
    std::uint64_t id = 0;
    std::uint64_t by = 0;
    std::string user;
    Place place;  // screen or world
    std::string label;
};

/// A stored bookmark (its scene is not listed).
struct BookmarkItem {
    std::int64_t id = 0;
    std::string session;
    std::string dataset;
    std::string name;
    std::string created_by;
    std::int64_t created_at_ms = 0;
};

/// The whole state of a review session: the reply to session_create and session_join.
struct SessionDescription {
    std::string id;
    std::string name;
    std::string dataset;
    std::string created_by;
    std::uint64_t you = 0;
    bool rejoined = false;  // the place kept for this user was given back
    std::vector<ParticipantInfo> participants;
    FloorStatus floor;
    nlohmann::json scene = nlohmann::json::object();  // the whole scene document
    std::uint64_t state_seq = 0;
    std::vector<AnnotationItem> annotations;
    struct Limits {
        std::uint64_t max_participants = 0;
        double rejoin_grace_s = 0.0;
        std::uint64_t max_detached = 0;
    } limits;
    std::optional<std::int64_t> from_bookmark = std::nullopt;
    std::optional<std::uint64_t> seq = std::nullopt;
};

enum class ParticipantChange { joined, left, away, back, changed };
std::string_view to_string(ParticipantChange c);

struct ParticipantEvent {
    std::string session;
    ParticipantChange event = ParticipantChange::changed;
    ParticipantInfo participant;
};

enum class FloorEvent { granted, requested, cancelled, released, handed_over, taken, denied };
std::string_view to_string(FloorEvent e);

/// One change of the floor: who acted, the previous and the new holder when it changed, whose
/// request (requested, cancelled, denied), and the floor after it.
struct FloorState {
    std::string session;
    FloorEvent event = FloorEvent::granted;
    std::uint64_t by = 0;
    std::optional<std::uint64_t> from = std::nullopt;
    std::optional<std::uint64_t> to = std::nullopt;
    std::optional<std::uint64_t> subject = std::nullopt;
    FloorStatus floor;
};

/// The shared scene changed: the driver's update (`patch`), or a restored bookmark (`restored`
/// and the whole `scene`).
struct SceneChange {
    std::string session;
    std::uint64_t by = 0;
    std::uint64_t state_seq = 0;
    std::optional<nlohmann::json> patch = std::nullopt;
    std::optional<std::int64_t> restored = std::nullopt;
    std::optional<nlohmann::json> scene = std::nullopt;
    std::optional<std::uint64_t> seq = std::nullopt;
};

/// Another participant's pointer; hidden when not visible (then the place is empty).
struct PointerEvent {
    std::string session;
    std::uint64_t from = 0;
    std::string user;
    bool visible = false;
    Place place;
    std::string label;  // not sent when empty
};

struct AnnotationEvent {
    std::string session;
    AnnotationItem annotation;
    std::optional<std::uint64_t> seq = std::nullopt;
};

struct AnnotationRemoved {
    std::string session;
    std::uint64_t id = 0;
    std::uint64_t by = 0;
    std::optional<std::uint64_t> seq = std::nullopt;
};

/// A bookmark was stored durably.
struct BookmarkSaved {
    std::string session;
    BookmarkItem bookmark;
    std::optional<std::uint64_t> seq = std::nullopt;
};

/// The reply to bookmark_list: newest first.
struct BookmarkListing {
    std::vector<BookmarkItem> items;
    std::optional<std::uint64_t> seq = std::nullopt;
};

struct SessionLeft {
    std::string session;
    std::optional<std::uint64_t> seq = std::nullopt;
};

// X(type name, struct): every control message the server sends.
#define TC_SERVER_MESSAGES(X)                \
    X(welcome, Welcome)                      \
    X(loaded, Loaded)                        \
    X(progress, Progress)                    \
    X(error, ProtocolError)                  \
    X(shutdown, Shutdown)                    \
    X(session, SessionDescription)           \
    X(participant, ParticipantEvent)         \
    X(floor_state, FloorState)               \
    X(scene, SceneChange)                    \
    X(pointer, PointerEvent)                 \
    X(annotation, AnnotationEvent)           \
    X(annotation_removed, AnnotationRemoved) \
    X(bookmark, BookmarkSaved)               \
    X(bookmarks, BookmarkListing)            \
    X(session_left, SessionLeft)

using ServerMessage = std::variant<
#define TC_X(name, type) type,
    TC_SERVER_MESSAGES(TC_X)
#undef TC_X
        std::monostate>;

/// The wire "type" of a server message ("none" for std::monostate).
std::string_view type_name(const ServerMessage& m);

nlohmann::json to_json(const SessionDescription& m);
nlohmann::json to_json(const ParticipantEvent& m);
nlohmann::json to_json(const FloorState& m);
nlohmann::json to_json(const SceneChange& m);
nlohmann::json to_json(const PointerEvent& m);
nlohmann::json to_json(const AnnotationEvent& m);
nlohmann::json to_json(const AnnotationRemoved& m);
nlohmann::json to_json(const BookmarkSaved& m);
nlohmann::json to_json(const BookmarkListing& m);
nlohmann::json to_json(const SessionLeft& m);
nlohmann::json to_json(const ServerMessage& m);

/// Decodes any server control message. Never throws: a message that is not an object with a
/// string "type", or one of the types above with a field missing or of the wrong type, is an
/// error (plain text); a type not listed above (from a newer server) is std::monostate, which a
/// client skips.
std::expected<ServerMessage, std::string> parse_server_message(const nlohmann::json& j);
/// The same from the text of a WebSocket message (invalid JSON is an error).
std::expected<ServerMessage, std::string> parse_server_message(std::string_view text);

/// The message's `seq` (the request it answers), when it has one.
std::optional<std::uint64_t> seq_of(const ServerMessage& m);

}  // namespace tc::protocol
