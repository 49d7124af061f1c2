#pragma once
// Review sessions: one scene shown to many participants. One of them holds the floor and
// drives (its updates change the shared scene); the others follow, watching the same frames:
// one render and one encode per frame for all followers of a tier, whatever their number.
// A follower may detach to a private camera on the shared scene (its own renders, capped per
// server) and follow again. Pointers and annotations travel as vectors. Bookmarks (named
// snapshots of the scene) are kept in the BookmarkStore and outlive the session and the server.
//
// Threading: a Review is shared by the connections of its participants and by the render and
// store threads; one mutex guards it. It reaches a connection only through ReviewMember, whose
// methods must only post to the connection's strand (they are called with the lock held), so
// no lock is ever taken in the other direction while the review's is held.
// Protocol: protocol/PROTOCOL.md, "Review sessions".

#include <array>
#include <chrono>
#include <cstdint>
#include <expected>
#include <functional>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <vector>

#include <boost/asio/any_io_executor.hpp>
#include <boost/asio/steady_timer.hpp>
#include <nlohmann/json.hpp>

#include "net/auth.hpp"
#include "net/floor.hpp"
#include "net/ladder.hpp"
#include "render/render_service.hpp"
#include "tensorcast/protocol/messages.hpp"
#include "tensorcast/protocol/server_messages.hpp"

namespace tc {

class BookmarkStore;
struct Bookmark;
/// A bookmark as the protocol lists it (without its scene).
protocol::BookmarkItem bookmark_item(const Bookmark& b);

/// A frame of a review session as rendered and encoded once, shared by every follower it goes
/// to: each connection numbers its own copy of the 64-byte header and sends the payload as is.
struct SharedFrame {
    std::shared_ptr<const std::vector<std::uint8_t>> message;  // header + payload
    std::uint64_t version = 0;
    protocol::Level level = protocol::Level::full;
    protocol::Tier tier = protocol::Tier::full;
    /// Which render of the review it shows (the ladder renders one version more than once).
    std::uint64_t serial = 0;
};

/// What a review needs from a participant's connection. Every method is called with the
/// review's lock held and must only post to the connection's strand.
class ReviewMember {
  public:
    virtual ~ReviewMember() = default;
    /// A JSON text message for this participant.
    /// `replaces` (nonzero): a message of this kind still waiting to be sent is replaced by
    /// this one (the newest pointer of a participant wins: a burst never piles up).
    virtual void review_send(std::shared_ptr<const std::string> text,
                             std::uint64_t replaces = 0) = 0;
    /// A frame for this follower (newest wins: the connection may drop it for a newer one).
    virtual void review_frame(SharedFrame frame) = 0;
    /// The shared scene, for a detached participant's own renders (and when it detaches).
    virtual void review_scene(RenderService::Snapshot state,
                              std::shared_ptr<const nlohmann::json> doc) = 0;
};

struct ReviewSettings {
    std::size_t max_participants = 64;
    std::chrono::milliseconds rejoin_grace{30000};  // a vanished participant's place is kept
    std::size_t max_annotations = 256;
    /// The stream's ladder (interactive and full specs, settle) as for a connection's stream.
    RenderService::StreamLevels levels;
    int low_jpeg_quality = 50;    // tier low: the same pixels, more compressed
    int small_jpeg_quality = 75;  // tier small: half the size
};

/// Counted over every review of the server: participants detached to a private camera.
struct DetachedBudget {
    std::mutex mutex;
    std::size_t in_use = 0;
    std::size_t limit = 4;
};

class Review : public std::enable_shared_from_this<Review> {
  public:
    struct Deps {
        RenderService* renderer = nullptr;
        /// Null: bookmarks are refused (storage_failed). Its BookmarkLimits bound the saves.
        BookmarkStore* bookmarks = nullptr;
        boost::asio::any_io_executor executor;  // for the review's timers
        std::shared_ptr<DetachedBudget> detached;
        /// Called (with no review lock held) once the review has closed.
        std::function<void(const std::string& id)> on_closed;
    };
    struct Origin {
        std::string id;
        std::string name;
        DatasetLease dataset;
        nlohmann::json doc;  // the scene document it starts from (validated)
        protocol::Scene scene;
        std::string created_by;
        std::optional<std::int64_t> from_bookmark;
    };
    static std::shared_ptr<Review> create(Origin origin, ReviewSettings settings, Deps deps);
    ~Review();

