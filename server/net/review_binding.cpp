#include "net/review_binding.hpp"

#include <fmt/format.h>
#include <algorithm>
#include <chrono>

#include <boost/asio/post.hpp>
#include <boost/asio/strand.hpp>

#include "core/log.hpp"
#include "net/bookmarks.hpp"
#include "net/connection.hpp"
#include "net/metrics.hpp"
#include "tensorcast/protocol/scene.hpp"

namespace tc {

namespace asio = boost::asio;
using nlohmann::json;

ReviewBinding::ReviewBinding(ReviewHost& host, std::shared_ptr<ServerShared> shared)
    : host_(host), shared_(std::move(shared)) {}

ReviewBinding::~ReviewBinding() {
    vanish();
}

std::optional<std::string> ReviewBinding::id() const {
    if (!review_)
        return std::nullopt;
    return review_->id();
}

std::optional<RenderService::Snapshot> ReviewBinding::shared_state() const {
    if (!following())
        return std::nullopt;
    return review_->snapshot();
}

// ---- checks ------------------------------------------------------------------------------------

bool ReviewBinding::in_review(std::optional<std::uint64_t> seq) {
    if (!host_.require_hello(seq))
        return false;
    if (review_)
        return true;
    host_.send_error({protocol::ErrorCode::not_in_session,
                      "join a review session first (session_join, or session_create)",
                      seq,
                      {}});
    return false;
}

bool ReviewBinding::not_in_review(std::optional<std::uint64_t> seq, std::string_view what) {
    if (!review_)
        return true;
    host_.send_error(
        {protocol::ErrorCode::in_session,
         fmt::format("{} is not allowed in review session {}; send session_leave first", what,
                     review_->id()),
         seq,
         {}});
    return false;
}

bool ReviewBinding::can_review(std::optional<std::uint64_t> seq) {
    if (!host_.accepts_jpeg()) {
        host_.send_error({protocol::ErrorCode::bad_field,
                          "review sessions stream JPEG frames: add \"jpeg\" to hello.accept", seq,
                          "accept"});
        return false;
    }
    if (host_.shutting_down()) {
        host_.send_error(
            {protocol::ErrorCode::shutting_down, "the server is shutting down", seq, {}});
        return false;
    }
    return true;
}

ReviewSettings ReviewBinding::review_settings() const {
    const ServerConfig& config = shared_->config;
    ReviewSettings s;
    s.max_participants = config.max_participants;
    s.rejoin_grace = config.rejoin_grace;
    s.levels.interactive = host_.level_spec(protocol::Level::interactive);
    s.levels.full = host_.level_spec(protocol::Level::full);
    s.levels.settle = config.settle;
    s.low_jpeg_quality = config.low_tier_jpeg_quality;
    s.small_jpeg_quality = config.small_tier_jpeg_quality;
    return s;
}

// ---- create, join, leave -----------------------------------------------------------------------

void ReviewBinding::on_message(const protocol::SessionCreate& m) {
    if (!host_.require_hello(m.seq) || !not_in_review(m.seq, "session_create") ||
        !can_review(m.seq))
        return;
    const ServerConfig& config = shared_->config;
    const auto& me = host_.identity();
    if (!role_allows(me.role, Role::presenter)) {
        host_.send_error(
            {protocol::ErrorCode::forbidden,
             fmt::format("creating a review session needs a presenter token; {} is a {}", me.user,
                         to_string(me.role)),
             m.seq,
             {}});
        return;
    }
    if (shared_->reviews.size() >= config.max_sessions) {
        host_.send_error({protocol::ErrorCode::limit_reached,
                          fmt::format("{} review sessions are open, the server's limit",
                                      shared_->reviews.size()),
                          m.seq,
                          {}});
        return;
    }
    if (m.from_bookmark) {
        if (!config.bookmarks) {
            host_.send_error({protocol::ErrorCode::storage_failed,
                              "this server keeps no bookmarks (no database)", m.seq,
                              "from_bookmark"});
            return;
        }
        host_.begin_load();
        config.bookmarks->get(*m.from_bookmark, [this, weak = host_.weak(),
                                                 m = protocol::SessionCreate(m)](auto r) {
            auto keep = weak.lock();
            if (!keep)
                return;
            asio::post(host_.executor(), [this, keep, m, r = std::move(r)]() mutable {
                if (!r || !*r) {
                    host_.send_error({r ? protocol::ErrorCode::unknown_bookmark
                                        : protocol::ErrorCode::storage_failed,
                                      r ? fmt::format("no bookmark {}", *m.from_bookmark)
                                        : "reading the bookmark failed: " + r.error(),
                                      m.seq, "from_bookmark"});
                    host_.load_finished();
                    return;
                }
                json doc = json::parse((*r)->scene_json, nullptr, false);
                if (!m.dataset.empty() && m.dataset != (*r)->dataset) {
                    host_.send_error({protocol::ErrorCode::bad_field,
                                      fmt::format("bookmark {} shows dataset \"{}\", not \"{}\"",
                                                  *m.from_bookmark, (*r)->dataset, m.dataset),
                                      m.seq, "dataset"});
                    host_.load_finished();
                    return;
                }
                if (m.name.empty())
                    m.name = (*r)->name;
                create_review(m, (*r)->dataset, std::move(doc));
            });
        });
        return;
    }
    if (!shared_->store->contains(m.dataset)) {
        host_.send_error({protocol::ErrorCode::unknown_dataset,
                          fmt::format("no dataset \"{}\"", m.dataset), m.seq, "dataset"});
        return;
    }
    // It starts from the creator's own view of the dataset, when it has one.
    json doc = host_.own_doc_for(m.dataset);
    host_.begin_load();
    create_review(m, m.dataset, std::move(doc));
}

/// Loads the dataset (the host's load is pending), then opens the review and joins it.
void ReviewBinding::create_review(const protocol::SessionCreate& m, const std::string& dataset,
                                  json doc) {
    auto scene = doc.is_discarded() ? std::nullopt : std::optional(protocol::scene_from_json(doc));
    if (!scene || !*scene) {
        host_.send_error({protocol::ErrorCode::storage_failed,
                          "the bookmark holds a scene this server cannot read", m.seq,
                          "from_bookmark"});
        host_.load_finished();
        return;
    }
    shared_->renderer->load(
        dataset, {},
        [this, weak = host_.weak(), m, doc = std::move(doc),
         sc = std::move(**scene)](auto result) mutable {
            auto keep = weak.lock();
            if (!keep)
                return;
            asio::post(host_.executor(), [this, keep, m, doc = std::move(doc), sc = std::move(sc),
                                          result = std::move(result)]() mutable {
                on_review_loaded(m, std::move(doc), std::move(sc), std::move(result));
            });
        });
}

void ReviewBinding::on_review_loaded(
    const protocol::SessionCreate& m, json doc, protocol::Scene scene,
    std::expected<RenderService::LoadResult, protocol::ProtocolError> result) {
    if (!result) {
        result.error().seq = m.seq;
        host_.send_error(result.error());
        host_.load_finished();
        return;
    }
    if (!host_.open() || host_.shutting_down()) {
        host_.load_finished();
        return;
    }
    const auto& me = host_.identity();
    Review::Origin origin;
    origin.id = shared_->reviews.new_id();
    origin.name =
        m.name.empty() ? fmt::format("{}'s review of {}", me.user, result->dataset->id) : m.name;
    origin.dataset = result->dataset;
    origin.doc = std::move(doc);
    origin.scene = std::move(scene);
    origin.created_by = me.user;
    origin.from_bookmark = m.from_bookmark;
    Review::Deps deps;
    deps.renderer = shared_->renderer;
    deps.bookmarks = shared_->config.bookmarks.get();
    deps.executor = asio::make_strand(*shared_->io);
    deps.detached = shared_->detached;
    deps.on_closed = [weak = std::weak_ptr<ServerShared>(shared_)](const std::string& id) {
        if (auto shared = weak.lock())
            shared->reviews.remove(id);
    };
    auto review = Review::create(std::move(origin), review_settings(), std::move(deps));
    shared_->reviews.add(review);
    log_audit("session_create", {{"who", me.user},
                                 {"role", std::string(to_string(me.role))},
                                 {"peer", me.peer},
                                 {"session", review->id()},
                                 {"dataset", review->dataset_id()}});
    join_review(review, m.tier, /*creator=*/true, m.seq);
    host_.load_finished();
}

void ReviewBinding::join_review(const std::shared_ptr<Review>& review, protocol::Tier tier,
                                bool creator, std::optional<std::uint64_t> seq) {
    // Set before joining: the join sends the newest frame, which must find us following.
    review_ = review;
    following_ = true;
    host_.stop_own_stream(/*forget=*/true);  // its own stream's state (and dataset) is not used
    pending_shared_.reset();
    shared_version_sent_ = 0;
    shared_level_sent_ = protocol::Level::full;
    const auto& me = host_.identity();
    auto joined = review->join(host_.member(),
                               {me.user, me.role, me.client, shared_->config.tokens != nullptr},
                               tier, creator, seq);
    if (!joined) {
        review_.reset();
        following_ = false;
        host_.send_error(joined.error());
        return;
    }
    member_id_ = joined->id;
    host_.set_dataset(review->snapshot().dataset);
    log_audit("session_join", {{"who", me.user},
                               {"role", std::string(to_string(me.role))},
                               {"peer", me.peer},
                               {"session", review->id()},
                               {"participant", std::to_string(member_id_)}});
}

void ReviewBinding::on_message(const protocol::SessionJoin& m) {
    if (!host_.require_hello(m.seq) || !not_in_review(m.seq, "session_join") || !can_review(m.seq))
        return;
    auto review = shared_->reviews.find(m.id);
    if (!review) {
        host_.send_error({protocol::ErrorCode::unknown_session,
                          fmt::format("no review session \"{}\" (it may have closed)", m.id), m.seq,
                          "id"});
        return;
    }
    join_review(review, m.tier, /*creator=*/false, m.seq);
}

/// Back to a connection of its own (no dataset, the default scene).
void ReviewBinding::exit_review() {
    review_.reset();
    member_id_ = 0;
    following_ = false;
    pending_shared_.reset();
    review_doc_.reset();
    review_state_ = {};
    own_camera_ = nullptr;
    host_.left();
}

void ReviewBinding::vanish() {
    if (!review_)
        return;
    review_->leave(member_id_, /*vanished=*/true);
    review_.reset();
}

void ReviewBinding::on_message(const protocol::SessionLeave& m) {
    if (!in_review(m.seq))
        return;
    const std::string id = review_->id();
    review_->leave(member_id_, /*vanished=*/false);
    exit_review();
    host_.send_json(protocol::to_json(protocol::SessionLeft{id, m.seq}));
}

// ---- what only a session handles ---------------------------------------------------------------

template <auto Handler, class M>
void ReviewBinding::forward(const M& m) {
    if (!in_review(m.seq))
        return;
    if (auto r = (review_.get()->*Handler)(member_id_, m); !r)
        host_.send_error(r.error());
}

void ReviewBinding::on_message(const protocol::FloorRequest& m) {
    forward<&Review::floor>(m);
}
void ReviewBinding::on_message(const protocol::Annotate& m) {
    forward<&Review::annotate>(m);
}
void ReviewBinding::on_message(const protocol::AnnotationRemove& m) {
    forward<&Review::remove_annotation>(m);
}
void ReviewBinding::on_message(const protocol::BookmarkSave& m) {
    forward<&Review::save_bookmark>(m);
}
void ReviewBinding::on_message(const protocol::BookmarkRestore& m) {
    forward<&Review::restore_bookmark>(m);
}

void ReviewBinding::on_message(const protocol::BookmarkList& m) {
    // In a session or not: without a filter, a session's participant lists its session's.
    if (!host_.require_hello(m.seq))
        return;
    const ServerConfig& config = shared_->config;
    if (!config.bookmarks) {
        host_.send_error({protocol::ErrorCode::storage_failed,
                          "this server keeps no bookmarks (no database)",
                          m.seq,
                          {}});
        return;
    }
    BookmarkQuery q;
    q.session = m.session;
    q.dataset = m.dataset;
    if (!q.session && !q.dataset)
        q.session = id();
    config.bookmarks->list(q, [this, weak = host_.weak(), seq = m.seq](auto r) {
        auto keep = weak.lock();
        if (!keep)
            return;
        json j;
        if (r) {
            protocol::BookmarkListing listing{{}, seq};
            for (const auto& b : *r)
                listing.items.push_back(bookmark_item(b));
            j = protocol::to_json(listing);
        } else {
            j = protocol::to_json(protocol::ProtocolError{protocol::ErrorCode::storage_failed,
                                                          "listing bookmarks failed: " + r.error(),
                                                          seq,
                                                          {}});
        }
        asio::post(host_.executor(), [this, keep, j = std::move(j)] { host_.send_json(j); });
    });
}

void ReviewBinding::on_message(const protocol::Pointer& m) {
    if (in_review(std::nullopt))
        review_->pointer(member_id_, m);
}

void ReviewBinding::on_message(const protocol::View& m) {
    if (!in_review(m.seq))
        return;
    const bool was_following = following_;
    if (auto r = review_->view(member_id_, m); !r) {
        host_.send_error(r.error());
        return;
    }
    if (m.follow)
        following_ = *m.follow;
    if (was_following && !following_) {
        // Detached: its own stream of the shared scene (review_scene arrives next).
        pending_shared_.reset();
        own_camera_ = nullptr;
        host_.start_own_stream(m.lossless);
    } else if (!was_following && following_) {
        host_.stop_own_stream(/*forget=*/false);
        own_camera_ = nullptr;
        shared_version_sent_ = 0;
    } else if (!following_ && m.lossless) {
        host_.set_own_lossless(*m.lossless);
    }
}

// ---- updates -----------------------------------------------------------------------------------

bool ReviewBinding::update(const protocol::Update& u) {
    if (!review_)
        return false;
    if (!following_) {
        detached_update(u);
        return true;
    }
    const auto shared = review_->snapshot();
    if (shared.dataset && host_.frame_cost_limited()) {
        auto patched = protocol::apply_scene_patch(protocol::scene_to_json(shared.scene), u.scene);
        if (patched) {
            if (auto e = host_.cost_error(*shared.dataset, patched->scene, std::nullopt, u.seq,
                                          "the session's view")) {
                host_.send_error(*e);
                return true;
            }
        }  // a bad patch gets its error from the session
    }
    if (auto r = review_->update(member_id_, u); !r)
        host_.send_error(r.error());
    return true;
}

/// A detached participant's update: its own camera only.
void ReviewBinding::detached_update(const protocol::Update& u) {
    if (u.seq <= own_seq_) {
        host_.send_error({protocol::ErrorCode::stale_seq,
                          fmt::format("update seq {} is not greater than the last applied seq {}",
                                      u.seq, own_seq_),
                          u.seq, "seq"});
        return;
    }
    for (auto it = u.scene.begin(); it != u.scene.end(); ++it) {
        if (it.key() != "camera") {
            host_.send_error({protocol::ErrorCode::not_driver,
                              fmt::format("while detached only the camera is yours (scene.{} is "
                                          "shared): follow and request the floor to change it",
                                          it.key()),
                              u.seq, "scene." + it.key()});
            return;
        }
    }
    if (!review_doc_)
        return;
    json camera = own_camera_.is_null() ? review_doc_->value("camera", json(nullptr)) : own_camera_;
    // A patch without a camera member resets it (a merge patch of null).
    camera.merge_patch(u.scene.contains("camera") ? u.scene.at("camera") : json(nullptr));
    auto patched = protocol::apply_scene_patch(*review_doc_, json{{"camera", camera}});
    if (!patched) {
        host_.send_error(
            {protocol::ErrorCode::bad_field,
             fmt::format("scene.{}: {}", patched.error().field, patched.error().message), u.seq,
             "scene." + patched.error().field});
        return;
    }
    if (review_state_.dataset) {
        if (auto e = host_.cost_error(*review_state_.dataset, patched->scene, std::nullopt, u.seq,
                                      "this view")) {
            host_.send_error(*e);
            return;
        }
    }
    own_camera_ = std::move(camera);
    own_seq_ = u.seq;
    host_.show_own_view(review_state_.dataset, std::move(patched->scene), u.seq);
}

// ---- the shared stream and the shared scene ----------------------------------------------------

/// A frame of the shared stream for this follower: newest wins.
void ReviewBinding::on_shared_frame(const SharedFrame& f) {
    if (!review_ || !following_ || !host_.open())
        return;
    // Older than what it has, or the very frame it had: dropped.
    if (f.version < shared_version_sent_ ||
        (f.version == shared_version_sent_ && f.tier == shared_tier_sent_ &&
         f.level == shared_level_sent_))
        return;
    if (pending_shared_ && pending_shared_->version > f.version)
        return;
    pending_shared_ = f;
    pump_shared();
}

void ReviewBinding::pump_shared() {
    if (!pending_shared_ || !host_.open())
        return;
    if (host_.stream_in_flight() >= shared_->config.max_frames_in_flight)
        return;  // an ack will call again
    SharedFrame f = std::move(*pending_shared_);
    pending_shared_.reset();
    shared_version_sent_ = f.version;
    shared_tier_sent_ = f.tier;
    shared_level_sent_ = f.level;
    if (shared_->config.metrics)
        shared_->config.metrics->frames_total.with("shared").inc();
    host_.send_frame(f.message, Outbox::Kind::stream_frame);
}

/// The shared scene changed (or this participant detached): its own view follows it.
void ReviewBinding::on_review_scene(RenderService::Snapshot state,
                                    std::shared_ptr<const json> doc) {
    if (!review_ || following_ || !host_.open())
        return;
    review_state_ = std::move(state);
    review_doc_ = std::move(doc);
    auto scene = compose_own_view();
    if (!scene) {
        own_camera_ = nullptr;
        scene = compose_own_view();
    }
    host_.show_own_view(review_state_.dataset, std::move(*scene),
                        std::max(host_.state_seq(), review_state_.state_seq));
}

std::optional<protocol::Scene> ReviewBinding::compose_own_view() const {
    if (own_camera_.is_null() || !review_doc_)
        return review_state_.scene;
    auto patched = protocol::apply_scene_patch(*review_doc_, json{{"camera", own_camera_}});
    if (!patched)
        return std::nullopt;
    return std::move(patched->scene);
}

}  // namespace tc
