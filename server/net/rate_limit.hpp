#pragma once
// A token bucket: `rate` tokens per second refill it up to `burst`; each request takes `cost`.
// MessageGate: a connection's rate limit on messages (the bucket, when to tell the client it is
// over, when it counts as a flood). The caller passes the time in, so tests need no real clock.
// Not thread-safe: one per connection, used on that connection's strand (or behind the caller's
// lock).

#include <chrono>
#include <optional>

namespace tc {

class TokenBucket {
  public:
    using Clock = std::chrono::steady_clock;

    /// Starts full. A negative or NaN rate or burst counts as 0 (a rate of 0 never refills).
    TokenBucket(double rate_per_second, double burst, Clock::time_point now);

    /// Takes `cost` tokens and returns true when that many are there; otherwise takes nothing
    /// and returns false (a cost above the burst never succeeds). A cost of 0 or less succeeds
    /// and takes nothing; a NaN cost fails. Time going backwards adds nothing.
    bool try_take(Clock::time_point now, double cost = 1.0);

    /// The tokens there at `now` (refilling first), without taking any.
    double available(Clock::time_point now);

    /// How long from `now` until `cost` tokens are there (zero when they are now; max() when
    /// they never will be).
    Clock::duration time_until(Clock::time_point now, double cost = 1.0);

    double rate() const { return rate_; }
    double burst() const { return burst_; }

  private:
    void refill(Clock::time_point now);

    double rate_;
    double burst_;
    double tokens_;
    Clock::time_point last_;
};

/// A connection's messages through a token bucket: a message over the rate is dropped; the
/// client is told at most every `tell_every` (a flood of drops must not flood the replies); a
/// client over the rate for `flood_after` is a flood (the connection closes). An episode of
/// dropping lasts while drops come less than `episode_gap` apart.
class MessageGate {
  public:
    using Clock = TokenBucket::Clock;
    enum class Verdict {
        admit,          // within the rate
        drop,           // over it: dropped silently (told recently)
        drop_and_tell,  // over it: dropped, and the client is to be told
        flood,          // over it for flood_after: close the connection
    };

    MessageGate(double rate_per_second, double burst, Clock::duration flood_after,
                Clock::time_point now, Clock::duration tell_every = std::chrono::milliseconds(250),
                Clock::duration episode_gap = std::chrono::seconds(1));

    Verdict admit(Clock::time_point now);

  private:
    TokenBucket bucket_;
    Clock::duration flood_after_, tell_every_, episode_gap_;
    std::optional<Clock::time_point> over_since_;  // the episode of dropping, if in one
    Clock::time_point last_drop_{};
    std::optional<Clock::time_point> last_told_;
};

}  // namespace tc
