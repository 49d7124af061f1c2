#include "net/rate_limit.hpp"

#include <algorithm>
#include <cmath>
#include <limits>

namespace tc {
namespace {

/// Rounding slack: a bucket refilled in many small steps may end a hair below a whole token.
constexpr double kSlack = 1e-9;

double non_negative(double v) {
    return std::isnan(v) || v < 0.0 ? 0.0 : v;
}

}  // namespace

TokenBucket::TokenBucket(double rate_per_second, double burst, Clock::time_point now)
    : rate_(non_negative(rate_per_second)),
      burst_(non_negative(burst)),
      tokens_(burst_),
      last_(now) {}

void TokenBucket::refill(Clock::time_point now) {
    if (now <= last_)
        return;  // same instant, or the clock went backwards: nothing to add
    if (rate_ <= 0.0) {
        last_ = now;
        return;
    }
    // now - last_ can overflow the duration's integer for far-apart time points; then the
    // bucket is full anyway.
    Clock::rep ticks = 0;
    const bool overflow = __builtin_sub_overflow(now.time_since_epoch().count(),
                                                 last_.time_since_epoch().count(), &ticks);
    const double elapsed = overflow ? std::numeric_limits<double>::infinity()
                                    : std::chrono::duration<double>(Clock::duration(ticks)).count();
    // Capped at the burst, so a long idle time (or an infinite rate) cannot overflow it.
    const double add = elapsed * rate_;
    tokens_ = add >= burst_ - tokens_ ? burst_ : tokens_ + add;
    last_ = now;
}

bool TokenBucket::try_take(Clock::time_point now, double cost) {
    if (std::isnan(cost))
        return false;
    if (cost <= 0.0)
        return true;
    refill(now);
    if (tokens_ + kSlack < cost)
        return false;
    tokens_ = std::max(0.0, tokens_ - cost);
    return true;
}

double TokenBucket::available(Clock::time_point now) {
    refill(now);
    return tokens_;
}

TokenBucket::Clock::duration TokenBucket::time_until(Clock::time_point now, double cost) {
    if (std::isnan(cost) || cost > burst_ + kSlack)
        return Clock::duration::max();
    refill(now);
    const double missing = cost - tokens_;
    if (missing <= kSlack)
        return Clock::duration::zero();
    if (rate_ <= 0.0)
        return Clock::duration::max();
    const std::chrono::duration<double> wait(missing / rate_);
    if (wait >= Clock::duration::max())
        return Clock::duration::max();
    return std::chrono::ceil<Clock::duration>(wait);
}

MessageGate::MessageGate(double rate_per_second, double burst, Clock::duration flood_after,
                         Clock::time_point now, Clock::duration tell_every,
                         Clock::duration episode_gap)
    : bucket_(rate_per_second, burst, now),
      flood_after_(flood_after),
      tell_every_(tell_every),
      episode_gap_(episode_gap) {}

MessageGate::Verdict MessageGate::admit(Clock::time_point now) {
    if (bucket_.try_take(now))
        return Verdict::admit;
    if (!over_since_ || now - last_drop_ > episode_gap_)
        over_since_ = now;
    last_drop_ = now;
    if (now - *over_since_ >= flood_after_)
        return Verdict::flood;
    if (!last_told_ || now - *last_told_ >= tell_every_) {
        last_told_ = now;
        return Verdict::drop_and_tell;
    }
    return Verdict::drop;
}

}  // namespace tc
