#include "tensorcast/protocol/messages.hpp"

#include <algorithm>
#include <cfloat>
#include <cmath>
#include <limits>
#include <stdexcept>
#include <utility>

#include <fmt/format.h>

#include "decode.hpp"

namespace tc::protocol {
namespace {

using nlohmann::json;
using namespace detail;

std::unexpected<ProtocolError> fail(ErrorCode code, std::string message,
                                    std::optional<std::uint64_t> seq = std::nullopt,
                                    std::string field = {}) {
    return std::unexpected(ProtocolError{code, std::move(message), seq, std::move(field)});
}

/// seq is optional for some messages; when present it must be a non-negative integer.
std::expected<std::optional<std::uint64_t>, ProtocolError> seq_field(const json& j, bool required) {
    auto it = j.find("seq");
    if (it == j.end()) {
        if (required) {
            return fail(ErrorCode::bad_field, "seq is required", std::nullopt, "seq");
        }
        return std::optional<std::uint64_t>{};
    }
    auto seq = optional_seq(j);
    if (!seq) {
        return fail(ErrorCode::bad_field, "seq must be a non-negative integer", std::nullopt,
                    "seq");
    }
    return seq;
}

/// A member's name as an error echoes it: at most kMaxEchoedNameBytes, and the empty name as
/// `""` (an empty field would name nothing).
std::string echoed_name(const std::string& key) {
    return key.empty() ? std::string("\"\"") : truncate_utf8(key, kMaxEchoedNameBytes);
}

/// Unknown members are errors naming the member: they are usually typos.
std::expected<void, ProtocolError> known_members(const json& j, std::string_view type,
                                                 std::initializer_list<std::string_view> known) {
    for (auto it = j.begin(); it != j.end(); ++it) {
        const std::string& key = it.key();
        if (key == "type" || std::find(known.begin(), known.end(), key) != known.end())
            continue;
        std::string list;
        for (auto k : known)
            list += fmt::format("{}{}", list.empty() ? "" : ", ", k);
        return fail(
            ErrorCode::bad_field,
            fmt::format("{}: unknown field {} (known: {})", type,
                        key.empty() ? echoed_name(key) : "\"" + echoed_name(key) + "\"", list),
            optional_seq(j), echoed_name(key));
    }
    return {};
}

std::expected<ClientMessage, ProtocolError> decode_hello(const json& j) {
    if (auto k = known_members(j, "hello", {"protocol", "client", "token", "accept"}); !k)
        return std::unexpected(k.error());
    Hello h;
    auto p = j.find("protocol");
    if (p == j.end() || !p->is_number_integer()) {
        return fail(ErrorCode::bad_field, "hello.protocol must be an integer", std::nullopt,
                    "protocol");
    }
    // Compare wide: a huge value must not wrap onto a supported version.
    const auto version = p->get<std::int64_t>();
    h.protocol = version >= 0 && version <= 1000000 ? static_cast<int>(version) : -1;
    if (auto c = j.find("client"); c != j.end()) {
        if (!c->is_string()) {
            return fail(ErrorCode::bad_field, "hello.client must be a string", std::nullopt,
                        "client");
        }
        h.client = c->get<std::string>();
        // It is logged and shown to every participant of a review session.
        if (h.client.size() > kMaxClientNameBytes) {
            return fail(ErrorCode::bad_field,
                        fmt::format("hello.client is {} bytes; at most {}", h.client.size(),
                                    kMaxClientNameBytes),
                        std::nullopt, "client");
        }
    }
    if (auto t = j.find("token"); t != j.end() && !t->is_null()) {
        if (!t->is_string()) {
            return fail(ErrorCode::bad_field, "hello.token must be a string", std::nullopt,
                        "token");
        }
        h.token = t->get<std::string>();
    }
    if (auto a = j.find("accept"); a != j.end()) {
        const char* what = "hello.accept must be a non-empty array of \"png\" and \"jpeg\"";
        if (!a->is_array() || a->empty() || a->size() > 8)
            return fail(ErrorCode::bad_field, what, std::nullopt, "accept");
        std::vector<Encoding> encodings;
        for (const auto& e : *a) {
            auto enc = e.is_string() ? encoding_from_string(e.get<std::string>()) : std::nullopt;
            if (!enc)
                return fail(ErrorCode::bad_field, what, std::nullopt, "accept");
            if (std::find(encodings.begin(), encodings.end(), *enc) == encodings.end())
                encodings.push_back(*enc);
        }
        h.accept = std::move(encodings);
    }
    return h;
}

std::expected<ClientMessage, ProtocolError> decode_load(const json& j) {
    if (auto k = known_members(j, "load", {"dataset", "seq", "progress"}); !k)
        return std::unexpected(k.error());
    auto seq = seq_field(j, false);
    if (!seq)
        return std::unexpected(seq.error());
    Load l;
    l.seq = *seq;
    auto d = j.find("dataset");
    if (d == j.end() || !d->is_string() || d->get_ref<const std::string&>().empty()) {
        return fail(ErrorCode::bad_field, "load.dataset must be a non-empty string", l.seq,
                    "dataset");
    }
    l.dataset = d->get<std::string>();
    if (auto p = j.find("progress"); p != j.end()) {
        if (!p->is_boolean())
            return fail(ErrorCode::bad_field, "load.progress must be a boolean", l.seq, "progress");
        l.progress = p->get<bool>();
    }
    return l;
}

std::expected<ClientMessage, ProtocolError> decode_update(const json& j) {
    if (auto k = known_members(j, "update", {"seq", "scene"}); !k)
        return std::unexpected(k.error());
    auto seq = seq_field(j, true);
    if (!seq)
        return std::unexpected(seq.error());
    Update u;
    u.seq = **seq;
    if (u.seq == 0) {
        return fail(ErrorCode::bad_field, "update.seq must be at least 1 (0 means \"no update\")",
                    std::nullopt, "seq");
    }
    auto s = j.find("scene");
    if (s == j.end() || !s->is_object()) {
        return fail(ErrorCode::bad_field, "update.scene must be an object", u.seq, "scene");
    }
    u.scene = *s;
    return u;
}

std::expected<ClientMessage, ProtocolError> decode_render(const json& j) {
    if (auto k = known_members(j, "render", {"seq", "level", "encoding", "quality"}); !k)
        return std::unexpected(k.error());
    auto seq = seq_field(j, false);
    if (!seq)
        return std::unexpected(seq.error());
    Render r;
    r.seq = *seq;
    if (auto l = j.find("level"); l != j.end()) {
        auto level = l->is_string() ? level_from_string(l->get<std::string>()) : std::nullopt;
        if (!level) {
            return fail(ErrorCode::bad_field,
                        "render.level must be \"interactive\", \"full\" or \"lossless\"", r.seq,
                        "level");
        }
        r.level = *level;
    }
    if (auto e = j.find("encoding"); e != j.end()) {
        auto enc = e->is_string() ? encoding_from_string(e->get<std::string>()) : std::nullopt;
        if (!enc) {
            return fail(ErrorCode::bad_field, "render.encoding must be \"png\" or \"jpeg\"", r.seq,
                        "encoding");
        }
        r.encoding = *enc;
    }
    if (auto q = j.find("quality"); q != j.end()) {
        if (!q->is_number_integer() || q->get<std::int64_t>() < 1 || q->get<std::int64_t>() > 100) {
            return fail(ErrorCode::bad_field, "render.quality must be an integer in [1, 100]",
                        r.seq, "quality");
        }
        r.quality = q->get<int>();
    }
    return r;
}

std::expected<ClientMessage, ProtocolError> decode_stream(const json& j) {
    if (auto k = known_members(j, "stream", {"seq", "enabled", "lossless"}); !k)
        return std::unexpected(k.error());
    auto seq = seq_field(j, false);
    if (!seq)
        return std::unexpected(seq.error());
    Stream st;
    st.seq = *seq;
    auto e = j.find("enabled");
    if (e == j.end() || !e->is_boolean())
        return fail(ErrorCode::bad_field, "stream.enabled must be a boolean", st.seq, "enabled");
    st.enabled = e->get<bool>();
    if (auto l = j.find("lossless"); l != j.end()) {
        if (!l->is_boolean())
            return fail(ErrorCode::bad_field, "stream.lossless must be a boolean", st.seq,
                        "lossless");
        st.lossless = l->get<bool>();
    }
    return st;
}

std::expected<ClientMessage, ProtocolError> decode_ack(const json& j) {
    if (auto k = known_members(j, "ack", {"frame"}); !k)
        return std::unexpected(k.error());
    auto f = j.find("frame");
    if (f == j.end() ||
        !(f->is_number_unsigned() || (f->is_number_integer() && f->get<std::int64_t>() >= 1)) ||
        f->get<std::uint64_t>() == 0) {
        return fail(ErrorCode::bad_field, "ack.frame must be a frame number (an integer >= 1)",
                    std::nullopt, "frame");
    }
    return Ack{f->get<std::uint64_t>()};
}

// ---- review sessions --------------------------------------------------------------------

/// Reads an optional string member (absent: nullopt); present, it must be a string of
/// min..max bytes.
std::expected<std::optional<std::string>, ProtocolError> string_member(
    const json& j, std::string_view type, const char* name, std::size_t min, std::size_t max,
    std::optional<std::uint64_t> seq) {
    auto it = j.find(name);
    if (it == j.end())
        return std::optional<std::string>{};
    if (!it->is_string() || it->get_ref<const std::string&>().size() < min ||
        it->get_ref<const std::string&>().size() > max) {
        return fail(ErrorCode::bad_field,
                    fmt::format("{}.{} must be a string of {} to {} bytes", type, name, min, max),
                    seq, name);
    }
    return it->get<std::string>();
}

std::expected<std::optional<bool>, ProtocolError> bool_member(const json& j, std::string_view type,
                                                              const char* name,
                                                              std::optional<std::uint64_t> seq) {
    auto it = j.find(name);
    if (it == j.end())
        return std::optional<bool>{};
    if (!it->is_boolean())
        return fail(ErrorCode::bad_field, fmt::format("{}.{} must be a boolean", type, name), seq,
                    name);
    return it->get<bool>();
}

/// An optional integer member >= 1.
std::expected<std::optional<std::uint64_t>, ProtocolError> id_member(
    const json& j, std::string_view type, const char* name, std::optional<std::uint64_t> seq) {
    auto it = j.find(name);
    if (it == j.end())
        return std::optional<std::uint64_t>{};
    const bool ok =
        it->is_number_unsigned() || (it->is_number_integer() && it->get<std::int64_t>() >= 1);
    if (!ok || it->get<std::uint64_t>() == 0 ||
        it->get<std::uint64_t>() > static_cast<std::uint64_t>(INT64_MAX)) {
        return fail(ErrorCode::bad_field, fmt::format("{}.{} must be an integer >= 1", type, name),
                    seq, name);
    }
    return it->get<std::uint64_t>();
}

std::expected<std::optional<Tier>, ProtocolError> tier_member(const json& j, std::string_view type,
                                                              std::optional<std::uint64_t> seq) {
    auto it = j.find("tier");
    if (it == j.end())
        return std::optional<Tier>{};
    auto t = it->is_string() ? tier_from_string(it->get<std::string>()) : std::nullopt;
    if (!t) {
        return fail(ErrorCode::bad_field,
                    fmt::format("{}.tier must be \"full\", \"low\" or \"small\"", type), seq,
                    "tier");
    }
    return t;
}

/// `screen` ([x, y] in [0, 1]) or `world` ([x, y, z] finite mm), at most one.
std::expected<Place, ProtocolError> place_members(const json& j, std::string_view type,
                                                  std::optional<std::uint64_t> seq) {
    Place p;
    if (auto it = j.find("screen"); it != j.end()) {
        bool ok = it->is_array() && it->size() == 2;
        std::array<double, 2> v{};
        for (std::size_t i = 0; ok && i < 2; ++i) {
            ok = (*it)[i].is_number();
            if (ok)
                v[i] = (*it)[i].get<double>();
            ok = ok && v[i] >= 0.0 && v[i] <= 1.0;
        }
        if (!ok) {
            return fail(ErrorCode::bad_field,
                        fmt::format("{}.screen must be [x, y] with both in [0, 1] (fractions of "
                                    "the viewport, origin top left)",
                                    type),
                        seq, "screen");
        }
        p.screen = v;
    }
    if (auto it = j.find("world"); it != j.end()) {
        bool ok = it->is_array() && it->size() == 3;
        std::array<double, 3> v{};
        for (std::size_t i = 0; ok && i < 3; ++i) {
            ok = (*it)[i].is_number();
            if (ok)
                v[i] = (*it)[i].get<double>();
            ok = ok && std::isfinite(v[i]) && std::abs(v[i]) <= 1e5;
        }
        if (!ok) {
            return fail(ErrorCode::bad_field,
                        fmt::format("{}.world must be [x, y, z] in mm, each within +-100000", type),
                        seq, "world");
        }
        p.world = v;
    }
    if (p.screen && p.world) {
        return fail(ErrorCode::bad_field, fmt::format("{}: give screen or world, not both", type),
                    seq, "world");
    }
    return p;
}

#define TC_TRY(var, expr) \
    auto var = (expr);    \
    if (!var)             \
    return std::unexpected(std::move(var).error())

constexpr std::size_t kMaxName = 200;

std::expected<ClientMessage, ProtocolError> decode_session_create(const json& j) {
    TC_TRY(k,
           known_members(j, "session_create", {"seq", "dataset", "name", "from_bookmark", "tier"}));
    TC_TRY(seq, seq_field(j, false));
    SessionCreate m;
    m.seq = *seq;
    TC_TRY(d, string_member(j, "session_create", "dataset", 1, 256, m.seq));
    TC_TRY(n, string_member(j, "session_create", "name", 0, kMaxName, m.seq));
    TC_TRY(b, id_member(j, "session_create", "from_bookmark", m.seq));
    TC_TRY(t, tier_member(j, "session_create", m.seq));
    if (!*d && !*b) {
        return fail(ErrorCode::bad_field,
                    "session_create needs a dataset, or from_bookmark to fork a bookmark", m.seq,
                    "dataset");
    }
    m.dataset = d->value_or("");
    m.name = n->value_or("");
    if (*b)
        m.from_bookmark = static_cast<std::int64_t>(**b);
    m.tier = t->value_or(Tier::full);
    return m;
}

std::expected<ClientMessage, ProtocolError> decode_session_join(const json& j) {
    TC_TRY(k, known_members(j, "session_join", {"seq", "id", "tier"}));
    TC_TRY(seq, seq_field(j, false));
    SessionJoin m;
    m.seq = *seq;
    TC_TRY(id, string_member(j, "session_join", "id", 1, 64, m.seq));
    if (!*id)
        return fail(ErrorCode::bad_field, "session_join.id is required", m.seq, "id");
    TC_TRY(t, tier_member(j, "session_join", m.seq));
    m.id = **id;
    m.tier = t->value_or(Tier::full);
    return m;
}

std::expected<ClientMessage, ProtocolError> decode_session_leave(const json& j) {
    TC_TRY(k, known_members(j, "session_leave", {"seq"}));
    TC_TRY(seq, seq_field(j, false));
    return SessionLeave{*seq};
}

std::expected<ClientMessage, ProtocolError> decode_floor(const json& j) {
    TC_TRY(k, known_members(j, "floor", {"seq", "action", "participant"}));
    TC_TRY(seq, seq_field(j, false));
    FloorRequest m;
    m.seq = *seq;
    static constexpr std::pair<std::string_view, FloorAction> actions[] = {
        {"request", FloorAction::request}, {"cancel", FloorAction::cancel},
        {"release", FloorAction::release}, {"grant", FloorAction::grant},
        {"deny", FloorAction::deny},       {"take", FloorAction::take}};
    auto a = j.find("action");
    const auto* found = a != j.end() && a->is_string()
                            ? std::find_if(std::begin(actions), std::end(actions),
                                           [&](const auto& p) {
                                               return p.first == a->get_ref<const std::string&>();
                                           })
                            : std::end(actions);
    if (found == std::end(actions)) {
        return fail(ErrorCode::bad_field,
                    "floor.action must be request, cancel, release, grant, deny or take", m.seq,
                    "action");
    }
    m.action = found->second;
    TC_TRY(p, id_member(j, "floor", "participant", m.seq));
    m.participant = *p;
    const bool needs = m.action == FloorAction::grant || m.action == FloorAction::deny;
    if (needs && !m.participant) {
        return fail(ErrorCode::bad_field,
                    fmt::format("floor.{} needs participant (an id from the participant list)",
                                found->first),
                    m.seq, "participant");
    }
    if (!needs && m.participant) {
        return fail(ErrorCode::bad_field,
                    fmt::format("floor.{} takes no participant", found->first), m.seq,
                    "participant");
    }
    return m;
}

std::expected<ClientMessage, ProtocolError> decode_view(const json& j) {
    TC_TRY(k, known_members(j, "view", {"seq", "follow", "tier", "lossless"}));
    TC_TRY(seq, seq_field(j, false));
    View m;
    m.seq = *seq;
    TC_TRY(f, bool_member(j, "view", "follow", m.seq));
    TC_TRY(t, tier_member(j, "view", m.seq));
    TC_TRY(l, bool_member(j, "view", "lossless", m.seq));
    m.follow = *f;
    m.tier = *t;
    m.lossless = *l;
    return m;
}

std::expected<ClientMessage, ProtocolError> decode_pointer(const json& j) {
    TC_TRY(k, known_members(j, "pointer", {"screen", "world", "label"}));
    TC_TRY(p, place_members(j, "pointer", std::nullopt));
    TC_TRY(l, string_member(j, "pointer", "label", 0, kMaxName, std::nullopt));
    return Pointer{*p, l->value_or("")};
}

std::expected<ClientMessage, ProtocolError> decode_annotate(const json& j) {
    TC_TRY(k, known_members(j, "annotate", {"seq", "screen", "world", "label"}));
    TC_TRY(seq, seq_field(j, false));
    TC_TRY(p, place_members(j, "annotate", *seq));
    if (!p->screen && !p->world)
        return fail(ErrorCode::bad_field, "annotate needs screen or world", *seq, "world");
    TC_TRY(l, string_member(j, "annotate", "label", 1, kMaxName, *seq));
    if (!*l)
        return fail(ErrorCode::bad_field, "annotate.label is required", *seq, "label");
    return Annotate{*seq, *p, **l};
}

std::expected<ClientMessage, ProtocolError> decode_annotation_remove(const json& j) {
    TC_TRY(k, known_members(j, "annotation_remove", {"seq", "id"}));
    TC_TRY(seq, seq_field(j, false));
    TC_TRY(id, id_member(j, "annotation_remove", "id", *seq));
    if (!*id)
        return fail(ErrorCode::bad_field, "annotation_remove.id is required", *seq, "id");
    return AnnotationRemove{*seq, **id};
}

std::expected<ClientMessage, ProtocolError> decode_bookmark_save(const json& j) {
    TC_TRY(k, known_members(j, "bookmark_save", {"seq", "name"}));
    TC_TRY(seq, seq_field(j, false));
    TC_TRY(n, string_member(j, "bookmark_save", "name", 1, kMaxName, *seq));
    if (!*n)
        return fail(ErrorCode::bad_field, "bookmark_save.name is required", *seq, "name");
    return BookmarkSave{*seq, **n};
}

std::expected<ClientMessage, ProtocolError> decode_bookmark_list(const json& j) {
    TC_TRY(k, known_members(j, "bookmark_list", {"seq", "session", "dataset"}));
    TC_TRY(seq, seq_field(j, false));
    TC_TRY(s, string_member(j, "bookmark_list", "session", 1, 64, *seq));
    TC_TRY(d, string_member(j, "bookmark_list", "dataset", 1, 256, *seq));
    return BookmarkList{*seq, *s, *d};
}

std::expected<ClientMessage, ProtocolError> decode_bookmark_restore(const json& j) {
    TC_TRY(k, known_members(j, "bookmark_restore", {"seq", "id"}));
    TC_TRY(seq, seq_field(j, false));
    TC_TRY(id, id_member(j, "bookmark_restore", "id", *seq));
    if (!*id)
        return fail(ErrorCode::bad_field, "bookmark_restore.id is required", *seq, "id");
    return BookmarkRestore{*seq, static_cast<std::int64_t>(**id)};
}

#undef TC_TRY

json vec(const glm::vec3& v) {
    return json::array({v.x, v.y, v.z});
}

std::expected<glm::vec3, std::string> vec_from(const json& j, const char* name) {
    auto it = j.find(name);
    if (it == j.end() || !it->is_array() || it->size() != 3) {
        return std::unexpected(fmt::format("{} must be an array of 3 numbers", name));
    }
    glm::vec3 v;
    for (int i = 0; i < 3; ++i) {
        const auto& c = (*it)[static_cast<size_t>(i)];
        if (!c.is_number())
            return std::unexpected(fmt::format("{} must hold numbers", name));
        // A double beyond the float range has no float value (the conversion is undefined).
        const double d = c.get<double>();
        if (!std::isfinite(d) || std::abs(d) > static_cast<double>(FLT_MAX))
            return std::unexpected(fmt::format("{} must hold finite numbers in float range", name));
        v[i] = static_cast<float>(d);
    }
    return v;
}

std::optional<int> int_from(const json& v) {
    return integer_from<int>(v);
}

json session_message_json(const SessionCreate& m) {
    json j{{"type", "session_create"}, {"tier", to_string(m.tier)}};
    if (!m.dataset.empty())
        j["dataset"] = m.dataset;
    if (!m.name.empty())
        j["name"] = m.name;
    if (m.from_bookmark)
        j["from_bookmark"] = *m.from_bookmark;
    return j;
}
json session_message_json(const SessionJoin& m) {
    return json{{"type", "session_join"}, {"id", m.id}, {"tier", to_string(m.tier)}};
}
json session_message_json(const SessionLeave&) {
    return json{{"type", "session_leave"}};
}
json session_message_json(const FloorRequest& m) {
    json j{{"type", "floor"}, {"action", to_string(m.action)}};
    if (m.participant)
        j["participant"] = *m.participant;
    return j;
}
json session_message_json(const View& m) {
    json j{{"type", "view"}};
    if (m.follow)
        j["follow"] = *m.follow;
    if (m.tier)
        j["tier"] = to_string(*m.tier);
    if (m.lossless)
        j["lossless"] = *m.lossless;
    return j;
}
json session_message_json(const Pointer& m) {
    json j = place_json(m.place);
    j["type"] = "pointer";
    if (!m.label.empty())
        j["label"] = m.label;
    return j;
}
json session_message_json(const Annotate& m) {
    json j = place_json(m.place);
    j["type"] = "annotate";
    j["label"] = m.label;
    return j;
}
json session_message_json(const AnnotationRemove& m) {
    return json{{"type", "annotation_remove"}, {"id", m.id}};
}
json session_message_json(const BookmarkSave& m) {
    return json{{"type", "bookmark_save"}, {"name", m.name}};
}
json session_message_json(const BookmarkList& m) {
    json j{{"type", "bookmark_list"}};
    if (m.session)
        j["session"] = *m.session;
    if (m.dataset)
        j["dataset"] = *m.dataset;
    return j;
}
json session_message_json(const BookmarkRestore& m) {
    return json{{"type", "bookmark_restore"}, {"id", m.id}};
}

}  // namespace

std::string_view to_string(Tier t) {
    switch (t) {
        case Tier::full:
            return "full";
        case Tier::low:
            return "low";
        case Tier::small:
            return "small";
    }
    return "full";
}

std::optional<Tier> tier_from_string(std::string_view s) {
    if (s == "full")
        return Tier::full;
    if (s == "low")
        return Tier::low;
    if (s == "small")
        return Tier::small;
    return std::nullopt;
}

std::string_view to_string(FloorAction a) {
    switch (a) {
        case FloorAction::request:
            return "request";
        case FloorAction::cancel:
            return "cancel";
        case FloorAction::release:
            return "release";
        case FloorAction::grant:
            return "grant";
        case FloorAction::deny:
            return "deny";
        case FloorAction::take:
            return "take";
    }
    return "request";
}

std::string_view to_string(ErrorCode code) {
    switch (code) {
#define TC_X(name, fatal, text) \
    case ErrorCode::name:       \
        return #name;
        TC_PROTOCOL_ERRORS(TC_X)
#undef TC_X
    }
    return "internal";
}

std::optional<ErrorCode> error_code_from_string(std::string_view s) {
#define TC_X(name, fatal, text) \
    if (s == #name)             \
        return ErrorCode::name;
    TC_PROTOCOL_ERRORS(TC_X)
#undef TC_X
    return std::nullopt;
}

bool is_fatal(ErrorCode code) {
    switch (code) {
#define TC_X(name, fatal, text) \
    case ErrorCode::name:       \
        return fatal;
        TC_PROTOCOL_ERRORS(TC_X)
#undef TC_X
    }
    return false;
}

std::uint16_t close_code_for(ErrorCode code) {
    switch (code) {
        case ErrorCode::unauthorized:
            return close_code::unauthorized;
        case ErrorCode::timeout:
            return close_code::timeout;
        case ErrorCode::flood:
            return close_code::policy;
        case ErrorCode::not_reading:
            return close_code::not_reading;
        default:
            return close_code::internal;
    }
}

std::string_view to_string(Level l) {
    switch (l) {
        case Level::interactive:
            return "interactive";
        case Level::full:
            return "full";
        case Level::lossless:
            return "lossless";
    }
    return "full";
}

std::optional<Level> level_from_string(std::string_view s) {
    if (s == "interactive")
        return Level::interactive;
    if (s == "full")
        return Level::full;
    if (s == "lossless")
        return Level::lossless;
    return std::nullopt;
}

std::string_view to_string(Encoding e) {
    return e == Encoding::jpeg ? "jpeg" : "png";
}

std::optional<Encoding> encoding_from_string(std::string_view s) {
    if (s == "png")
        return Encoding::png;
    if (s == "jpeg" || s == "jpg")
        return Encoding::jpeg;
    return std::nullopt;
}

int json_nesting_depth(std::string_view text) {
    int depth = 0, deepest = 0;
    bool in_string = false, escaped = false;
    for (const char c : text) {
        if (in_string) {
            if (escaped) {
                escaped = false;
            } else if (c == '\\') {
                escaped = true;
            } else if (c == '"') {
                in_string = false;
            }
        } else if (c == '"') {
            in_string = true;
        } else if (c == '{' || c == '[') {
            deepest = std::max(deepest, ++depth);
        } else if (c == '}' || c == ']') {
            --depth;
        }
    }
    return deepest;
}

std::expected<ClientMessage, ProtocolError> parse_client_message(std::string_view text) {
    // Copying and merging JSON recurses; refuse pathological nesting before parsing.
    if (json_nesting_depth(text) > kMaxJsonDepth) {
        return fail(ErrorCode::bad_json,
                    fmt::format("the message nests deeper than {} levels", kMaxJsonDepth));
    }
    // JSON text never holds a raw NUL; the parser would stop at one and ignore what follows.
    if (text.find('\0') != std::string_view::npos) {
        return fail(ErrorCode::bad_json, "the message holds a NUL byte: it is not valid JSON");
    }
    json j = json::parse(text, nullptr, /*allow_exceptions=*/false);
    if (j.is_discarded()) {
        return fail(ErrorCode::bad_json, "the message is not valid JSON");
    }
    if (!j.is_object()) {
        return fail(ErrorCode::bad_message, "a message must be a JSON object");
    }
    auto t = j.find("type");
    if (t == j.end() || !t->is_string()) {
        return fail(ErrorCode::bad_message, "a message needs a string field \"type\"",
                    optional_seq(j), "type");
    }
    const auto& type = t->get_ref<const std::string&>();
#define TC_X(name, msg_type)     \
    if (type == #name) {         \
        return decode_##name(j); \
    }
    TC_CLIENT_MESSAGES(TC_X)
#undef TC_X
    return fail(ErrorCode::unknown_type, fmt::format("unknown message type \"{}\"", type),
                optional_seq(j), "type");
}

std::optional<std::uint64_t> seq_of(const ClientMessage& message) {
    return seq_in(message);
}

std::string_view type_name(const ClientMessage& message) {
    static constexpr std::string_view names[] = {
#define TC_X(name, type) #name,
        TC_CLIENT_MESSAGES(TC_X)
#undef TC_X
            "none"};
    return names[message.index()];
}

json to_json(const ClientMessage& message) {
    return std::visit(
        [](const auto& m) -> json {
            using T = std::decay_t<decltype(m)>;
            if constexpr (std::is_same_v<T, Hello>) {
                json j{{"type", "hello"}, {"protocol", m.protocol}, {"client", m.client}};
                if (m.token)
                    j["token"] = *m.token;
                if (m.accept) {
                    j["accept"] = json::array();
                    for (auto e : *m.accept)
                        j["accept"].push_back(to_string(e));
                }
                return j;
            } else if constexpr (std::is_same_v<T, Load>) {
                json j{{"type", "load"}, {"dataset", m.dataset}};
                if (m.seq)
                    j["seq"] = *m.seq;
                if (m.progress)
                    j["progress"] = true;
                return j;
            } else if constexpr (std::is_same_v<T, Update>) {
                return json{{"type", "update"}, {"seq", m.seq}, {"scene", m.scene}};
            } else if constexpr (std::is_same_v<T, Render>) {
                json j{{"type", "render"}};
                if (m.level)
                    j["level"] = to_string(*m.level);
                if (m.encoding)
                    j["encoding"] = to_string(*m.encoding);
                if (m.quality)
                    j["quality"] = *m.quality;
                if (m.seq)
                    j["seq"] = *m.seq;
                return j;
            } else if constexpr (std::is_same_v<T, Stream>) {
                json j{{"type", "stream"}, {"enabled", m.enabled}, {"lossless", m.lossless}};
                if (m.seq)
                    j["seq"] = *m.seq;
                return j;
            } else if constexpr (std::is_same_v<T, Ack>) {
                return json{{"type", "ack"}, {"frame", m.frame}};
            } else if constexpr (std::is_same_v<T, std::monostate>) {
                return json::object();
            } else {
                json j = session_message_json(m);
                if constexpr (requires { m.seq; }) {
                    if (m.seq)
                        j["seq"] = *m.seq;
                }
                return j;
            }
        },
        message);
}
json to_json(const Welcome& w) {
    json ds = json::array();
    for (const auto& d : w.datasets) {
        ds.push_back({{"id", d.id}, {"title", d.title}});
    }
    const Capabilities& c = w.capabilities;
    json encodings = json::array();
    for (auto e : c.encodings)
        encodings.push_back(to_string(e));
    json caps{{"encodings", encodings},
              {"max_viewport", {c.max_viewport, c.max_viewport}},
              {"features", c.features},
              {"limits",
               {{"max_message_bytes", c.max_message_bytes},
                {"max_frames_in_flight", c.max_frames_in_flight},
                {"max_renders_in_flight", c.max_renders_in_flight},
                {"rate_per_s", c.rate_per_s},
                {"rate_burst", c.rate_burst},
                {"idle_timeout_s", c.idle_timeout_s}}},
              {"ladder",
               {{"settle_ms", c.settle_ms},
                {"interactive_preset", c.interactive_preset},
                {"interactive_jpeg_quality", c.interactive_jpeg_quality},
                {"interactive_subsampling", c.interactive_subsampled ? "4:2:0" : "4:4:4"},
                {"full_jpeg_quality", c.full_jpeg_quality}}}};
    return json{{"type", "welcome"},
                {"protocol", w.protocol},
                {"server", w.server},
                {"renderer", w.renderer},
                {"gl_version", w.gl_version},
                {"datasets", ds},
                {"user", w.user},
                {"role", w.role},
                {"capabilities", caps}};
}

json to_json(const Shutdown& s) {
    return json{{"type", "shutdown"}, {"reason", s.reason}, {"close_in_ms", s.close_in_ms}};
}

json to_json(const Loaded& l) {
    json j{{"type", "loaded"},
           {"dataset", l.id},
           {"title", l.title},
           {"bounds", {{"min", vec(l.bounds_min)}, {"max", vec(l.bounds_max)}}},
           {"dims", l.dims},
           {"spacing_mm", vec(l.spacing_mm)},
           {"default_camera", camera_to_json(l.default_camera)},
           {"warnings", l.warnings},
           {"non_finite_voxels", l.non_finite_voxels},
           {"midsagittal_x_mm", l.midsagittal_x_mm},
           {"memory", {{"cpu_bytes", l.cpu_bytes}, {"gpu_bytes", l.gpu_bytes}}}};
    if (l.mri_dims)
        j["mri"] = {{"dims", *l.mri_dims}};
    if (l.seq)
        j["seq"] = *l.seq;
    return j;
}

json to_json(const Progress& p) {
    json j{
        {"type", "progress"}, {"dataset", p.dataset}, {"stage", p.stage}, {"fraction", p.fraction}};
    if (p.seq)
        j["seq"] = *p.seq;
    return j;
}

std::string truncate_utf8(std::string_view text, std::size_t max_bytes) {
    if (text.size() <= max_bytes)
        return std::string(text);
    constexpr std::string_view ellipsis = "\u2026";  // 3 bytes
    std::size_t keep = max_bytes > ellipsis.size() ? max_bytes - ellipsis.size() : 0;
    // Back up to the start of a code point (continuation bytes are 10xxxxxx).
    while (keep > 0 && (static_cast<unsigned char>(text[keep]) & 0xC0) == 0x80)
        --keep;
    std::string out(text.substr(0, keep));
    out += ellipsis;
    return out;
}

json to_json(const ProtocolError& e) {
    // Messages and fields may quote what the client sent: never more than a bounded echo.
    json j{{"type", "error"},
           {"code", to_string(e.code)},
           {"message", truncate_utf8(e.message, kMaxErrorMessageBytes)},
           {"fatal", e.fatal()}};
    if (e.seq)
        j["seq"] = *e.seq;
    if (!e.field.empty())
        j["field"] = truncate_utf8(e.field, kMaxErrorFieldBytes);
    return j;
}

namespace {
std::expected<Welcome, std::string> welcome_from_json_unchecked(const json& j) {
    if (!j.is_object() || j.value("type", "") != "welcome") {
        return std::unexpected("not a welcome message");
    }
    Welcome w;
    w.protocol = integer_or(j, "protocol", 0, "welcome");
    w.server = j.value("server", "");
    w.renderer = j.value("renderer", "");
    w.gl_version = j.value("gl_version", "");
    w.user = j.value("user", "");
    w.role = j.value("role", "");
    if (auto c = j.find("capabilities"); c != j.end() && c->is_object()) {
        Capabilities& caps = w.capabilities;
        caps.encodings.clear();
        if (auto e = c->find("encodings"); e != c->end() && e->is_array()) {
            for (const auto& x : *e) {
                if (auto enc =
                        x.is_string() ? encoding_from_string(x.get<std::string>()) : std::nullopt)
                    caps.encodings.push_back(*enc);
            }
        }
        if (auto m = c->find("max_viewport"); m != c->end() && m->is_array() && !m->empty()) {
            auto v = int_from((*m)[0]);
            if (!v)
                return std::unexpected("welcome.capabilities.max_viewport must hold integers");
            caps.max_viewport = *v;
        }
        if (auto f = c->find("features"); f != c->end() && f->is_array())
            caps.features = f->get<std::vector<std::string>>();
        if (auto l = c->find("limits"); l != c->end() && l->is_object()) {
            constexpr std::string_view where = "welcome.capabilities.limits";
            caps.max_message_bytes =
                integer_or(*l, "max_message_bytes", caps.max_message_bytes, where);
            caps.max_frames_in_flight =
                integer_or(*l, "max_frames_in_flight", caps.max_frames_in_flight, where);
            caps.max_renders_in_flight =
                integer_or(*l, "max_renders_in_flight", caps.max_renders_in_flight, where);
            caps.rate_per_s = l->value("rate_per_s", caps.rate_per_s);
            caps.rate_burst = l->value("rate_burst", caps.rate_burst);
            caps.idle_timeout_s = l->value("idle_timeout_s", caps.idle_timeout_s);
        }
        if (auto l = c->find("ladder"); l != c->end() && l->is_object()) {
            constexpr std::string_view where = "welcome.capabilities.ladder";
            caps.settle_ms = integer_or(*l, "settle_ms", caps.settle_ms, where);
            caps.interactive_preset = l->value("interactive_preset", caps.interactive_preset);
            caps.interactive_jpeg_quality =
                integer_or(*l, "interactive_jpeg_quality", caps.interactive_jpeg_quality, where);
            caps.interactive_subsampled = l->value("interactive_subsampling", "") == "4:2:0";
            caps.full_jpeg_quality =
                integer_or(*l, "full_jpeg_quality", caps.full_jpeg_quality, where);
        }
    }
    if (auto d = j.find("datasets"); d != j.end() && d->is_array()) {
        for (const auto& e : *d) {
            if (e.is_object())
                w.datasets.push_back({e.value("id", ""), e.value("title", "")});
        }
    }
    return w;
}
}  // namespace

std::expected<Welcome, std::string> welcome_from_json(const json& j) {
    return guarded(welcome_from_json_unchecked, j);
}

namespace {
std::expected<Loaded, std::string> loaded_from_json_unchecked(const json& j) {
    if (!j.is_object() || j.value("type", "") != "loaded") {
        return std::unexpected("not a loaded message");
    }
    Loaded l;
    l.id = j.value("dataset", "");
    l.title = j.value("title", "");
    auto b = j.find("bounds");
    if (b == j.end() || !b->is_object())
        return std::unexpected("loaded.bounds missing");
    auto mn = vec_from(*b, "min");
    auto mx = vec_from(*b, "max");
    if (!mn || !mx)
        return std::unexpected("loaded.bounds malformed");
    l.bounds_min = *mn;
    l.bounds_max = *mx;
    if (auto d = j.find("dims"); d != j.end() && d->is_array() && d->size() == 3) {
        for (size_t i = 0; i < 3; ++i) {
            auto v = int_from((*d)[i]);
            if (!v)
                return std::unexpected("loaded.dims must hold integers");
            l.dims[i] = *v;
        }
    }
    if (auto sp = vec_from(j, "spacing_mm"))
        l.spacing_mm = *sp;
    if (auto c = j.find("default_camera"); c != j.end()) {
        json doc{{"camera", *c}};
        auto s = scene_from_json(doc);
        if (!s)
            return std::unexpected("loaded.default_camera: " + s.error().message);
        l.default_camera = *s->camera;
    }
    l.seq = optional_seq(j);
    if (auto w = j.find("warnings"); w != j.end() && w->is_array()) {
        for (const auto& x : *w) {
            if (x.is_string())
                l.warnings.push_back(x.get<std::string>());
        }
    }
    l.non_finite_voxels = integer_or(j, "non_finite_voxels", std::uint64_t{0}, "loaded");
    l.midsagittal_x_mm = j.value("midsagittal_x_mm", 0.0);
    if (auto m = j.find("memory"); m != j.end() && m->is_object()) {
        l.cpu_bytes = integer_or(*m, "cpu_bytes", std::uint64_t{0}, "loaded.memory");
        l.gpu_bytes = integer_or(*m, "gpu_bytes", std::uint64_t{0}, "loaded.memory");
    }
    if (auto m = j.find("mri"); m != j.end() && m->is_object()) {
        if (auto d = m->find("dims"); d != m->end() && d->is_array() && d->size() == 3) {
            std::array<int, 3> dims{};
            for (size_t i = 0; i < 3; ++i) {
                auto v = int_from((*d)[i]);
                if (!v)
                    return std::unexpected("loaded.mri.dims must hold integers");
                dims[i] = *v;
            }
            l.mri_dims = dims;
        }
    }
    return l;
}
}  // namespace

std::expected<Loaded, std::string> loaded_from_json(const json& j) {
    return guarded(loaded_from_json_unchecked, j);
}

namespace {
std::expected<Progress, std::string> progress_from_json_unchecked(const json& j) {
    if (!j.is_object() || j.value("type", "") != "progress") {
        return std::unexpected("not a progress message");
    }
    Progress p;
    p.dataset = j.value("dataset", "");
    p.stage = j.value("stage", "");
    p.fraction = j.value("fraction", 0.0);
    p.seq = optional_seq(j);
    return p;
}
}  // namespace

std::expected<Progress, std::string> progress_from_json(const json& j) {
    return guarded(progress_from_json_unchecked, j);
}

namespace {
std::expected<ProtocolError, std::string> error_from_json_unchecked(const json& j) {
    if (!j.is_object() || j.value("type", "") != "error") {
        return std::unexpected("not an error message");
    }
    ProtocolError e;
    e.code = error_code_from_string(j.value("code", "internal")).value_or(ErrorCode::internal);
    e.message = j.value("message", "");
    e.seq = optional_seq(j);
    e.field = j.value("field", "");
    return e;
}
}  // namespace

std::expected<ProtocolError, std::string> error_from_json(const json& j) {
    return guarded(error_from_json_unchecked, j);
}

}  // namespace tc::protocol