    const std::string& id() const { return id_; }
    const std::string& dataset_id() const { return dataset_id_; }

    struct Who {
        std::string user;
        Role role = Role::viewer;
        std::string client;
        /// Named by a token: only such a user gets a kept place back (on an open server
        /// everyone is "anonymous", and one must not take another's place).
        bool identified = true;
    };
    struct Joined {
        ParticipantId id = 0;
        bool rejoined = false;
    };
    /// Adds a participant (`creator`: it holds the floor at once). The reply `session` (with
    /// `seq`) and the newest frame are sent to `member`. A user whose place is kept (it
    /// vanished less than rejoin_grace ago) gets it back.
    std::expected<Joined, protocol::ProtocolError> join(const std::shared_ptr<ReviewMember>& member,
                                                        const Who& who, protocol::Tier tier,
                                                        bool creator,
                                                        std::optional<std::uint64_t> seq);
    /// `vanished`: the connection is gone (its place is kept for rejoin_grace); else it left.
    void leave(ParticipantId id, bool vanished);

    /// The driver's update of the shared scene.
    std::expected<void, protocol::ProtocolError> update(ParticipantId id,
                                                        const protocol::Update& u);
    std::expected<void, protocol::ProtocolError> floor(ParticipantId id,
                                                       const protocol::FloorRequest& f);
    /// Follow or detach, tier, lossless. Detaching takes a slot of the server's DetachedBudget.
    std::expected<void, protocol::ProtocolError> view(ParticipantId id, const protocol::View& v);
    void pointer(ParticipantId id, const protocol::Pointer& p);
    std::expected<void, protocol::ProtocolError> annotate(ParticipantId id,
                                                          const protocol::Annotate& a);
    std::expected<void, protocol::ProtocolError> remove_annotation(
        ParticipantId id, const protocol::AnnotationRemove& a);
    /// Saves the scene as it is now; the `bookmark` reply goes out once the store committed.
    /// Any participant may save (viewers too), within the store's BookmarkLimits, per user (the
    /// token's name) and per session: over the rate `rate_limited`, over a quota
    /// `limit_reached`, a database fault `storage_failed`; each names the limit or the fault.
    std::expected<void, protocol::ProtocolError> save_bookmark(ParticipantId id,
                                                               const protocol::BookmarkSave& b);
    /// The driver restores a bookmark of this session's dataset (fetched from the store).
    std::expected<void, protocol::ProtocolError> restore_bookmark(
        ParticipantId id, const protocol::BookmarkRestore& b);

    /// The shared state now (for a follower's on-demand render).
    RenderService::Snapshot snapshot() const;
    std::size_t participants() const;  // present ones
    bool closed() const;
    /// Closes the review (the server shuts down): nothing more is rendered or sent.
    void close();

  private:
    Review(Origin origin, ReviewSettings settings, Deps deps);

    struct Participant {
        ParticipantId id = 0;
        Who who;
        std::weak_ptr<ReviewMember> member;  // expired or reset while away
        bool present = true;
        std::chrono::steady_clock::time_point away_since{};
        bool following = true;
        protocol::Tier tier = protocol::Tier::full;
        bool lossless = false;
        std::uint64_t last_seq = 0;  // the newest update seq it sent
    };
    using Annotation = protocol::AnnotationItem;
    using Lock = std::unique_lock<std::mutex>;

