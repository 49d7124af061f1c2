#include "session_events.hpp"

#include <fmt/format.h>

#include <algorithm>

namespace tc::cli {

using nlohmann::json;

namespace {

std::string numbers(const auto& a) {
    std::string s = "[";
    for (std::size_t i = 0; i < a.size(); ++i)
        s += fmt::format("{}{:g}", i ? ", " : "", a[i]);
    return s + "]";
}

/// " \"label\"" or "".
std::string quoted(const std::string& label) {
    return label.empty() ? std::string() : fmt::format(" \"{}\"", label);
}

}  // namespace

std::string describe_place(const protocol::Place& place) {
    if (place.screen)
        return numbers(*place.screen) + " on screen";
    if (place.world)
        return numbers(*place.world) + " mm";
    return {};
}

SessionState::SessionState(const protocol::SessionDescription& s)
    : id_(s.id), name_(s.name), dataset_(s.dataset), you_(s.you), state_seq_(s.state_seq) {
    for (const auto& p : s.participants)
        take_participant(p);
    take_floor(s.floor);
    take_camera(s.scene);
    camera_changed = false;
}

void SessionState::take_floor(const protocol::FloorStatus& floor) {
    holder_ = floor.holder;
    requests_ = floor.requests;
}

void SessionState::take_participant(const protocol::ParticipantInfo& p) {
    Participant& x = participants_[p.id];
    x.user = p.user;
    x.role = p.role;
    x.present = p.present;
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

std::string SessionState::apply(const protocol::ServerMessage& m) {
    return std::visit(
        [this](const auto& x) -> std::string {
            if constexpr (requires { this->tell(x); })
                return tell(x);
            else
                return {};  // not a session event
        },
        m);
}

std::string SessionState::tell(const protocol::ParticipantEvent& m) {
    using protocol::ParticipantChange;
    const protocol::ParticipantInfo& p = m.participant;
    take_participant(p);
    const std::string w = who(p.id);
    switch (m.event) {
        case ParticipantChange::joined:
            return fmt::format("participant joined: {}, {}, tier {}", w, p.role,
                               protocol::to_string(p.tier));
        case ParticipantChange::away:
            return fmt::format("participant away: {} (the connection dropped; the place is kept)",
                               w);
        case ParticipantChange::back:
            return fmt::format("participant back: {}", w);
        case ParticipantChange::left:
            return fmt::format("participant left: {}", w);
        case ParticipantChange::changed:
            return fmt::format("participant changed: {}: {}, tier {}, lossless {}", w,
                               p.following ? "following" : "detached", protocol::to_string(p.tier),
                               p.lossless ? "on" : "off");
    }
    return fmt::format("participant {}: {}", protocol::to_string(m.event), w);
}

std::string SessionState::tell(const protocol::FloorState& m) {
    using protocol::FloorEvent;
    const bool was = driving();
    take_floor(m.floor);
    auto name = [&](std::optional<std::uint64_t> id) {
        return id ? who(*id) : std::string("nobody");
    };
    const std::optional<std::uint64_t> by = m.by;
    std::string line;
    switch (m.event) {
        case FloorEvent::requested:
            line = fmt::format("floor: {} asks for it (held by {})",
                               name(m.subject ? m.subject : by), name(holder_));
            break;
        case FloorEvent::granted:
            line = fmt::format("floor: granted to {}", name(m.to ? m.to : holder_));
            break;
        case FloorEvent::handed_over:
            line = fmt::format("floor: handed over from {} to {}", name(m.from), name(m.to));
            break;
        case FloorEvent::taken:
            line = fmt::format("floor: taken by {} from {}", name(m.to ? m.to : by), name(m.from));
            break;
        case FloorEvent::released:
            line = fmt::format("floor: released by {}", name(m.from ? m.from : by));
            break;
        case FloorEvent::cancelled:
            line = fmt::format("floor: {} withdrew its request", name(m.subject ? m.subject : by));
            break;
        case FloorEvent::denied:
            line = fmt::format("floor: the request of {} denied by {}", name(m.subject), name(by));
            break;
    }
    if (!was && driving())
        line += " (you have the floor)";
    else if (was && !driving())
        line += " (you no longer have the floor)";
    return line;
}

std::string SessionState::tell(const protocol::SceneChange& m) {
    state_seq_ = std::max(state_seq_, m.state_seq);
    const std::string by = who(m.by);
    if (m.restored) {
        if (m.scene)
            take_camera(*m.scene);
        return fmt::format("scene: bookmark {} restored by {}, state seq {}", *m.restored, by,
                           state_seq_);
    }
    std::string what;
    if (m.patch && m.patch->is_object()) {
        take_camera(*m.patch);
        for (const auto& [k, v] : m.patch->items())
            what += (what.empty() ? "" : ", ") + k;
    }
    return fmt::format("scene: state seq {} by {}: {}", state_seq_, by,
                       what.empty() ? std::string("-") : what);
}

std::string SessionState::tell(const protocol::PointerEvent& m) {
    const std::string w = who(m.from);
    if (!m.visible || describe_place(m.place).empty())
        return fmt::format("pointer: {} hidden", w);
    return fmt::format("pointer: {} at {}{}", w, describe_place(m.place), quoted(m.label));
}

std::string SessionState::tell(const protocol::AnnotationEvent& m) {
    const protocol::AnnotationItem& a = m.annotation;
    return fmt::format("annotation {} by {} at {}{}", a.id, who(a.by), describe_place(a.place),
                       quoted(a.label));
}

std::string SessionState::tell(const protocol::AnnotationRemoved& m) {
    return fmt::format("annotation {} removed by {}", m.id, who(m.by));
}

std::string SessionState::tell(const protocol::BookmarkSaved& m) {
    return fmt::format("bookmark {} saved: \"{}\" by {}", m.bookmark.id, m.bookmark.name,
                       m.bookmark.created_by);
}

std::string SessionState::tell(const protocol::BookmarkListing& m) {
    std::string s = fmt::format("bookmarks: {}", m.items.size());
    for (const auto& b : m.items)
        s += fmt::format("\n  bookmark {}: \"{}\" by {} (session {})", b.id, b.name, b.created_by,
                         b.session);
    return s;
}

std::string SessionState::tell(const protocol::SessionLeft&) {
    left = true;
    return fmt::format("left session {}", id_);
}

}  // namespace tc::cli
