#include "net/review.hpp"

#include <fmt/format.h>
#include <openssl/rand.h>
#include <algorithm>
#include <random>

#include "core/log.hpp"
#include "net/bookmarks.hpp"

namespace tc {

using nlohmann::json;
using Clock = std::chrono::steady_clock;
using protocol::ErrorCode;
using protocol::ProtocolError;
using protocol::Tier;

namespace {

std::unexpected<ProtocolError> refuse(ErrorCode code, std::string message,
                                      std::optional<std::uint64_t> seq, std::string field = {}) {
    return std::unexpected(ProtocolError{code, std::move(message), seq, std::move(field)});
}

std::shared_ptr<const std::string> text_of(const json& j) {
    // Replace, not throw, on invalid UTF-8 (a message may quote bytes from a file or a client).
    return std::make_shared<const std::string>(
        j.dump(-1, ' ', false, nlohmann::json::error_handler_t::replace));
}

std::size_t tier_index(Tier t) {
    return static_cast<std::size_t>(t);
}

std::int64_t unix_ms_now() {
    return std::chrono::duration_cast<std::chrono::milliseconds>(
               std::chrono::system_clock::now().time_since_epoch())
        .count();
}

}  // namespace

protocol::BookmarkItem bookmark_item(const Bookmark& b) {
    return {b.id, b.session, b.dataset, b.name, b.created_by, b.created_at_ms};
}

std::shared_ptr<Review> Review::create(Origin origin, ReviewSettings settings, Deps deps) {
    auto r = std::shared_ptr<Review>(
        new Review(std::move(origin), std::move(settings), std::move(deps)));
    std::lock_guard lock(r->mutex_);
    r->ladder_.changed(std::nullopt);  // the first state (version 1), not yet shown
    r->latest_->set(r->snapshot_locked(), std::nullopt);
    return r;
}

Review::Review(Origin o, ReviewSettings settings, Deps deps)
    : id_(std::move(o.id)),
      name_(std::move(o.name)),
      dataset_id_(o.dataset ? o.dataset->id : std::string()),
      created_by_(std::move(o.created_by)),
      from_bookmark_(o.from_bookmark),
      settings_(std::move(settings)),
      deps_(std::move(deps)),
      dataset_(std::move(o.dataset)),
      doc_(std::move(o.doc)),
      scene_(std::move(o.scene)),
      settle_timer_(deps_.executor),
      grace_timer_(deps_.executor) {}

Review::~Review() = default;

// ---- participants ----------------------------------------------------------------------------

Review::Participant* Review::find_locked(ParticipantId id) {
    for (auto& p : participants_) {
        if (p.id == id)
            return &p;
    }
    return nullptr;
}

protocol::ParticipantInfo Review::participant_info(const Participant& p) const {
    return {p.id,         p.who.user, std::string(to_string(p.who.role)),
            p.who.client, p.present,  p.following,
            p.tier,       p.lossless, floor_.holds(p.id)};
}

protocol::FloorStatus Review::floor_status() const {
    return {floor_.holder(), {floor_.requests().begin(), floor_.requests().end()}};
}

protocol::SessionDescription Review::state_locked(ParticipantId you, bool rejoined,
                                                  std::optional<std::uint64_t> seq) const {
    protocol::SessionDescription s;
    s.id = id_;
    s.name = name_;
    s.dataset = dataset_id_;
    s.created_by = created_by_;
    s.you = you;
    s.rejoined = rejoined;
    for (const auto& p : participants_)
        s.participants.push_back(participant_info(p));
    s.floor = floor_status();
    s.scene = doc_;
    s.state_seq = state_seq_;
    s.annotations = annotations_;
    s.limits = {settings_.max_participants,
                static_cast<double>(settings_.rejoin_grace.count()) / 1000.0,
                deps_.detached ? deps_.detached->limit : 0};
    s.from_bookmark = from_bookmark_;
    s.seq = seq;
    return s;
}

void Review::broadcast_participant_locked(protocol::ParticipantChange event,
                                          const protocol::ParticipantInfo& p,
                                          ParticipantId except) const {
    broadcast_locked(protocol::to_json(protocol::ParticipantEvent{id_, event, p}), except);
}

void Review::send_to(const Participant& p, const std::shared_ptr<const std::string>& text,
                     std::uint64_t replaces) const {
    if (!p.present)
        return;
    if (auto m = p.member.lock())
        m->review_send(text, replaces);
}

void Review::broadcast_locked(const json& j, ParticipantId except, std::uint64_t replaces) const {
    const auto text = text_of(j);
    for (const auto& p : participants_) {
        if (p.id != except)
            send_to(p, text, replaces);
    }
}

void Review::broadcast_floor_locked(const std::vector<FloorChange>& changes) {
    for (const auto& c : changes) {
        broadcast_locked(protocol::to_json(
            protocol::FloorState{id_, c.event, c.by, c.from, c.to, c.subject, floor_status()}));
    }
}

std::expected<Review::Joined, ProtocolError> Review::join(
    const std::shared_ptr<ReviewMember>& member, const Who& who, Tier tier, bool creator,
    std::optional<std::uint64_t> seq) {
    Lock lock(mutex_);
    if (closed_)
        return refuse(ErrorCode::unknown_session, fmt::format("session {} has closed", id_), seq);
    // A place kept for this user (it vanished within the grace period) is given back.
    for (auto& p : participants_) {
        if (!p.present && who.identified && p.who.identified && p.who.user == who.user) {
            p.present = true;
            p.member = member;
            p.who = who;
            broadcast_participant_locked(protocol::ParticipantChange::back, participant_info(p),
                                         p.id);
            member->review_send(text_of(protocol::to_json(state_locked(p.id, true, seq))));
            if (p.following) {
                send_newest_locked(p);
            } else {
                member->review_scene(snapshot_locked(), std::make_shared<const json>(doc_));
            }
            log_info("session {}: {} is back (participant {})", id_, who.user, p.id);
            return Joined{p.id, true};
        }
    }
    std::size_t present = 0;
    for (const auto& p : participants_)
        present += p.present ? 1 : 0;
    if (participants_.size() >= settings_.max_participants) {
        return refuse(ErrorCode::limit_reached,
                      fmt::format("session {} has {} participants, its limit", id_, present), seq);
    }
    Participant p;
    p.id = next_id_++;
    p.who = who;
    p.member = member;
    p.tier = tier;
    participants_.push_back(p);
    Participant& added = participants_.back();
    std::vector<FloorChange> changes;
    if (creator) {
        if (auto c = floor_.request(added.id))
            changes = std::move(*c);
    }
    // The joiner hears of the session first; the others of the joiner (and of the floor, for
    // a creator: its grant is in the state already).
    member->review_send(text_of(protocol::to_json(state_locked(added.id, false, seq))));
    broadcast_participant_locked(protocol::ParticipantChange::joined, participant_info(added),
                                 added.id);
    if (!creator)
        broadcast_floor_locked(changes);
    send_newest_locked(added);
    if (!job_ && !newest_[tier_index(Tier::full)])
        pump_locked();
    log_info("session {}: {} joined as participant {}{}", id_, who.user, added.id,
             creator ? " (driver)" : "");
    return Joined{added.id, false};
}

void Review::leave(ParticipantId id, bool vanished) {
    Lock lock(mutex_);
    Participant* p = find_locked(id);
    if (!p || closed_)
        return;
    if (!p->following)
        detach_locked(*p, false);  // a vanished participant's render slot is freed
    if (vanished && p->present && settings_.rejoin_grace.count() > 0) {
        p->present = false;
        p->member.reset();
        p->away_since = Clock::now();
        p->following = true;  // it gets its slot back only if one is free then; it follows
        const auto changes = floor_.drop(id);
        broadcast_participant_locked(protocol::ParticipantChange::away, participant_info(*p));
        broadcast_floor_locked(changes);
        arm_grace_locked();
        log_info("session {}: participant {} ({}) vanished; its place is kept for {} s", id_, id,
                 p->who.user, settings_.rejoin_grace.count() / 1000.0);
        maybe_close_locked(lock);
        return;
    }
    remove_locked(id, lock);
}

void Review::remove_locked(ParticipantId id, Lock& lock) {
    auto it = std::ranges::find_if(participants_, [&](const auto& p) { return p.id == id; });
    if (it == participants_.end())
        return;
    const protocol::ParticipantInfo who = participant_info(*it);
    participants_.erase(it);
    const auto changes = floor_.drop(id);
    broadcast_participant_locked(protocol::ParticipantChange::left, who);
    broadcast_floor_locked(changes);
    log_info("session {}: participant {} ({}) left", id_, id, who.user);
    maybe_close_locked(lock);
}

void Review::arm_grace_locked() {
    std::optional<Clock::time_point> first;
    for (const auto& p : participants_) {
        if (!p.present && (!first || p.away_since < *first))
            first = p.away_since;
    }
    if (!first)
        return;
    grace_timer_.expires_at(*first + settings_.rejoin_grace);
    grace_timer_.async_wait([weak = weak_from_this()](boost::system::error_code ec) {
        if (ec)
            return;
        if (auto self = weak.lock())
            self->on_grace_timer();
    });
}

void Review::on_grace_timer() {
    Lock lock(mutex_);
    if (closed_)
        return;
    const auto now = Clock::now();
    std::vector<ParticipantId> expired;
    for (const auto& p : participants_) {
        if (!p.present && now - p.away_since >= settings_.rejoin_grace)
            expired.push_back(p.id);
    }
    for (auto id : expired) {
        remove_locked(id, lock);
        if (closed_)
            return;
    }
    arm_grace_locked();
}

void Review::maybe_close_locked(Lock& lock) {
    bool anyone_present = false;
    bool anyone_kept = false;
    for (const auto& p : participants_) {
        anyone_present = anyone_present || p.present;
        anyone_kept = anyone_kept || !p.present;
    }
    if (anyone_present || anyone_kept || closed_)
        return;
    closed_ = true;
    // Free what the session holds: the dataset lease (so the store can release its textures),
    // the frames and pixels, and the jobs still queued for it.
    settle_timer_.cancel();
    grace_timer_.cancel();
    owner_token_.reset();
    latest_->set({}, std::nullopt);
    dataset_.reset();
    last_image_.reset();
    for (auto& f : newest_)
        f.reset();
    newest_lossless_.reset();
    log_info("session {}: nobody left; closed", id_);
    auto on_closed = deps_.on_closed;
    lock.unlock();
    if (on_closed)
        on_closed(id_);
    lock.lock();
}

void Review::close() {
    Lock lock(mutex_);
    if (closed_)
        return;
    for (auto& p : participants_) {
        if (!p.following)
            detach_locked(p, false);
    }
    participants_.clear();
    maybe_close_locked(lock);
}

std::size_t Review::participants() const {
    std::lock_guard lock(mutex_);
    return static_cast<std::size_t>(
        std::ranges::count_if(participants_, [](const auto& p) { return p.present; }));
}

bool Review::closed() const {
    std::lock_guard lock(mutex_);
    return closed_;
}

// ---- the scene and the floor --------------------------------------------------------------

RenderService::Snapshot Review::snapshot_locked() const {
    return {dataset_, scene_, state_seq_, arrival_, ladder_.version()};
}

RenderService::Snapshot Review::snapshot() const {
    std::lock_guard lock(mutex_);
    return snapshot_locked();
}

std::expected<void, ProtocolError> Review::update(ParticipantId id, const protocol::Update& u) {
    Lock lock(mutex_);
    Participant* p = find_locked(id);
    if (!p || closed_)
        return refuse(ErrorCode::not_in_session, "not in this session", u.seq);
    if (!floor_.holds(id)) {
        return refuse(
            ErrorCode::not_driver,
            floor_.holder()
                ? fmt::format("participant {} holds the floor; send "
                              "{{\"type\":\"floor\",\"action\":\"request\"}} to ask for it",
                              *floor_.holder())
                : std::string("nobody holds the floor; send "
                              "{\"type\":\"floor\",\"action\":\"request\"} to take it"),
            u.seq);
    }
    if (u.seq <= p->last_seq) {
        return refuse(
            ErrorCode::stale_seq,
            fmt::format("update seq {} is not greater than your last seq {}", u.seq, p->last_seq),
            u.seq, "seq");
    }
    auto patched = protocol::apply_scene_patch(doc_, u.scene);
    if (!patched) {
        return refuse(ErrorCode::bad_field,
                      fmt::format("scene.{}: {}", patched.error().field, patched.error().message),
                      u.seq, "scene." + patched.error().field);
    }
    doc_ = std::move(patched->doc);
    scene_ = std::move(patched->scene);
    p->last_seq = u.seq;
    state_seq_ = u.seq;
    broadcast_locked(protocol::to_json(protocol::SceneChange{
                         .session = id_, .by = id, .state_seq = u.seq, .patch = u.scene}),
                     id);
    changed_locked(Clock::now());
    return {};
}

std::expected<void, ProtocolError> Review::floor(ParticipantId id,
                                                 const protocol::FloorRequest& f) {
    Lock lock(mutex_);
    Participant* p = find_locked(id);
    if (!p || closed_)
        return refuse(ErrorCode::not_in_session, "not in this session", f.seq);
    const bool presenter = role_allows(p->who.role, Role::presenter);
    if (f.participant) {
        const Participant* other = find_locked(*f.participant);
        if (!other || !other->present) {
            return refuse(ErrorCode::bad_field,
                          fmt::format("participant {} is not in this session", *f.participant),
                          f.seq, "participant");
        }
    }
    if (!p->following &&
        (f.action == protocol::FloorAction::request || f.action == protocol::FloorAction::take)) {
        return refuse(ErrorCode::floor_refused,
                      "a detached participant cannot drive; follow again first "
                      "({\"type\":\"view\",\"follow\":true})",
                      f.seq);
    }
    if (f.action == protocol::FloorAction::grant && f.participant) {
        const Participant* to = find_locked(*f.participant);
        if (to && !to->following) {
            return refuse(
                ErrorCode::floor_refused,
                fmt::format("participant {} is detached; it must follow to drive", *f.participant),
                f.seq, "participant");
        }
    }
    std::expected<std::vector<FloorChange>, std::string> r;
    switch (f.action) {
        case protocol::FloorAction::request:
            r = floor_.request(id);
            break;
        case protocol::FloorAction::cancel:
            r = floor_.cancel(id);
            break;
        case protocol::FloorAction::release:
            r = floor_.release(id);
            break;
        case protocol::FloorAction::grant:
            r = floor_.grant(id, presenter, *f.participant);
            break;
        case protocol::FloorAction::deny:
            r = floor_.deny(id, presenter, *f.participant);
            break;
        case protocol::FloorAction::take:
            if (!presenter) {
                return refuse(ErrorCode::forbidden,
                              fmt::format("taking the floor needs a presenter token; {} is a {}",
                                          p->who.user, to_string(p->who.role)),
                              f.seq);
            }
            r = floor_.take(id, presenter);
            break;
    }
    if (!r)
        return refuse(ErrorCode::floor_refused, r.error(), f.seq);
    broadcast_floor_locked(*r);
    return {};
}

// ---- views: follow, detach, tiers ------------------------------------------------------------

void Review::detach_locked(Participant& p, bool detach) {
    if (detach == !p.following)
        return;
    if (deps_.detached) {
        std::lock_guard budget(deps_.detached->mutex);
        if (detach)
            ++deps_.detached->in_use;
        else if (deps_.detached->in_use > 0)
            --deps_.detached->in_use;
    }
    p.following = !detach;
}

std::expected<void, ProtocolError> Review::view(ParticipantId id, const protocol::View& v) {
    Lock lock(mutex_);
    Participant* p = find_locked(id);
    if (!p || closed_)
        return refuse(ErrorCode::not_in_session, "not in this session", v.seq);
    const bool was_following = p->following;
    if (v.follow && !*v.follow && p->following) {
        if (floor_.holds(id)) {
            return refuse(ErrorCode::floor_refused,
                          "the driver cannot detach; release the floor first", v.seq, "follow");
        }
        if (deps_.detached) {
            std::lock_guard budget(deps_.detached->mutex);
            if (deps_.detached->in_use >= deps_.detached->limit) {
                return refuse(ErrorCode::limit_reached,
                              fmt::format("{} participants are detached on this server, its "
                                          "limit (each costs its own renders); follow instead",
                                          deps_.detached->in_use),
                              v.seq, "follow");
            }
        }
        // A detached participant cannot drive: its pending request goes.
        if (std::ranges::find(floor_.requests(), id) != floor_.requests().end()) {
            if (auto c = floor_.cancel(id))
                broadcast_floor_locked(*c);
        }
        detach_locked(*p, true);
    } else if (v.follow && *v.follow) {
        detach_locked(*p, false);
    }
    if (v.tier)
        p->tier = *v.tier;
    if (v.lossless)
        p->lossless = *v.lossless;
    broadcast_participant_locked(protocol::ParticipantChange::changed, participant_info(*p));
    if (auto m = p->member.lock(); m && !p->following) {
        m->review_scene(snapshot_locked(), std::make_shared<const json>(doc_));
    } else if (p->following) {
        if (!was_following || v.tier)
            send_newest_locked(*p);
        if (v.lossless && *v.lossless)
            pump_locked();  // a still scene may owe it a lossless frame
    }
    return {};
}

void Review::scene_to_detached_locked() {
    std::shared_ptr<const json> doc;
    for (const auto& p : participants_) {
        if (p.following || !p.present)
            continue;
        if (auto m = p.member.lock()) {
            if (!doc)
                doc = std::make_shared<const json>(doc_);
            m->review_scene(snapshot_locked(), doc);
        }
    }
}

// ---- pointers, annotations, bookmarks ------------------------------------------------------

void Review::pointer(ParticipantId id, const protocol::Pointer& ptr) {
    Lock lock(mutex_);
    Participant* p = find_locked(id);
    if (!p || closed_)
        return;
    const bool visible = ptr.place.screen.has_value() || ptr.place.world.has_value();
    const protocol::PointerEvent e{id_, id, p->who.user, visible, ptr.place, ptr.label};
    // Only the newest pointer of a participant matters: one still queued for a peer is
    // replaced, so a burst of pointers never piles up in the others' queues.
    broadcast_locked(protocol::to_json(e), id, /*replaces=*/(std::uint64_t{1} << 63) | id);
}

std::expected<void, ProtocolError> Review::annotate(ParticipantId id, const protocol::Annotate& a) {
    Lock lock(mutex_);
    Participant* p = find_locked(id);
    if (!p || closed_)
        return refuse(ErrorCode::not_in_session, "not in this session", a.seq);
    if (annotations_.size() >= settings_.max_annotations) {
        return refuse(ErrorCode::limit_reached,
                      fmt::format("the session has {} annotations, its limit; remove some",
                                  annotations_.size()),
                      a.seq);
    }
    Annotation n{next_annotation_++, id, p->who.user, a.place, a.label};
    annotations_.push_back(n);
    protocol::AnnotationEvent e{id_, n, std::nullopt};
    broadcast_locked(protocol::to_json(e), id);
    e.seq = a.seq;
    send_to(*p, text_of(protocol::to_json(e)));
    return {};
}

std::expected<void, ProtocolError> Review::remove_annotation(ParticipantId id,
                                                             const protocol::AnnotationRemove& a) {
    Lock lock(mutex_);
    Participant* p = find_locked(id);
    if (!p || closed_)
        return refuse(ErrorCode::not_in_session, "not in this session", a.seq);
    auto it = std::ranges::find_if(annotations_, [&](const auto& n) { return n.id == a.id; });
    if (it == annotations_.end()) {
        return refuse(ErrorCode::bad_field, fmt::format("no annotation {} in this session", a.id),
                      a.seq, "id");
    }
    if (it->by != id && !role_allows(p->who.role, Role::presenter) && !floor_.holds(id)) {
        return refuse(ErrorCode::forbidden,
                      "only its author, the driver or a presenter may remove an annotation", a.seq,
                      "id");
    }
    annotations_.erase(it);
    protocol::AnnotationRemoved e{id_, a.id, id, std::nullopt};
    broadcast_locked(protocol::to_json(e), id);
    e.seq = a.seq;
    send_to(*p, text_of(protocol::to_json(e)));
    return {};
}

std::expected<void, ProtocolError> Review::save_bookmark(ParticipantId id,
                                                         const protocol::BookmarkSave& b) {
    Lock lock(mutex_);
    Participant* p = find_locked(id);
    if (!p || closed_)
        return refuse(ErrorCode::not_in_session, "not in this session", b.seq);
    if (!deps_.bookmarks) {
        return refuse(ErrorCode::storage_failed, "this server keeps no bookmarks (no database)",
                      b.seq);
    }
    Bookmark bm;
    bm.session = id_;
    bm.dataset = dataset_id_;
    bm.name = b.name;
    bm.scene_json = doc_.dump();
    bm.created_by = p->who.user;
    bm.created_at_ms = unix_ms_now();
    // The acknowledgement goes out only once the store has committed: what a client has been
    // told is saved survives a crash.
    deps_.bookmarks->save(std::move(bm), [weak = weak_from_this(), id, seq = b.seq](auto r) {
        auto self = weak.lock();
        if (!self)
            return;
        Lock l(self->mutex_);
        Participant* who = self->find_locked(id);
        if (!r) {
            ProtocolError e{ErrorCode::storage_failed, r.error().message, seq, {}};
            switch (r.error().kind) {
                case BookmarkErrorKind::rate:  // a flood would flood the log too
                    e.code = ErrorCode::rate_limited;
                    log_debug("session {}: bookmark refused: {}", self->id_, e.message);
                    break;
                case BookmarkErrorKind::limit:
                    e.code = ErrorCode::limit_reached;
                    log_info("session {}: bookmark refused: {}", self->id_, e.message);
                    break;
                case BookmarkErrorKind::invalid:
                    e.code = ErrorCode::bad_field;
                    log_warn("session {}: bookmark refused: {}", self->id_, e.message);
                    break;
                case BookmarkErrorKind::storage:
                    e.message = "saving the bookmark failed: " + e.message;
                    log_error("session {}: {}", self->id_, e.message);
                    break;
            }
            if (who)
                self->send_to(*who, text_of(protocol::to_json(e)));
            return;
        }
        protocol::BookmarkSaved saved{self->id_, bookmark_item(*r), std::nullopt};
        self->broadcast_locked(protocol::to_json(saved), id);
        if (who) {
            saved.seq = seq;
            self->send_to(*who, text_of(protocol::to_json(saved)));
        }
    });
    return {};
}

std::expected<void, ProtocolError> Review::restore_bookmark(ParticipantId id,
                                                            const protocol::BookmarkRestore& b) {
    Lock lock(mutex_);
    Participant* p = find_locked(id);
    if (!p || closed_)
        return refuse(ErrorCode::not_in_session, "not in this session", b.seq);
    if (!floor_.holds(id))
        return refuse(ErrorCode::not_driver, "only the driver may restore a bookmark", b.seq);
    if (!deps_.bookmarks) {
        return refuse(ErrorCode::storage_failed, "this server keeps no bookmarks (no database)",
                      b.seq);
    }
    deps_.bookmarks->get(b.id, [weak = weak_from_this(), id, b](auto r) {
        auto self = weak.lock();
        if (!self)
            return;
        Lock l(self->mutex_);
        Participant* who = self->find_locked(id);
        if (!who || self->closed_)
            return;
        auto fail = [&](ErrorCode code, std::string message, std::string field = {}) {
            self->send_to(
                *who,
                text_of(protocol::to_json(ProtocolError{code, std::move(message), b.seq, field})));
        };
        if (!r) {
            fail(ErrorCode::storage_failed, "reading the bookmark failed: " + r.error());
            return;
        }
        if (!*r) {
            fail(ErrorCode::unknown_bookmark, fmt::format("no bookmark {}", b.id), "id");
            return;
        }
        const Bookmark& bm = **r;
        if (bm.dataset != self->dataset_id_) {
            fail(ErrorCode::bad_field,
                 fmt::format("bookmark {} shows dataset \"{}\", this session \"{}\"; fork it "
                             "into a new session (session_create with from_bookmark)",
                             b.id, bm.dataset, self->dataset_id_),
                 "id");
            return;
        }
        if (!self->floor_.holds(id)) {
            fail(ErrorCode::not_driver, "the floor passed on before the bookmark was read");
            return;
        }
        json doc = json::parse(bm.scene_json, nullptr, false);
        if (doc.is_discarded()) {
            fail(ErrorCode::storage_failed, fmt::format("bookmark {} holds no JSON", b.id));
            return;
        }
        auto scene = protocol::scene_from_json(doc);
        if (!scene) {
            fail(ErrorCode::storage_failed,
                 fmt::format("bookmark {} holds a scene this server cannot read: {}: {}", b.id,
                             scene.error().field, scene.error().message));
            return;
        }
        self->doc_ = std::move(doc);
        self->scene_ = std::move(*scene);
        protocol::SceneChange restored{.session = self->id_,
                                       .by = id,
                                       .state_seq = self->state_seq_,
                                       .restored = bm.id,
                                       .scene = self->doc_};
        self->broadcast_locked(protocol::to_json(restored), id);
        restored.seq = b.seq;
        self->send_to(*who, text_of(protocol::to_json(restored)));
        self->changed_locked(Clock::now());
    });
    return {};
}

// ---- the shared stream -------------------------------------------------------------------

void Review::changed_locked(std::optional<Clock::time_point> motion) {
    arrival_ = Clock::now();
    ladder_.changed(motion);
    latest_->set(snapshot_locked(), motion);
    scene_to_detached_locked();
    pump_locked();
}

bool Review::tier_wanted_locked(Tier t) const {
    return std::ranges::any_of(
        participants_, [&](const auto& p) { return p.present && p.following && p.tier == t; });
}

bool Review::lossless_wanted_locked() const {
    return std::ranges::any_of(participants_, [](const auto& p) {
        return p.present && p.following && p.tier == Tier::full && p.lossless;
    });
}

void Review::pump_locked() {
    if (closed_ || job_ || !dataset_)
        return;
    const bool anyone =
        std::ranges::any_of(participants_, [](const auto& p) { return p.present && p.following; });
    if (!anyone)
        return;  // nobody watches the shared stream: render nothing
    const auto& levels = settings_.levels;
    switch (ladder_.next(Clock::now(), last_image_ && lossless_wanted_locked())) {
        case Ladder::Step::idle:
            return;
        case Ladder::Step::render:
            start_render_locked();
            return;
        case Ladder::Step::wait:
            settle_timer_.expires_at(ladder_.settle_deadline());
            settle_timer_.async_wait([weak = weak_from_this()](boost::system::error_code ec) {
                if (ec)
                    return;
                if (auto self = weak.lock()) {
                    Lock lock(self->mutex_);
                    self->pump_locked();
                }
            });
            return;
        case Ladder::Step::lossless: {
            // The still scene's pixels again, lossless, for the followers that asked: an
            // encode.
            job_ = true;
            ladder_.lossless_started();
            RenderService::FrameSpec spec = levels.full;
            spec.level = protocol::Level::lossless;
            spec.preset.reset();
            spec.encode.encoding = protocol::Encoding::png;
            spec.streamed = spec.shared = true;
            deps_.renderer->encode(last_image_, last_header_, spec, last_image_arrival_,
                                   last_image_version_, owner_token_,
                                   [weak = weak_from_this()](auto r) {
                                       if (auto self = weak.lock())
                                           self->on_frame(std::move(r));
                                   });
            return;
        }
    }
}

void Review::start_render_locked() {
    job_ = true;
    RenderService::StreamLevels levels = settings_.levels;
    levels.interactive.shared = levels.full.shared = true;
    levels.interactive.streamed = levels.full.streamed = true;
    levels.keep_image = true;  // tiers and late joiners encode the same pixels again
    deps_.renderer->render_stream(latest_, std::move(levels), owner_token_,
                                  [weak = weak_from_this()](auto r) {
                                      if (auto self = weak.lock())
                                          self->on_frame(std::move(r));
                                  });
}

void Review::on_frame(std::expected<RenderService::FrameResult, ProtocolError> r) {
    Lock lock(mutex_);
    job_ = false;
    if (closed_)
        return;
    if (!r) {
        // Do not retry the same state in a loop: the next change tries again.
        log_warn("session {}: a frame failed: {}", id_, r.error().message);
        ladder_.failed();
        for (const auto& p : participants_) {
            if (floor_.holds(p.id))
                send_to(p, text_of(protocol::to_json(r.error())));
        }
        return;
    }
    const bool lossless_step = r->header.level == protocol::Level::lossless;
    if (!ladder_.arrived(r->version, r->header.level)) {
        pump_locked();  // stale: the scene changed while it was encoded
        return;
    }
    if (!lossless_step)
        ++last_image_serial_;
    SharedFrame f{std::make_shared<const std::vector<std::uint8_t>>(std::move(r->message)),
                  r->version, r->header.level, Tier::full, last_image_serial_};
    if (lossless_step) {
        newest_lossless_ = f;
    } else {
        newest_lossless_.reset();
        newest_[tier_index(Tier::full)] = f;
        last_image_ = std::move(r->image);
        last_header_ = r->header;
        last_image_version_ = r->version;
        last_image_arrival_ = arrival_;
        for (Tier t : {Tier::low, Tier::small}) {
            if (tier_wanted_locked(t))
                encode_tier_locked(t);
        }
    }
    deliver_locked(f);
    pump_locked();
}

void Review::deliver_locked(const SharedFrame& f) {
    const bool lossless = f.level == protocol::Level::lossless;
    for (const auto& p : participants_) {
        if (!p.present || !p.following || p.tier != f.tier || (lossless && !p.lossless))
            continue;
        if (auto m = p.member.lock())
            m->review_frame(f);
    }
}

RenderService::FrameSpec Review::tier_spec(Tier t, protocol::Level level) const {
    RenderService::FrameSpec spec = level == protocol::Level::interactive
                                        ? settings_.levels.interactive
                                        : settings_.levels.full;
    spec.level = level == protocol::Level::lossless ? protocol::Level::full : level;
    spec.preset.reset();
    spec.streamed = spec.shared = true;
    spec.tier = t;
    spec.encode.encoding = protocol::Encoding::jpeg;
    spec.encode.subsampling = Subsampling::s420;
    spec.encode.jpeg_quality =
        t == Tier::low ? settings_.low_jpeg_quality : settings_.small_jpeg_quality;
    return spec;
}

void Review::encode_tier_locked(Tier t) {
    const std::size_t i = tier_index(t);
    if (tier_busy_[i] || !last_image_ || tier_done_serial_[i] >= last_image_serial_)
        return;  // one encode per tier at a time; it picks up the newest pixels when done
    tier_busy_[i] = true;
    deps_.renderer->encode(last_image_, last_header_, tier_spec(t, last_header_.level),
                           last_image_arrival_, last_image_version_, owner_token_,
                           [weak = weak_from_this(), t, serial = last_image_serial_](auto r) {
                               if (auto self = weak.lock())
                                   self->on_tier_frame(t, serial, std::move(r));
                           });
}

void Review::on_tier_frame(Tier t, std::uint64_t serial,
                           std::expected<RenderService::FrameResult, ProtocolError> r) {
    Lock lock(mutex_);
    const std::size_t i = tier_index(t);
    tier_busy_[i] = false;
    tier_done_serial_[i] = serial;
    if (closed_)
        return;
    if (!r) {
        log_warn("session {}: a {} tier frame failed: {}", id_, protocol::to_string(t),
                 r.error().message);
        return;
    }
    SharedFrame f{std::make_shared<const std::vector<std::uint8_t>>(std::move(r->message)),
                  r->version, r->header.level, t, serial};
    if (!newest_[i] || newest_[i]->serial < f.serial) {
        newest_[i] = f;
        deliver_locked(f);
    }
    if (tier_wanted_locked(t))
        encode_tier_locked(t);  // newer pixels arrived meanwhile
}

void Review::send_newest_locked(Participant& p) {
    auto m = p.member.lock();
    if (!m || !p.following)
        return;
    const std::size_t i = tier_index(p.tier);
    const auto& full = newest_[tier_index(Tier::full)];
    if (newest_[i] && (!full || newest_[i]->serial >= full->serial)) {
        m->review_frame(*newest_[i]);
        if (p.tier == Tier::full && p.lossless && newest_lossless_ &&
            newest_lossless_->version == newest_[i]->version)
            m->review_frame(*newest_lossless_);
        return;
    }
    if (p.tier != Tier::full)
        encode_tier_locked(p.tier);  // from the newest pixels, at once
    if (!full)
        pump_locked();
}

// ---- the registry ------------------------------------------------------------------------

std::string ReviewRegistry::new_id() const {
    static constexpr char alphabet[] = "abcdefghijkmnpqrstuvwxyz23456789";  // 32, no l/o/0/1
    for (;;) {
        unsigned char bytes[10];
        if (RAND_bytes(bytes, sizeof bytes) != 1) {
            std::random_device rd;
            for (auto& b : bytes)
                b = static_cast<unsigned char>(rd());
        }
        std::string id;
        for (unsigned char b : bytes)
            id.push_back(alphabet[b % 32]);
        std::lock_guard lock(mutex_);
        if (!reviews_.contains(id))
            return id;
    }
}

void ReviewRegistry::add(std::shared_ptr<Review> r) {
    std::lock_guard lock(mutex_);
    reviews_[r->id()] = std::move(r);
}

std::shared_ptr<Review> ReviewRegistry::find(const std::string& id) const {
    std::lock_guard lock(mutex_);
    auto it = reviews_.find(id);
    return it == reviews_.end() ? nullptr : it->second;
}

void ReviewRegistry::remove(const std::string& id) {
    std::shared_ptr<Review> gone;
    {
        std::lock_guard lock(mutex_);
        auto it = reviews_.find(id);
        if (it == reviews_.end())
            return;
        gone = std::move(it->second);
        reviews_.erase(it);
    }
    // `gone` is released here, outside the registry's lock.
}

std::size_t ReviewRegistry::size() const {
    std::lock_guard lock(mutex_);
    return reviews_.size();
}

std::vector<std::shared_ptr<Review>> ReviewRegistry::all() const {
    std::lock_guard lock(mutex_);
    std::vector<std::shared_ptr<Review>> out;
    for (const auto& [id, r] : reviews_)
        out.push_back(r);
    return out;
}

}  // namespace tc
