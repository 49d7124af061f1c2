#include "net/outbox.hpp"

#include <cassert>
#include <iterator>

namespace tc {

Outbox::Pushed Outbox::push(Kind kind, Bytes bytes, Clock::time_point now, std::uint64_t replaces) {
    if (replaces != 0) {
        for (std::size_t i = first_unsent(); i < queue_.size(); ++i) {
            Message& m = queue_[i];
            if (m.replaces != replaces)
                continue;
            forget(m);
            if (kind == Kind::control) {
                ++control_count_;
                control_bytes_ += bytes->size();
            }
            m.kind = kind;
            m.bytes = std::move(bytes);
            return Pushed::replaced;
        }
    }
    if (kind == Kind::control) {
        // Frames are bounded on their own (renders in flight, the newest stream frame wins);
        // replies and events are what piles up when a client does not read. A reader that only
        // lags (a burst of events to a review session) catches up within the backlog time.
        const std::size_t first = first_unsent();
        const bool backlog = control_count_ >= limits_.max_control_messages &&
                             queue_.size() > first &&
                             now - queue_[first].queued_at >= limits_.backlog_time;
        if (backlog || control_bytes_ + bytes->size() > limits_.backlog_bytes)
            return Pushed::not_reading;
        ++control_count_;
        control_bytes_ += bytes->size();
    }
    queue_.push_back({kind, std::move(bytes), {}, now, replaces});
    return Pushed::queued;
}

Outbox::Pushed Outbox::push_stream_frame(Bytes bytes, Clock::time_point now) {
    for (std::size_t i = first_unsent(); i < queue_.size(); ++i) {
        if (queue_[i].kind == Kind::stream_frame) {
            queue_[i].bytes = std::move(bytes);
            return Pushed::replaced;
        }
    }
    return push(Kind::stream_frame, std::move(bytes), now);
}

std::size_t Outbox::unsent_stream_frames() const {
    std::size_t n = 0;
    for (std::size_t i = first_unsent(); i < queue_.size(); ++i)
        n += queue_[i].kind == Kind::stream_frame ? 1 : 0;
    return n;
}

Outbox::Message& Outbox::begin_write() {
    assert(!queue_.empty() && !writing_);
    writing_ = true;
    return queue_.front();
}

Outbox::Kind Outbox::end_write() {
    assert(writing_ && !queue_.empty());
    writing_ = false;
    const Kind kind = queue_.front().kind;
    forget(queue_.front());
    queue_.pop_front();
    return kind;
}

void Outbox::drop_unsent() {
    const auto first = std::next(queue_.begin(), static_cast<std::ptrdiff_t>(first_unsent()));
    for (auto it = first; it != queue_.end(); ++it)
        forget(*it);
    queue_.erase(first, queue_.end());
}

void Outbox::forget(const Message& m) {
    if (m.kind != Kind::control)
        return;
    --control_count_;
    control_bytes_ -= m.bytes->size();
}

}  // namespace tc
