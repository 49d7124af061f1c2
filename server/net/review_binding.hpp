#pragma once
// A connection's part in a review session (net/review.hpp): creating and joining one, leaving,
// the messages that only a session handles (floor, annotations, pointers, bookmarks, view), and
// bookmark_list (also outside a session), the
// shared stream's frames for a follower (newest wins, within the connection's flow control) and
// a detached participant's own view of the shared scene. The protocol session (session.cpp)
// owns one and hands it the review messages; the binding reaches the connection back only
// through ReviewHost.
//
// Threading: every member runs on the connection's strand.

#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <string_view>

#include <boost/asio/any_io_executor.hpp>
#include <nlohmann/json.hpp>

#include "net/auth.hpp"
#include "net/outbox.hpp"
#include "net/review.hpp"
#include "net/session_port.hpp"
#include "render/render_service.hpp"
#include "tensorcast/protocol/messages.hpp"

namespace tc {

struct ServerShared;

/// What a review binding needs from its connection's protocol session, besides SessionPort.
class ReviewHost : public SessionPort {
  public:
    struct Caller {
        std::string user;
        Role role = Role::viewer;
        std::string client;
        std::string peer;
    };

    /// This connection as the review sees it.
    virtual std::shared_ptr<ReviewMember> member() = 0;
    virtual const Caller& identity() const = 0;

    /// False (and hello_required sent) before a valid hello.
    virtual bool require_hello(std::optional<std::uint64_t> seq) = 0;
    virtual void send_json(const nlohmann::json& j) = 0;
    virtual bool accepts_jpeg() const = 0;
    /// Stream frames being made, queued or unacknowledged (the flow control's count).
    virtual std::size_t stream_in_flight() const = 0;

    /// Later messages wait until load_finished() (a session being created loads its dataset).
    virtual void begin_load() = 0;
    virtual void load_finished() = 0;

    /// Whether the role's frames have a cost limit (cost_error can refuse).
    virtual bool frame_cost_limited() const = 0;

    /// The connection's own scene document when it shows `dataset`, else the default scene.
    virtual nlohmann::json own_doc_for(const std::string& dataset) const = 0;
    virtual std::uint64_t state_seq() const = 0;
    /// Its own stream stops (joining, following again); `forget`: and its state is dropped.
    virtual void stop_own_stream(bool forget) = 0;
    /// Joined a session: it shows `dataset` through it.
    virtual void set_dataset(DatasetLease dataset) = 0;
    /// Left: back to a connection of its own (no dataset, the default scene, no stream).
    virtual void left() = 0;
    /// Detached: its own stream starts; `lossless`: whether it wants the lossless step (none:
    /// as before).
    virtual void start_own_stream(std::optional<bool> lossless) = 0;
    virtual void set_own_lossless(bool lossless) = 0;
    /// A detached participant's own view changed: shown, at state seq `seq`.
    virtual void show_own_view(DatasetLease dataset, protocol::Scene scene, std::uint64_t seq) = 0;
};

class ReviewBinding {
  public:
    ReviewBinding(ReviewHost& host, std::shared_ptr<ServerShared> shared);
    ~ReviewBinding();
    ReviewBinding(const ReviewBinding&) = delete;
    ReviewBinding& operator=(const ReviewBinding&) = delete;

    /// In a review session.
    bool active() const { return review_ != nullptr; }
    /// In one and following its shared stream.
    bool following() const { return review_ && following_; }
    /// The session's id, in one.
    std::optional<std::string> id() const;
    /// The shared state, when following (an on-demand render shows it).
    std::optional<RenderService::Snapshot> shared_state() const;

    /// False (and in_session sent) while in a session: `what` is not allowed there.
    bool not_in_review(std::optional<std::uint64_t> seq, std::string_view what);
    /// An update while in a session (the driver's, or a detached camera); false when not in one.
    bool update(const protocol::Update& u);
    /// Sends the pending shared frame if the flow control allows (while following).
    void pump_shared();
    /// The connection is gone: its place is kept for the session's rejoin grace.
    void vanish();

    void on_message(const protocol::SessionCreate& m);
    void on_message(const protocol::SessionJoin& m);
    void on_message(const protocol::SessionLeave& m);
    void on_message(const protocol::FloorRequest& m);
    void on_message(const protocol::Annotate& m);
    void on_message(const protocol::AnnotationRemove& m);
    void on_message(const protocol::BookmarkSave& m);
    void on_message(const protocol::BookmarkRestore& m);
    void on_message(const protocol::BookmarkList& m);
    void on_message(const protocol::View& m);
    void on_message(const protocol::Pointer& m);

    // ReviewMember's deliveries, on the strand.
    void on_shared_frame(const SharedFrame& f);
    void on_review_scene(RenderService::Snapshot state, std::shared_ptr<const nlohmann::json> doc);

  private:
    bool in_review(std::optional<std::uint64_t> seq);
    bool can_review(std::optional<std::uint64_t> seq);
    ReviewSettings review_settings() const;
    void create_review(const protocol::SessionCreate& m, const std::string& dataset,
                       nlohmann::json doc);
    void on_review_loaded(const protocol::SessionCreate& m, nlohmann::json doc,
                          protocol::Scene scene,
                          std::expected<RenderService::LoadResult, protocol::ProtocolError> result);
    void join_review(const std::shared_ptr<Review>& review, protocol::Tier tier, bool creator,
                     std::optional<std::uint64_t> seq);
    void exit_review();
    /// A message that only the review session handles: its refusal comes back as the error.
    template <auto Handler, class M>
    void forward(const M& m);
    /// The shared scene with this participant's camera; none if that is invalid.
    std::optional<protocol::Scene> compose_own_view() const;
    void detached_update(const protocol::Update& u);

    ReviewHost& host_;
    std::shared_ptr<ServerShared> shared_;

    std::shared_ptr<Review> review_;
    ParticipantId member_id_ = 0;
    bool following_ = false;                     // watching the shared stream
    std::optional<SharedFrame> pending_shared_;  // newest shared frame not yet sent
    std::uint64_t shared_version_sent_ = 0;
    protocol::Tier shared_tier_sent_ = protocol::Tier::full;
    protocol::Level shared_level_sent_ = protocol::Level::full;
    std::shared_ptr<const nlohmann::json> review_doc_;  // the shared scene (while detached)
    RenderService::Snapshot review_state_;
    nlohmann::json own_camera_;  // a detached participant's camera (null: shared)
    std::uint64_t own_seq_ = 0;
};

}  // namespace tc
