#include "tensorcast/protocol/server_messages.hpp"

#include <array>
#include <utility>

#include "decode.hpp"

namespace tc::protocol {
namespace {

using nlohmann::json;
using namespace detail;

constexpr std::array<std::string_view, 5> kParticipantChanges{"joined", "left", "away", "back",
                                                              "changed"};
constexpr std::array<std::string_view, 7> kFloorEvents{
    "granted", "requested", "cancelled", "released", "handed_over", "taken", "denied"};

template <class E, std::size_t N>
E enum_from(const std::array<std::string_view, N>& names, const json& j, const char* key,
            std::string_view where) {
    const std::string s = j.at(key).get<std::string>();
    for (std::size_t i = 0; i < N; ++i) {
        if (names[i] == s)
            return static_cast<E>(i);
    }
    throw DecodeError(fmt::format("{}.{}: unknown value \"{}\"", where, key, s));
}

void put_seq(json& j, const std::optional<std::uint64_t>& seq) {
    if (seq)
        j["seq"] = *seq;
}

template <class T>
void put(json& j, const char* key, const std::optional<T>& v) {
    if (v)
        j[key] = *v;
}

std::uint64_t id_at(const json& j, const char* key, std::string_view where) {
    if (auto v = integer_from<std::uint64_t>(j.at(key)))
        return *v;
    throw DecodeError(fmt::format("{}.{} must be a non-negative integer", where, key));
}

std::optional<std::uint64_t> optional_id(const json& j, const char* key, std::string_view where) {
    auto it = j.find(key);
    if (it == j.end() || it->is_null())
        return std::nullopt;
    return id_at(j, key, where);
}

/// screen/world of a message or an item (the other members are the caller's).
Place place_from(const json& j) {
    Place p;
    if (auto s = j.find("screen"); s != j.end())
        p.screen = s->get<std::array<double, 2>>();
    if (auto w = j.find("world"); w != j.end())
        p.world = w->get<std::array<double, 3>>();
    return p;
}

// ---- items -------------------------------------------------------------------------------

json participant_json(const ParticipantInfo& p) {
    return json{{"id", p.id},
                {"user", p.user},
                {"role", p.role},
                {"client", p.client},
                {"present", p.present},
                {"following", p.following},
                {"tier", to_string(p.tier)},
                {"lossless", p.lossless},
                {"driver", p.driver}};
}

ParticipantInfo participant_from(const json& j) {
    ParticipantInfo p;
    p.id = id_at(j, "id", "participant");
    p.user = j.at("user").get<std::string>();
    p.role = j.at("role").get<std::string>();
    p.client = j.value("client", "");
    p.present = j.value("present", true);
    p.following = j.value("following", true);
    const std::string tier = j.value("tier", "full");
    p.tier = tier_from_string(tier).value_or(Tier::full);
    p.lossless = j.value("lossless", false);
    p.driver = j.value("driver", false);
    return p;
}

json floor_json(const FloorStatus& f) {
    return json{{"holder", f.holder ? json(*f.holder) : json(nullptr)}, {"requests", f.requests}};
}

FloorStatus floor_from(const json& j) {
    FloorStatus f;
    f.holder = optional_id(j, "holder", "floor");
    for (const auto& r : j.at("requests")) {
        if (auto v = integer_from<std::uint64_t>(r))
            f.requests.push_back(*v);
        else
            throw DecodeError("floor.requests must hold participant ids");
    }
    return f;
}

json annotation_json(const AnnotationItem& a) {
    json j = place_json(a.place);
    j["id"] = a.id;
    j["by"] = a.by;
    j["user"] = a.user;
    j["label"] = a.label;
    return j;
}

AnnotationItem annotation_from(const json& j) {
    return {id_at(j, "id", "annotation"), id_at(j, "by", "annotation"),
            j.at("user").get<std::string>(), place_from(j), j.value("label", "")};
}

json bookmark_json(const BookmarkItem& b) {
    return json{{"id", b.id},     {"session", b.session},       {"dataset", b.dataset},
                {"name", b.name}, {"created_by", b.created_by}, {"created_at_ms", b.created_at_ms}};
}

BookmarkItem bookmark_from(const json& j) {
    return {integer_or<std::int64_t>(j, "id", 0, "bookmark"),
            j.at("session").get<std::string>(),
            j.at("dataset").get<std::string>(),
            j.at("name").get<std::string>(),
            j.at("created_by").get<std::string>(),
            integer_or<std::int64_t>(j, "created_at_ms", 0, "bookmark")};
}

// ---- decoders (the type is checked by parse_server_message) --------------------------------

std::expected<SessionDescription, std::string> session_from(const json& j) {
    SessionDescription s;
    s.id = j.at("id").get<std::string>();
    s.name = j.value("name", "");
    s.dataset = j.at("dataset").get<std::string>();
    s.created_by = j.value("created_by", "");
    s.you = id_at(j, "you", "session");
    s.rejoined = j.value("rejoined", false);
    for (const auto& p : j.at("participants"))
        s.participants.push_back(participant_from(p));
    s.floor = floor_from(j.at("floor"));
    s.scene = j.at("scene");
    s.state_seq = id_at(j, "state_seq", "session");
    if (auto a = j.find("annotations"); a != j.end()) {
        for (const auto& n : *a)
            s.annotations.push_back(annotation_from(n));
    }
    if (auto l = j.find("limits"); l != j.end()) {
        s.limits.max_participants = integer_or<std::uint64_t>(*l, "max_participants", 0, "limits");
        s.limits.rejoin_grace_s = l->value("rejoin_grace_s", 0.0);
        s.limits.max_detached = integer_or<std::uint64_t>(*l, "max_detached", 0, "limits");
    }
    if (j.contains("from_bookmark"))
        s.from_bookmark = integer_or<std::int64_t>(j, "from_bookmark", 0, "session");
    s.seq = optional_seq(j);
    return s;
}

std::expected<ParticipantEvent, std::string> participant_event_from(const json& j) {
    return ParticipantEvent{
        j.at("session").get<std::string>(),
        enum_from<ParticipantChange>(kParticipantChanges, j, "event", "participant"),
        participant_from(j.at("participant"))};
}

std::expected<FloorState, std::string> floor_state_from(const json& j) {
    return FloorState{j.at("session").get<std::string>(),
                      enum_from<FloorEvent>(kFloorEvents, j, "event", "floor_state"),
                      id_at(j, "by", "floor_state"),
                      optional_id(j, "from", "floor_state"),
                      optional_id(j, "to", "floor_state"),
                      optional_id(j, "subject", "floor_state"),
                      floor_from(j.at("floor"))};
}

std::expected<SceneChange, std::string> scene_change_from(const json& j) {
    SceneChange s;
    s.session = j.at("session").get<std::string>();
    s.by = id_at(j, "by", "scene");
    s.state_seq = id_at(j, "state_seq", "scene");
    if (auto p = j.find("patch"); p != j.end())
        s.patch = *p;
    if (j.contains("restored"))
        s.restored = integer_or<std::int64_t>(j, "restored", 0, "scene");
    if (auto sc = j.find("scene"); sc != j.end())
        s.scene = *sc;
    s.seq = optional_seq(j);
    return s;
}

std::expected<PointerEvent, std::string> pointer_from(const json& j) {
    return PointerEvent{j.at("session").get<std::string>(),
                        id_at(j, "from", "pointer"),
                        j.value("user", ""),
                        j.at("visible").get<bool>(),
                        place_from(j),
                        j.value("label", "")};
}

std::expected<AnnotationEvent, std::string> annotation_event_from(const json& j) {
    return AnnotationEvent{j.at("session").get<std::string>(), annotation_from(j), optional_seq(j)};
}

std::expected<AnnotationRemoved, std::string> annotation_removed_from(const json& j) {
    return AnnotationRemoved{j.at("session").get<std::string>(),
                             id_at(j, "id", "annotation_removed"),
                             id_at(j, "by", "annotation_removed"), optional_seq(j)};
}

std::expected<BookmarkSaved, std::string> bookmark_saved_from(const json& j) {
    return BookmarkSaved{j.at("session").get<std::string>(), bookmark_from(j.at("bookmark")),
                         optional_seq(j)};
}

std::expected<BookmarkListing, std::string> bookmarks_from(const json& j) {
    BookmarkListing l;
    for (const auto& b : j.at("items"))
        l.items.push_back(bookmark_from(b));
    l.seq = optional_seq(j);
    return l;
}

std::expected<SessionLeft, std::string> session_left_from(const json& j) {
    return SessionLeft{j.at("session").get<std::string>(), optional_seq(j)};
}

// Each server message's decoder, by the struct it makes (the first four are messages.cpp's).
std::expected<Welcome, std::string> decode(const json& j, Welcome*) {
    return welcome_from_json(j);
}
std::expected<Loaded, std::string> decode(const json& j, Loaded*) {
    return loaded_from_json(j);
}
std::expected<Progress, std::string> decode(const json& j, Progress*) {
    return progress_from_json(j);
}
std::expected<ProtocolError, std::string> decode(const json& j, ProtocolError*) {
    return error_from_json(j);
}
std::expected<Shutdown, std::string> decode(const json& j, Shutdown*) {
    return guarded(
        [](const json& m) -> std::expected<Shutdown, std::string> {
            return Shutdown{m.value("reason", ""),
                            integer_or<int>(m, "close_in_ms", 0, "shutdown")};
        },
        j);
}
std::expected<SessionDescription, std::string> decode(const json& j, SessionDescription*) {
    return guarded(session_from, j);
}
std::expected<ParticipantEvent, std::string> decode(const json& j, ParticipantEvent*) {
    return guarded(participant_event_from, j);
}
std::expected<FloorState, std::string> decode(const json& j, FloorState*) {
    return guarded(floor_state_from, j);
}
std::expected<SceneChange, std::string> decode(const json& j, SceneChange*) {
    return guarded(scene_change_from, j);
}
std::expected<PointerEvent, std::string> decode(const json& j, PointerEvent*) {
    return guarded(pointer_from, j);
}
std::expected<AnnotationEvent, std::string> decode(const json& j, AnnotationEvent*) {
    return guarded(annotation_event_from, j);
}
std::expected<AnnotationRemoved, std::string> decode(const json& j, AnnotationRemoved*) {
    return guarded(annotation_removed_from, j);
}
std::expected<BookmarkSaved, std::string> decode(const json& j, BookmarkSaved*) {
    return guarded(bookmark_saved_from, j);
}
std::expected<BookmarkListing, std::string> decode(const json& j, BookmarkListing*) {
    return guarded(bookmarks_from, j);
}
std::expected<SessionLeft, std::string> decode(const json& j, SessionLeft*) {
    return guarded(session_left_from, j);
}

}  // namespace

std::string_view to_string(ParticipantChange c) {
    return kParticipantChanges.at(static_cast<std::size_t>(c));
}

std::string_view to_string(FloorEvent e) {
    return kFloorEvents.at(static_cast<std::size_t>(e));
}

// ---- encoders ----------------------------------------------------------------------------

json to_json(const SessionDescription& m) {
    json people = json::array();
    for (const auto& p : m.participants)
        people.push_back(participant_json(p));
    json notes = json::array();
    for (const auto& a : m.annotations)
        notes.push_back(annotation_json(a));
    json j{{"type", "session"},
           {"id", m.id},
           {"name", m.name},
           {"dataset", m.dataset},
           {"created_by", m.created_by},
           {"you", m.you},
           {"rejoined", m.rejoined},
           {"participants", std::move(people)},
           {"floor", floor_json(m.floor)},
           {"scene", m.scene},
           {"state_seq", m.state_seq},
           {"annotations", std::move(notes)},
           {"limits",
            {{"max_participants", m.limits.max_participants},
             {"rejoin_grace_s", m.limits.rejoin_grace_s},
             {"max_detached", m.limits.max_detached}}}};
    put(j, "from_bookmark", m.from_bookmark);
    put_seq(j, m.seq);
    return j;
}

json to_json(const ParticipantEvent& m) {
    return json{{"type", "participant"},
                {"session", m.session},
                {"event", to_string(m.event)},
                {"participant", participant_json(m.participant)}};
}

json to_json(const FloorState& m) {
    json j{{"type", "floor_state"},
           {"session", m.session},
           {"event", to_string(m.event)},
           {"by", m.by},
           {"floor", floor_json(m.floor)}};
    put(j, "from", m.from);
    put(j, "to", m.to);
    put(j, "subject", m.subject);
    return j;
}

json to_json(const SceneChange& m) {
    json j{{"type", "scene"}, {"session", m.session}, {"by", m.by}, {"state_seq", m.state_seq}};
    put(j, "patch", m.patch);
    put(j, "restored", m.restored);
    put(j, "scene", m.scene);
    put_seq(j, m.seq);
    return j;
}

json to_json(const PointerEvent& m) {
    json j = m.visible ? place_json(m.place) : json::object();
    j["type"] = "pointer";
    j["session"] = m.session;
    j["from"] = m.from;
    j["user"] = m.user;
    j["visible"] = m.visible;
    if (!m.label.empty())
        j["label"] = m.label;
    return j;
}

json to_json(const AnnotationEvent& m) {
    json j = annotation_json(m.annotation);
    j["type"] = "annotation";
    j["session"] = m.session;
    put_seq(j, m.seq);
    return j;
}

json to_json(const AnnotationRemoved& m) {
    json j{{"type", "annotation_removed"}, {"session", m.session}, {"id", m.id}, {"by", m.by}};
    put_seq(j, m.seq);
    return j;
}

json to_json(const BookmarkSaved& m) {
    json j{{"type", "bookmark"}, {"session", m.session}, {"bookmark", bookmark_json(m.bookmark)}};
    put_seq(j, m.seq);
    return j;
}

json to_json(const BookmarkListing& m) {
    json items = json::array();
    for (const auto& b : m.items)
        items.push_back(bookmark_json(b));
    json j{{"type", "bookmarks"}, {"items", std::move(items)}};
    put_seq(j, m.seq);
    return j;
}

json to_json(const SessionLeft& m) {
    json j{{"type", "session_left"}, {"session", m.session}};
    put_seq(j, m.seq);
    return j;
}

json to_json(const ServerMessage& m) {
    return std::visit(
        [](const auto& x) -> json {
            if constexpr (std::is_same_v<std::decay_t<decltype(x)>, std::monostate>)
                return json::object();
            else
                return to_json(x);
        },
        m);
}

std::string_view type_name(const ServerMessage& m) {
    constexpr std::array<std::string_view, std::variant_size_v<ServerMessage>> names{
#define TC_X(name, type) #name,
        TC_SERVER_MESSAGES(TC_X)
#undef TC_X
            "none"};
    return names.at(m.index());
}

std::expected<ServerMessage, std::string> parse_server_message(const json& j) {
    if (!j.is_object())
        return std::unexpected("a server message must be a JSON object");
    const auto t = j.find("type");
    if (t == j.end() || !t->is_string())
        return std::unexpected("a server message needs a string \"type\"");
    const std::string& type = t->get_ref<const std::string&>();
#define TC_X(name, T)                                               \
    if (type == #name) {                                            \
        auto m = decode(j, static_cast<T*>(nullptr));               \
        if (!m)                                                     \
            return std::unexpected(std::move(m).error());           \
        return ServerMessage(std::in_place_type<T>, std::move(*m)); \
    }
    TC_SERVER_MESSAGES(TC_X)
#undef TC_X
    return ServerMessage(std::monostate{});  // a type this client does not know: skipped
}

std::expected<ServerMessage, std::string> parse_server_message(std::string_view text) {
    const json j = json::parse(text, nullptr, /*allow_exceptions=*/false);
    if (j.is_discarded())
        return std::unexpected("the server sent text that is not JSON");
    return parse_server_message(j);
}

std::optional<std::uint64_t> seq_of(const ServerMessage& m) {
    return seq_in(m);
}

}  // namespace tc::protocol
