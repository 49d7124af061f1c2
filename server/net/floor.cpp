#include "net/floor.hpp"

#include <fmt/format.h>

#include <algorithm>

namespace tc {

bool Floor::requested(ParticipantId who) const {
    return std::find(requests_.begin(), requests_.end(), who) != requests_.end();
}

bool Floor::unqueue(ParticipantId who) {
    const auto it = std::find(requests_.begin(), requests_.end(), who);
    if (it == requests_.end())
        return false;
    requests_.erase(it);
    return true;
}

std::vector<FloorChange> Floor::release_and_pass(ParticipantId who) {
    std::vector<FloorChange> changes;
    changes.push_back({.event = FloorEvent::released, .by = who, .from = who});
    holder_.reset();
    if (!requests_.empty()) {
        const ParticipantId next = requests_.front();
        requests_.pop_front();
        holder_ = next;
        changes.push_back({.event = FloorEvent::granted, .by = who, .to = next});
    }
    return changes;
}

std::expected<std::vector<FloorChange>, std::string> Floor::request(ParticipantId who) {
    if (holds(who))
        return std::unexpected(fmt::format("participant {} already holds the floor", who));
    if (requested(who))
        return std::unexpected(fmt::format("participant {} has already requested the floor", who));
    if (!holder_) {
        holder_ = who;
        return std::vector<FloorChange>{{.event = FloorEvent::granted, .by = who, .to = who}};
    }
    requests_.push_back(who);
    return std::vector<FloorChange>{{.event = FloorEvent::requested, .by = who, .subject = who}};
}

std::expected<std::vector<FloorChange>, std::string> Floor::cancel(ParticipantId who) {
    if (!unqueue(who))
        return std::unexpected(fmt::format("participant {} has no pending floor request", who));
    return std::vector<FloorChange>{{.event = FloorEvent::cancelled, .by = who, .subject = who}};
}

std::expected<std::vector<FloorChange>, std::string> Floor::release(ParticipantId who) {
    if (!holds(who)) {
        if (!holder_)
            return std::unexpected(
                fmt::format("participant {} cannot release the floor: nobody holds it", who));
        return std::unexpected(fmt::format(
            "participant {} cannot release the floor: participant {} holds it", who, *holder_));
    }
    return release_and_pass(who);
}

std::expected<std::vector<FloorChange>, std::string> Floor::grant(ParticipantId by,
                                                                  bool by_presenter,
                                                                  ParticipantId to) {
    if (!holds(by) && !by_presenter)
        return std::unexpected(fmt::format(
            "participant {} cannot hand over the floor: only its holder or a presenter can", by));
    if (holds(to))
        return std::unexpected(fmt::format("participant {} already holds the floor", to));
    const std::optional<ParticipantId> from = holder_;
    unqueue(to);
    holder_ = to;
    return std::vector<FloorChange>{
        {.event = FloorEvent::handed_over, .by = by, .from = from, .to = to}};
}

std::expected<std::vector<FloorChange>, std::string> Floor::deny(ParticipantId by,
                                                                 bool by_presenter,
                                                                 ParticipantId who) {
    if (!holds(by) && !by_presenter)
        return std::unexpected(
            fmt::format("participant {} cannot deny floor requests: only the floor holder or a "
                        "presenter can",
                        by));
    if (!unqueue(who))
        return std::unexpected(fmt::format("participant {} has no pending floor request", who));
    return std::vector<FloorChange>{{.event = FloorEvent::denied, .by = by, .subject = who}};
}

std::expected<std::vector<FloorChange>, std::string> Floor::take(ParticipantId by,
                                                                 bool by_presenter) {
    if (!by_presenter)
        return std::unexpected(
            fmt::format("participant {} cannot take the floor: only a presenter can", by));
    if (holds(by))
        return std::unexpected(fmt::format("participant {} already holds the floor", by));
    const std::optional<ParticipantId> from = holder_;
    unqueue(by);
    holder_ = by;
    return std::vector<FloorChange>{{.event = FloorEvent::taken, .by = by, .from = from, .to = by}};
}

std::vector<FloorChange> Floor::drop(ParticipantId who) {
    if (holds(who))
        return release_and_pass(who);  // the holder is never queued too
    if (unqueue(who))
        return {{.event = FloorEvent::cancelled, .by = who, .subject = who}};
    return {};
}

}  // namespace tc
