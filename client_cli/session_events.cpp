#include "session_events.hpp"

#include <fmt/format.h>

#include <algorithm>

namespace tc::cli {

using nlohmann::json;

namespace {

std::optional<std::uint64_t> id_of(const json& j, const char* key) {
    if (!j.is_object())
        return std::nullopt;
    auto it = j.find(key);
    if (it == j.end() || !it->is_number_integer() || it->get<std::int64_t>() < 0)
        return std::nullopt;
    return it->get<std::uint64_t>();
}

std::string str_of(const json& j, const char* key) {
    if (!j.is_object())
        return {};
    auto it = j.find(key);
    return it != j.end() && it->is_string() ? it->get<std::string>() : std::string();
}

bool bool_of(const json& j, const char* key, bool fallback) {
    if (!j.is_object())
        return fallback;
    auto it = j.find(key);
    return it != j.end() && it->is_boolean() ? it->get<bool>() : fallback;
}

std::string numbers(const json& a) {
    std::string s = "[";
    for (std::size_t i = 0; i < a.size(); ++i) {
        if (i)
            s += ", ";
        s += a[i].is_number() ? fmt::format("{:g}", a[i].get<double>()) : a[i].dump();
    }
    return s + "]";
}

/// " \"label\"" or "".
std::string label_of(const json& m) {
    const std::string l = str_of(m, "label");
    return l.empty() ? std::string() : fmt::format(" \"{}\"", l);
}

}  // namespace

std::string describe_place(const json& m) {
    if (!m.is_object())
        return {};
    if (auto s = m.find("screen"); s != m.end() && s->is_array())
        return numbers(*s) + " on screen";
    if (auto w = m.find("world"); w != m.end() && w->is_array())
        return numbers(*w) + " mm";
    return {};
}

SessionState::SessionState(const json& s)
    : id_(str_of(s, "id")),
      name_(str_of(s, "name")),
      dataset_(str_of(s, "dataset")),
      you_(id_of(s, "you").value_or(0)),
      state_seq_(id_of(s, "state_seq").value_or(0)) {
    if (auto p = s.find("participants"); p != s.end() && p->is_array()) {
        for (const auto& x : *p)
            take_participant(x);
    }
    if (auto f = s.find("floor"); f != s.end())
        take_floor(*f);
    if (auto sc = s.find("scene"); sc != s.end())
        take_camera(*sc);
    camera_changed = false;
}

void SessionState::take_floor(const json& floor) {
    holder_ = id_of(floor, "holder");
    requests_.clear();
    if (auto r = floor.find("requests"); floor.is_object() && r != floor.end() && r->is_array()) {
        for (const auto& x : *r) {
            if (x.is_number_integer() && x.get<std::int64_t>() > 0)
                requests_.push_back(x.get<std::uint64_t>());
        }
    }
}

void SessionState::take_participant(const json& p) {
    auto id = id_of(p, "id");
    if (!id)
        return;
    Participant& x = participants_[*id];
    x.user = str_of(p, "user");
    x.role = str_of(p, "role");
    x.present = bool_of(p, "present", true);
}

void SessionState::take_camera(const json& scene) {
    if (!scene.is_object())
        return;
    auto c = scene.find("camera");
    if (c == scene.end() || !c->is_object())
        return;
    auto s = protocol::scene_from_json(json{{"camera", *c}});
    if (s && s->camera) {
        camera_ = *s->camera;
        camera_changed = true;
    }
}

std::optional<std::uint64_t> SessionState::oldest_requester() const {
    for (auto r : requests_) {
        if (r != you_)
            return r;
    }
    return std::nullopt;
}

std::size_t SessionState::present() const {
    return static_cast<std::size_t>(
        std::ranges::count_if(participants_, [](const auto& p) { return p.second.present; }));
}

std::string SessionState::who(std::uint64_t id) const {
    if (id == you_)
        return fmt::format("you ({})", id);
    auto it = participants_.find(id);
    if (it == participants_.end() || it->second.user.empty())
        return fmt::format("participant {}", id);
    return fmt::format("{} ({})", it->second.user, id);
}

std::string SessionState::describe() const {
    return fmt::format("session {}{} on {}: you are {}; {} present; floor: {}", id_,
                       name_.empty() ? std::string() : fmt::format(" \"{}\"", name_), dataset_,
                       you_, present(), holder_ ? who(*holder_) : std::string("free"));
}

std::string SessionState::apply(const json& m) {
    if (!m.is_object())
        return {};
    const std::string type = str_of(m, "type");
    if (type == "participant") {
        const json& p = m.contains("participant") ? m["participant"] : json();
        take_participant(p);
        const std::string event = str_of(m, "event");
        const std::string w = who(id_of(p, "id").value_or(0));
        if (event == "joined")
            return fmt::format("participant joined: {}, {}, tier {}", w, str_of(p, "role"),
                               str_of(p, "tier"));
        if (event == "away")
            return fmt::format("participant away: {} (the connection dropped; the place is kept)",
                               w);
        if (event == "back")
            return fmt::format("participant back: {}", w);
        if (event == "left")
            return fmt::format("participant left: {}", w);
        if (event == "changed")
            return fmt::format("participant changed: {}: {}, tier {}, lossless {}", w,
                               bool_of(p, "following", true) ? "following" : "detached",
                               str_of(p, "tier"), bool_of(p, "lossless", false) ? "on" : "off");
        return fmt::format("participant {}: {}", event, w);
    }
    if (type == "floor_state") {
        const bool was = driving();
        if (auto f = m.find("floor"); f != m.end())
            take_floor(*f);
        const std::string event = str_of(m, "event");
        const auto by = id_of(m, "by"), from = id_of(m, "from"), to = id_of(m, "to"),
                   subject = id_of(m, "subject");
        auto name = [&](std::optional<std::uint64_t> id) {
            return id ? who(*id) : std::string("nobody");
        };
        std::string line;
        if (event == "requested")
            line = fmt::format("floor: {} asks for it (held by {})", name(subject ? subject : by),
                               name(holder_));
        else if (event == "granted")
            line = fmt::format("floor: granted to {}", name(to ? to : holder_));
        else if (event == "handed_over")
            line = fmt::format("floor: handed over from {} to {}", name(from), name(to));
        else if (event == "taken")
            line = fmt::format("floor: taken by {} from {}", name(to ? to : by), name(from));
        else if (event == "released")
            line = fmt::format("floor: released by {}", name(from ? from : by));
        else if (event == "cancelled")
            line = fmt::format("floor: {} withdrew its request", name(subject ? subject : by));
        else if (event == "denied")
            line = fmt::format("floor: the request of {} denied by {}", name(subject), name(by));
        else
            line = fmt::format("floor: {}", event);
        if (!was && driving())
            line += " (you have the floor)";
        else if (was && !driving())
            line += " (you no longer have the floor)";
        return line;
    }
    if (type == "scene") {
        if (auto s = id_of(m, "state_seq"))
            state_seq_ = std::max(state_seq_, *s);
        const std::string by = who(id_of(m, "by").value_or(0));
        if (auto r = id_of(m, "restored")) {
            if (auto sc = m.find("scene"); sc != m.end())
                take_camera(*sc);
            return fmt::format("scene: bookmark {} restored by {}, state seq {}", *r, by,
                               state_seq_);
        }
        std::string what;
        if (auto p = m.find("patch"); p != m.end() && p->is_object()) {
            take_camera(*p);
            for (const auto& [k, v] : p->items())
                what += (what.empty() ? "" : ", ") + k;
        }
        return fmt::format("scene: state seq {} by {}: {}", state_seq_, by,
                           what.empty() ? std::string("-") : what);
    }
    if (type == "pointer") {
        const std::string w = who(id_of(m, "from").value_or(0));
        if (!bool_of(m, "visible", true) || describe_place(m).empty())
            return fmt::format("pointer: {} hidden", w);
        return fmt::format("pointer: {} at {}{}", w, describe_place(m), label_of(m));
    }
    if (type == "annotation") {
        return fmt::format("annotation {} by {} at {}{}", id_of(m, "id").value_or(0),
                           who(id_of(m, "by").value_or(0)), describe_place(m), label_of(m));
    }
    if (type == "annotation_removed") {
        return fmt::format("annotation {} removed by {}", id_of(m, "id").value_or(0),
                           who(id_of(m, "by").value_or(0)));
    }
    if (type == "bookmark") {
        const json& b = m.contains("bookmark") ? m["bookmark"] : json();
        return fmt::format("bookmark {} saved: \"{}\" by {}", id_of(b, "id").value_or(0),
                           str_of(b, "name"), str_of(b, "created_by"));
    }
    if (type == "bookmarks") {
        const json& items = m.contains("items") ? m["items"] : json::array();
        std::string s = fmt::format("bookmarks: {}", items.is_array() ? items.size() : 0);
        if (items.is_array()) {
            for (const auto& b : items)
                s += fmt::format("\n  bookmark {}: \"{}\" by {} (session {})",
                                 id_of(b, "id").value_or(0), str_of(b, "name"),
                                 str_of(b, "created_by"), str_of(b, "session"));
        }
        return s;
    }
    if (type == "session_left") {
        left = true;
        return fmt::format("left session {}", id_);
    }
    return {};
}

}  // namespace tc::cli
