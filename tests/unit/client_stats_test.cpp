// Statistics of drive and bench (client_cli/stats.hpp): percentiles, motion-to-photon latency
// from the echoed state seq, frame rate.
#include <gtest/gtest.h>

#include <cmath>

#include "stats.hpp"

namespace {

using namespace std::chrono_literals;
using tc::cli::percentile;

TEST(ClientStats, NearestRankPercentiles) {
    std::vector<double> v;
    for (int i = 100; i >= 1; --i)
        v.push_back(i);  // unsorted on purpose
    EXPECT_EQ(percentile(v, 0), 1);
    EXPECT_EQ(percentile(v, 50), 50);
    EXPECT_EQ(percentile(v, 95), 95);
    EXPECT_EQ(percentile(v, 99), 99);
    EXPECT_EQ(percentile(v, 100), 100);
    EXPECT_EQ(percentile({7.0}, 99), 7.0);
    EXPECT_EQ(percentile({1, 2, 3, 4}, 50), 2);
    EXPECT_EQ(percentile({1, 2, 3, 4}, 51), 3);
    EXPECT_TRUE(std::isnan(percentile({}, 50)));
    // Monotonic in p, and always one of the values.
    std::vector<double> w{5, 1, 9, 3, 3, 12, 0.5};
    double last = -1;
    for (double p = 0; p <= 100; p += 0.5) {
        const double x = percentile(w, p);
        EXPECT_GE(x, last);
        EXPECT_NE(std::find(w.begin(), w.end(), x), w.end());
        last = x;
    }
}

TEST(ClientStats, SummaryOfValues) {
    const auto s = tc::cli::summarize({4, 1, 3, 2});
    EXPECT_EQ(s.count, 4u);
    EXPECT_EQ(s.min, 1);
    EXPECT_EQ(s.max, 4);
    EXPECT_DOUBLE_EQ(s.mean, 2.5);
    EXPECT_EQ(s.p50, 2);
    EXPECT_EQ(s.p95, 4);
    EXPECT_EQ(s.p99, 4);
    const auto none = tc::cli::summarize({});
    EXPECT_EQ(none.count, 0u);
    EXPECT_EQ(none.p99, 0);
    EXPECT_EQ(tc::cli::to_json(s)["p50"], 2);
}

TEST(ClientStats, LatencyFromTheFirstFrameThatShowsEachUpdate) {
    tc::cli::LatencyTracker t;
    const auto t0 = tc::cli::LatencyTracker::Clock::time_point{};
    t.sent(1, t0);
    t.sent(2, t0 + 10ms);
    t.sent(3, t0 + 20ms);
    EXPECT_EQ(t.pending(), 3u);
    EXPECT_EQ(t.last_sent(), 3u);
    // A frame of an older state completes nothing.
    EXPECT_TRUE(t.frame(0, t0 + 25ms).empty());
    // A frame showing state 2 completes updates 1 and 2 at once (newest-wins merging).
    auto done = t.frame(2, t0 + 30ms);
    ASSERT_EQ(done.size(), 2u);
    EXPECT_DOUBLE_EQ(done[0], 30.0);
    EXPECT_DOUBLE_EQ(done[1], 20.0);
    // Another frame of state 2 (the settled one) counts no second time.
    EXPECT_TRUE(t.frame(2, t0 + 200ms).empty());
    done = t.frame(3, t0 + 45ms);
    ASSERT_EQ(done.size(), 1u);
    EXPECT_DOUBLE_EQ(done[0], 25.0);
    EXPECT_EQ(t.pending(), 0u);
    EXPECT_EQ(t.latencies().size(), 3u);
}

TEST(ClientStats, RateOverASlidingWindow) {
    tc::cli::RateMeter r(1000ms);
    const auto t0 = tc::cli::RateMeter::Clock::time_point{};
    EXPECT_EQ(r.rate(t0), 0.0);
    for (int i = 0; i <= 10; ++i)
        r.tick(t0 + i * 50ms);  // 20 per second for half a second
    EXPECT_NEAR(r.rate(t0 + 500ms), 20.0, 1e-9);
    // Two seconds later the window is empty.
    EXPECT_EQ(r.rate(t0 + 2500ms), 0.0);
}

}  // namespace
