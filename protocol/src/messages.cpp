#include "tensorcast/protocol/messages.hpp"

#include <algorithm>

#include <fmt/format.h>

namespace tc::protocol {
namespace {

using nlohmann::json;

/// Runs a decoder of a server reply; a field of the wrong type (a json exception) becomes an
/// error instead of taking the client down.
template <class T>
std::expected<T, std::string> guarded(std::expected<T, std::string> (*decode)(const json&),
                                      const json& j) {
    try {
        return decode(j);
    } catch (const json::exception& e) {
        return std::unexpected(std::string("malformed reply: ") + e.what());
    }
}

std::unexpected<ProtocolError> fail(ErrorCode code, std::string message,
                                    std::optional<std::uint64_t> seq = std::nullopt,
                                    std::string field = {}) {
    return std::unexpected(ProtocolError{code, std::move(message), seq, std::move(field)});
}

std::optional<std::uint64_t> optional_seq(const json& j) {
    auto it = j.find("seq");
    if (it != j.end() && it->is_number_unsigned()) {
        return it->get<std::uint64_t>();
    }
    if (it != j.end() && it->is_number_integer() && it->get<std::int64_t>() >= 0) {
        return static_cast<std::uint64_t>(it->get<std::int64_t>());
    }
    return std::nullopt;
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

std::expected<ClientMessage, ProtocolError> decode_hello(const json& j) {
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
    }
    if (auto t = j.find("token"); t != j.end() && !t->is_null()) {
        if (!t->is_string()) {
            return fail(ErrorCode::bad_field, "hello.token must be a string", std::nullopt,
                        "token");
        }
        h.token = t->get<std::string>();
    }
    return h;
}

std::expected<ClientMessage, ProtocolError> decode_load(const json& j) {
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
    auto seq = seq_field(j, false);
    if (!seq)
        return std::unexpected(seq.error());
    Render r;
    r.seq = *seq;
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
        v[i] = c.get<float>();
    }
    return v;
}

}  // namespace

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

json to_json(const ClientMessage& message) {
    return std::visit(
        [](const auto& m) -> json {
            using T = std::decay_t<decltype(m)>;
            if constexpr (std::is_same_v<T, Hello>) {
                json j{{"type", "hello"}, {"protocol", m.protocol}, {"client", m.client}};
                if (m.token)
                    j["token"] = *m.token;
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
                json j{{"type", "render"},
                       {"encoding", to_string(m.encoding)},
                       {"quality", m.quality}};
                if (m.seq)
                    j["seq"] = *m.seq;
                return j;
            } else {
                return json::object();
            }
        },
        message);
}

json to_json(const Welcome& w) {
    json ds = json::array();
    for (const auto& d : w.datasets) {
        ds.push_back({{"id", d.id}, {"title", d.title}});
    }
    return json{{"type", "welcome"},      {"protocol", w.protocol},     {"server", w.server},
                {"renderer", w.renderer}, {"gl_version", w.gl_version}, {"datasets", ds}};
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

json to_json(const ProtocolError& e) {
    json j{{"type", "error"}, {"code", to_string(e.code)}, {"message", e.message}};
    if (e.seq)
        j["seq"] = *e.seq;
    if (!e.field.empty())
        j["field"] = e.field;
    return j;
}

namespace {
std::expected<Welcome, std::string> welcome_from_json_unchecked(const json& j) {
    if (!j.is_object() || j.value("type", "") != "welcome") {
        return std::unexpected("not a welcome message");
    }
    Welcome w;
    w.protocol = j.value("protocol", 0);
    w.server = j.value("server", "");
    w.renderer = j.value("renderer", "");
    w.gl_version = j.value("gl_version", "");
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
        for (size_t i = 0; i < 3; ++i)
            l.dims[i] = (*d)[i].get<int>();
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
    l.non_finite_voxels = j.value("non_finite_voxels", std::uint64_t{0});
    l.midsagittal_x_mm = j.value("midsagittal_x_mm", 0.0);
    if (auto m = j.find("memory"); m != j.end() && m->is_object()) {
        l.cpu_bytes = m->value("cpu_bytes", std::uint64_t{0});
        l.gpu_bytes = m->value("gpu_bytes", std::uint64_t{0});
    }
    if (auto m = j.find("mri"); m != j.end() && m->is_object()) {
        if (auto d = m->find("dims"); d != m->end() && d->is_array() && d->size() == 3) {
            std::array<int, 3> dims{};
            for (size_t i = 0; i < 3; ++i)
                dims[i] = (*d)[i].get<int>();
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
    const std::string code = j.value("code", "internal");
#define TC_X(name, fatal, text) \
    if (code == #name)          \
        e.code = ErrorCode::name;
    TC_PROTOCOL_ERRORS(TC_X)
#undef TC_X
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
