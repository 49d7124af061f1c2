#pragma once
// Floor control for a review session: at most one participant holds the floor (drives the
// scene); others may queue requests for it. A pure state machine with no I/O and no clock: the
// caller (the review session, on its strand) checks who is a participant and who is a presenter,
// applies an operation and broadcasts the changes it returns. Not thread-safe.
//
// Every operation either refuses (a human-readable reason; the state is unchanged) or returns the
// changes it made, in order. Each change is one step: applied one after another they take the
// state before the call to the state after it. So a release that passes the floor on yields
// {released (from = the releaser), granted (from = none, to = the oldest requester)}.

#include <cstdint>
#include <deque>
#include <expected>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "tensorcast/protocol/server_messages.hpp"

namespace tc {

using ParticipantId = std::uint64_t;

/// The protocol's floor_state events (to_string gives their wire names).
using protocol::FloorEvent;

struct FloorChange {
    FloorEvent event;
    /// Who acted: the requester, canceller, releaser, granter, denier or taker; for the automatic
    /// pass after a release or a drop, the participant that released or left.
    ParticipantId by = 0;
    /// The previous holder, when the holder changed.
    std::optional<ParticipantId> from = std::nullopt;
    /// The new holder (granted/handed_over/taken, and an automatic pass).
    std::optional<ParticipantId> to = std::nullopt;
    /// Whose request (requested/cancelled/denied).
    std::optional<ParticipantId> subject = std::nullopt;

    friend bool operator==(const FloorChange&, const FloorChange&) = default;
};

class Floor {
  public:
    std::optional<ParticipantId> holder() const { return holder_; }
    bool holds(ParticipantId who) const { return holder_ == who; }
    /// Pending requests, oldest first. Never contains the holder, never a duplicate.
    const std::deque<ParticipantId>& requests() const { return requests_; }
    /// Whether `who` has a pending request.
    bool requested(ParticipantId who) const;

    /// A free floor goes to `who` at once ({granted, to = who}); a floor held by another queues
    /// the request ({requested, subject = who}). Refused when `who` holds the floor or has
    /// already asked.
    std::expected<std::vector<FloorChange>, std::string> request(ParticipantId who);
    /// Withdraws `who`'s pending request ({cancelled}). Refused when there is none.
    std::expected<std::vector<FloorChange>, std::string> cancel(ParticipantId who);
    /// The holder gives the floor up ({released}); it goes on to the oldest pending request
    /// ({released, granted}) or stays free. Refused unless `who` holds it.
    std::expected<std::vector<FloorChange>, std::string> release(ParticipantId who);
    /// Hands the floor to `to` ({handed_over, from = the old holder or none, to}); `to` leaves
    /// the queue. Refused unless `by` holds the floor or is a presenter, and when `to` already
    /// holds it. The caller checks that `to` is a participant.
    std::expected<std::vector<FloorChange>, std::string> grant(ParticipantId by, bool by_presenter,
                                                               ParticipantId to);
    /// Removes `who`'s pending request ({denied, subject = who}). Refused unless `by` holds the
    /// floor or is a presenter, and when `who` has no pending request.
    std::expected<std::vector<FloorChange>, std::string> deny(ParticipantId by, bool by_presenter,
                                                              ParticipantId who);
    /// A presenter takes the floor ({taken, from = the old holder or none, to = by}); `by` leaves
    /// the queue. Refused for a non-presenter and when `by` already holds it.
    std::expected<std::vector<FloorChange>, std::string> take(ParticipantId by, bool by_presenter);
    /// A participant left or disconnected: its request goes ({cancelled}); if it held the floor,
    /// the floor is released (and passed on as release() does). Never fails; may return no
    /// changes.
    std::vector<FloorChange> drop(ParticipantId who);

  private:
    /// Removes `who` from the queue; false when it was not there.
    bool unqueue(ParticipantId who);
    /// Releases the floor held by `who` and passes it to the oldest request, if any.
    std::vector<FloorChange> release_and_pass(ParticipantId who);

    std::optional<ParticipantId> holder_;
    std::deque<ParticipantId> requests_;
};

}  // namespace tc
