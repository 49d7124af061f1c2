#include "net/rate_limit.hpp"

#include <gtest/gtest.h>

#include <cmath>
#include <limits>

namespace tc {
namespace {

using namespace std::chrono_literals;
using Clock = TokenBucket::Clock;

const Clock::time_point t0 = Clock::time_point{} + 1000s;

TEST(TokenBucket, BurstThenRefill) {
    TokenBucket b(10.0, 5.0, t0);  // 10 per second, 5 at once
    for (int i = 0; i < 5; ++i)
        EXPECT_TRUE(b.try_take(t0)) << i;
    EXPECT_FALSE(b.try_take(t0));
    EXPECT_FALSE(b.try_take(t0 + 99ms));  // 0.99 of a token
    EXPECT_TRUE(b.try_take(t0 + 100ms));  // one token back
    EXPECT_FALSE(b.try_take(t0 + 100ms));
    EXPECT_TRUE(b.try_take(t0 + 300ms));  // two more back
    EXPECT_TRUE(b.try_take(t0 + 300ms));
    EXPECT_FALSE(b.try_take(t0 + 300ms));
}

TEST(TokenBucket, FailedTakeTakesNothing) {
    TokenBucket b(1.0, 3.0, t0);
    EXPECT_FALSE(b.try_take(t0, 4.0));  // above the burst: never
    EXPECT_DOUBLE_EQ(b.available(t0), 3.0);
    EXPECT_TRUE(b.try_take(t0, 2.5));
    EXPECT_FALSE(b.try_take(t0, 1.0));
    EXPECT_DOUBLE_EQ(b.available(t0), 0.5);
    EXPECT_TRUE(b.try_take(t0 + 500ms, 1.0));
    EXPECT_NEAR(b.available(t0 + 500ms), 0.0, 1e-12);
}

TEST(TokenBucket, NoOverflowAfterLongIdle) {
    TokenBucket b(1000.0, 4.0, t0);
    for (int i = 0; i < 4; ++i)
        ASSERT_TRUE(b.try_take(t0));
    const auto later = t0 + std::chrono::hours(24 * 365 * 100);
    EXPECT_DOUBLE_EQ(b.available(later), 4.0);
    for (int i = 0; i < 4; ++i)
        EXPECT_TRUE(b.try_take(later)) << i;
    EXPECT_FALSE(b.try_take(later));
    // Even from the clock's earliest to its latest time point.
    TokenBucket extreme(1e300, 2.0, Clock::time_point::min());
    ASSERT_TRUE(extreme.try_take(Clock::time_point::min(), 2.0));
    EXPECT_DOUBLE_EQ(extreme.available(Clock::time_point::max()), 2.0);
}

TEST(TokenBucket, FractionalRates) {
    // One token every 4 s.
    TokenBucket b(0.25, 1.0, t0);
    EXPECT_TRUE(b.try_take(t0));
    EXPECT_FALSE(b.try_take(t0 + 3999ms));
    EXPECT_TRUE(b.try_take(t0 + 4s));
    // A third per second, refilled in many small steps: still whole tokens on time.
    TokenBucket c(1.0 / 3.0, 1.0, t0);
    ASSERT_TRUE(c.try_take(t0));
    auto t = t0;
    for (int i = 0; i < 2999; ++i) {
        t += 1ms;
        ASSERT_FALSE(c.try_take(t)) << i;
    }
    EXPECT_TRUE(c.try_take(t + 1ms));
    // Fractional costs.
    TokenBucket d(2.0, 1.0, t0);
    EXPECT_TRUE(d.try_take(t0, 0.5));
    EXPECT_TRUE(d.try_take(t0, 0.5));
    EXPECT_FALSE(d.try_take(t0, 0.25));
    EXPECT_TRUE(d.try_take(t0 + 125ms, 0.25));
}

TEST(TokenBucket, ClockGoingBackwardsAddsNothing) {
    TokenBucket b(1.0, 1.0, t0);
    ASSERT_TRUE(b.try_take(t0 + 10s));
    EXPECT_FALSE(b.try_take(t0 + 5s));
    EXPECT_FALSE(b.try_take(t0 + 10s + 999ms));
    EXPECT_TRUE(b.try_take(t0 + 11s));
}

TEST(TokenBucket, EdgeParameters) {
    const double nan = std::numeric_limits<double>::quiet_NaN();
    TokenBucket zero_rate(0.0, 2.0, t0);
    EXPECT_TRUE(zero_rate.try_take(t0, 2.0));
    EXPECT_FALSE(zero_rate.try_take(t0 + 1000s));
    EXPECT_EQ(zero_rate.time_until(t0 + 1000s), Clock::duration::max());

    TokenBucket bad(-5.0, nan, t0);
    EXPECT_EQ(bad.rate(), 0.0);
    EXPECT_EQ(bad.burst(), 0.0);
    EXPECT_FALSE(bad.try_take(t0));

    TokenBucket b(1.0, 1.0, t0);
    EXPECT_TRUE(b.try_take(t0, 0.0));
    EXPECT_TRUE(b.try_take(t0, -3.0));
    EXPECT_FALSE(b.try_take(t0, nan));
    EXPECT_DOUBLE_EQ(b.available(t0), 1.0);  // none of those took anything
}

TEST(TokenBucket, TimeUntil) {
    TokenBucket b(4.0, 2.0, t0);
    EXPECT_EQ(b.time_until(t0), Clock::duration::zero());
    ASSERT_TRUE(b.try_take(t0, 2.0));
    EXPECT_EQ(b.time_until(t0), 250ms);
    EXPECT_EQ(b.time_until(t0, 2.0), 500ms);
    const auto wait = b.time_until(t0 + 100ms);  // 0.6 of a token at 4 per second
    EXPECT_GE(wait, 150ms);
    EXPECT_LE(wait, 150ms + 1us);
    EXPECT_EQ(b.time_until(t0, 3.0), Clock::duration::max());  // above the burst
    EXPECT_FALSE(b.try_take(t0 + 249ms));
    EXPECT_TRUE(b.try_take(t0 + 250ms));
}

// ---- MessageGate: a connection's messages over the rate --------------------------------------

TEST(MessageGate, DropsOverTheRateTellingAtMostEveryQuarterSecond) {
    MessageGate gate(10.0, 2.0, std::chrono::seconds(5), t0);
    using V = MessageGate::Verdict;
    EXPECT_EQ(gate.admit(t0), V::admit);
    EXPECT_EQ(gate.admit(t0), V::admit);
    EXPECT_EQ(gate.admit(t0), V::drop_and_tell);  // the first drop is told
    EXPECT_EQ(gate.admit(t0 + std::chrono::milliseconds(10)), V::drop);
    EXPECT_EQ(gate.admit(t0 + std::chrono::milliseconds(20)), V::drop);
    // 100 ms refill one token (10/s).
    EXPECT_EQ(gate.admit(t0 + std::chrono::milliseconds(130)), V::admit);
    EXPECT_EQ(gate.admit(t0 + std::chrono::milliseconds(140)), V::drop);
    EXPECT_EQ(gate.admit(t0 + std::chrono::milliseconds(250)), V::admit);
    EXPECT_EQ(gate.admit(t0 + std::chrono::milliseconds(260)), V::drop_and_tell);  // 260 ms on
}

TEST(MessageGate, AFloodIsOverTheRateForFloodAfterWithoutAPause) {
    using V = MessageGate::Verdict;
    MessageGate gate(1.0, 1.0, std::chrono::seconds(3), t0);
    EXPECT_EQ(gate.admit(t0), V::admit);
    // Dropping every 100 ms (the bucket's one token a second is taken as it comes back).
    V last = V::admit;
    int floods = 0;
    for (int ms = 100; ms <= 3100; ms += 100) {
        last = gate.admit(t0 + std::chrono::milliseconds(ms));
        if (last == V::flood)
            ++floods;
    }
    // Dropped from 100 ms on (a message a second still gets through): at 3,100 ms, 3 s over.
    EXPECT_EQ(last, V::flood);
    EXPECT_EQ(floods, 1);
    // A pause of more than a second ends the episode: the next drop starts a new one.
    MessageGate calm(1.0, 1.0, std::chrono::seconds(3), t0);
    EXPECT_EQ(calm.admit(t0), V::admit);
    EXPECT_EQ(calm.admit(t0 + std::chrono::milliseconds(100)), V::drop_and_tell);
    EXPECT_EQ(calm.admit(t0 + std::chrono::milliseconds(2500)), V::admit);  // refilled
    EXPECT_EQ(calm.admit(t0 + std::chrono::milliseconds(2600)), V::drop_and_tell);
    EXPECT_EQ(calm.admit(t0 + std::chrono::milliseconds(4000)), V::admit);
    EXPECT_EQ(calm.admit(t0 + std::chrono::milliseconds(4100)), V::drop_and_tell);
    // Episodes of 100 ms each, never 3 s: no flood.
    EXPECT_NE(calm.admit(t0 + std::chrono::milliseconds(4200)), V::flood);
}

}  // namespace
}  // namespace tc
