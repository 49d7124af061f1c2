#pragma once
// Review sessions on the client's side (PROTOCOL.md, "Review sessions"): what a participant
// knows of its session (who is there, who holds the floor and who asked for it, the newest
// state seq and camera), kept up to date from the server's session messages, and each message
// told as one line of text (for `tensorcast join`, `watch` and `drive --share`). Pure: no I/O.

#include <cstdint>
#include <map>
#include <optional>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "tensorcast/protocol/scene.hpp"
#include "tensorcast/protocol/server_messages.hpp"

namespace tc::cli {

/// "[0.25, 0.75] on screen", "[1.5, -2.0, 30.0] mm", or "" when the place has neither.
std::string describe_place(const protocol::Place& place);

class SessionState {
  public:
    /// From a `session` message (the reply to session_create or session_join).
    explicit SessionState(const protocol::SessionDescription& session);

    /// Applies one server message of the session (participant, floor_state, scene, pointer,
    /// annotation, annotation_removed, bookmark, bookmarks, session_left); returns the line
    /// that tells it, or "" for a message that is not one of them (or tells nothing).
    std::string apply(const protocol::ServerMessage& message);

    const std::string& id() const { return id_; }
    const std::string& name() const { return name_; }
    const std::string& dataset() const { return dataset_; }
    std::uint64_t you() const { return you_; }
    std::optional<std::uint64_t> holder() const { return holder_; }
    /// Whether this participant holds the floor.
    bool driving() const { return holder_ && *holder_ == you_; }
    /// The floor requests, oldest first.
    const std::vector<std::uint64_t>& requests() const { return requests_; }
    /// The oldest request of someone else (whom `g` grants the floor to).
    std::optional<std::uint64_t> oldest_requester() const;
    /// The newest state seq of the shared scene (from session and scene messages).
    std::uint64_t state_seq() const { return state_seq_; }
    /// The shared camera as last seen (absent until the scene has one).
    const std::optional<protocol::Camera>& camera() const { return camera_; }
    /// Set by a `scene` message that changed the camera, cleared by the caller.
    bool camera_changed = false;
    /// Participants present now.
    std::size_t present() const;
    /// "dr-lee (2)", "you (1)", or "participant 7" for one not (yet) known.
    std::string who(std::uint64_t id) const;
    /// "session k3p9 \"name\" on phantom: you are 2; 3 present; floor: dr-chen (1)".
    std::string describe() const;
    /// Set by session_left.
    bool left = false;

  private:
    void take_floor(const protocol::FloorStatus& floor);
    void take_participant(const protocol::ParticipantInfo& p);
    void take_camera(const nlohmann::json& scene);
    std::string tell(const protocol::ParticipantEvent& m);
    std::string tell(const protocol::FloorState& m);
    std::string tell(const protocol::SceneChange& m);
    std::string tell(const protocol::PointerEvent& m);
    std::string tell(const protocol::AnnotationEvent& m);
    std::string tell(const protocol::AnnotationRemoved& m);
    std::string tell(const protocol::BookmarkSaved& m);
    std::string tell(const protocol::BookmarkListing& m);
    std::string tell(const protocol::SessionLeft& m);

    std::string id_, name_, dataset_;
    std::uint64_t you_ = 0;
    std::optional<std::uint64_t> holder_;
    std::vector<std::uint64_t> requests_;
    std::uint64_t state_seq_ = 0;
    std::optional<protocol::Camera> camera_;
    struct Participant {
        std::string user;
        std::string role;
        bool present = true;
    };
    std::map<std::uint64_t, Participant> participants_;
};

}  // namespace tc::cli