    Participant* find_locked(ParticipantId id);
    protocol::ParticipantInfo participant_info(const Participant& p) const;
    protocol::FloorStatus floor_status() const;
    protocol::SessionDescription state_locked(ParticipantId you, bool rejoined,
                                              std::optional<std::uint64_t> seq) const;
    /// Tells everyone but `except` that `p` changed (joined, left, away, back, changed).
    void broadcast_participant_locked(protocol::ParticipantChange event,
                                      const protocol::ParticipantInfo& p,
                                      ParticipantId except = 0) const;
    void send_to(const Participant& p, const std::shared_ptr<const std::string>& text,
                 std::uint64_t replaces = 0) const;
    void broadcast_locked(const nlohmann::json& j, ParticipantId except = 0,
                          std::uint64_t replaces = 0) const;
    void broadcast_floor_locked(const std::vector<FloorChange>& changes);
    void remove_locked(ParticipantId id, Lock& lock);
    void arm_grace_locked();
    void on_grace_timer();
    void maybe_close_locked(Lock& lock);
    void detach_locked(Participant& p, bool detach);
    void scene_to_detached_locked();

    // The shared stream.
    RenderService::Snapshot snapshot_locked() const;
    void changed_locked(std::optional<std::chrono::steady_clock::time_point> motion);
    void pump_locked();
    void start_render_locked();
    void on_frame(std::expected<RenderService::FrameResult, protocol::ProtocolError> r);
    void deliver_locked(const SharedFrame& f);
    bool tier_wanted_locked(protocol::Tier t) const;
    bool lossless_wanted_locked() const;
    void encode_tier_locked(protocol::Tier t);
    void on_tier_frame(protocol::Tier t, std::uint64_t serial,
                       std::expected<RenderService::FrameResult, protocol::ProtocolError> r);
    RenderService::FrameSpec tier_spec(protocol::Tier t, protocol::Level level) const;
    void send_newest_locked(Participant& p);

    const std::string id_;
    const std::string name_;
    const std::string dataset_id_;
    const std::string created_by_;
    const std::optional<std::int64_t> from_bookmark_;
    const ReviewSettings settings_;
    Deps deps_;

    mutable std::mutex mutex_;
    bool closed_ = false;
    DatasetLease dataset_;
    nlohmann::json doc_;
    protocol::Scene scene_;
    std::uint64_t state_seq_ = 0;
    std::chrono::steady_clock::time_point arrival_ = std::chrono::steady_clock::now();

    std::vector<Participant> participants_;  // in joining order
    ParticipantId next_id_ = 1;
    Floor floor_;
    std::vector<Annotation> annotations_;
    std::uint64_t next_annotation_ = 1;

    boost::asio::steady_timer settle_timer_;
    boost::asio::steady_timer grace_timer_;

    std::shared_ptr<RenderService::Latest> latest_ = std::make_shared<RenderService::Latest>();
    /// Jobs of this review are skipped once it has gone or closed (RenderService owner).
    std::shared_ptr<const int> owner_token_ = std::make_shared<const int>(0);
    bool job_ = false;  // a frame is being rendered or encoded (the full tier)
    Ladder ladder_{settings_.levels.settle};   // versions, levels, settling (net/ladder.hpp)
    std::shared_ptr<const Image> last_image_;  // the pixels of the newest frame
    protocol::FrameHeader last_header_;
    std::uint64_t last_image_version_ = 0;
    std::uint64_t last_image_serial_ = 0;  // counts the renders
    std::chrono::steady_clock::time_point last_image_arrival_{};
    std::array<std::optional<SharedFrame>, 3> newest_;  // per tier
    std::optional<SharedFrame> newest_lossless_;
    std::array<bool, 3> tier_busy_{};
    std::array<std::uint64_t, 3> tier_done_serial_{};
};

/// The server's review sessions by id.
class ReviewRegistry {
  public:
    /// A new unique session id (10 characters, lower case letters and digits).
    std::string new_id() const;
    void add(std::shared_ptr<Review> r);
    std::shared_ptr<Review> find(const std::string& id) const;
    void remove(const std::string& id);
    std::size_t size() const;
    std::vector<std::shared_ptr<Review>> all() const;

  private:
    mutable std::mutex mutex_;
    std::map<std::string, std::shared_ptr<Review>> reviews_;
};

}  // namespace tc
