#pragma once
// A token bucket: `rate` tokens per second refill it up to `burst`; each request takes `cost`.
// The caller passes the time in, so tests need no real clock. Not thread-safe: one per
// connection, used on that connection's strand (or behind the caller's lock).

#include <chrono>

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

}  // namespace tc
