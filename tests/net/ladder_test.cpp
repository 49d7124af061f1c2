// The quality ladder (server/net/ladder.hpp) on an injected clock: each step it owes, in order,
// for a connection's stream and a review session's alike.
#include <gtest/gtest.h>

#include "net/ladder.hpp"

namespace tc {
namespace {

using namespace std::chrono_literals;
using Level = protocol::Level;
using Step = Ladder::Step;

constexpr auto kSettle = 150ms;
const Ladder::Clock::time_point t0 = Ladder::Clock::time_point{} + 1h;

TEST(Ladder, ANewStateIsRenderedAndAShownFullFrameOwesNothingMore) {
    Ladder l(kSettle);
    EXPECT_EQ(l.next(t0, true), Step::idle) << "nothing to show yet (version 0 is shown)";
    l.changed(std::nullopt);  // a load: no motion
    EXPECT_EQ(l.version(), 1u);
    EXPECT_EQ(l.next(t0, false), Step::render);
    ASSERT_TRUE(l.arrived(1, Level::full));
    EXPECT_EQ(l.next(t0, false), Step::idle);
    EXPECT_EQ(l.shown_version(), 1u);
    EXPECT_EQ(l.shown_level(), Level::full);
}

TEST(Ladder, WhileUpdatesArriveInteractiveThenOneFullFrameOnceSettled) {
    Ladder l(kSettle);
    l.changed(t0);  // an update moved the view
    EXPECT_EQ(l.next(t0, false), Step::render);
    ASSERT_TRUE(l.arrived(1, Level::interactive));
    EXPECT_EQ(l.next(t0 + 50ms, false), Step::wait);
    EXPECT_EQ(l.settle_deadline(), t0 + kSettle);
    l.changed(t0 + 100ms);  // another update: the settle time counts from it
    EXPECT_EQ(l.next(t0 + 100ms, false), Step::render);
    ASSERT_TRUE(l.arrived(2, Level::interactive));
    EXPECT_EQ(l.next(t0 + 200ms, false), Step::wait) << "100 ms since the last motion";
    EXPECT_EQ(l.settle_deadline(), t0 + 100ms + kSettle);
    EXPECT_EQ(l.next(t0 + 250ms, false), Step::render) << "settled: the full frame";
    ASSERT_TRUE(l.arrived(2, Level::full));
    EXPECT_EQ(l.next(t0 + 300ms, false), Step::idle);
}

TEST(Ladder, TheLosslessStepIsOwedOncePerFullFrameAndOnlyWhenWanted) {
    Ladder l(kSettle);
    l.changed(std::nullopt);
    ASSERT_TRUE(l.arrived(1, Level::full));
    EXPECT_EQ(l.next(t0, false), Step::idle) << "not wanted (or no pixels kept)";
    EXPECT_EQ(l.next(t0, true), Step::lossless);
    l.lossless_started();
    EXPECT_EQ(l.next(t0, true), Step::idle) << "once";
    ASSERT_TRUE(l.arrived(1, Level::lossless));
    EXPECT_EQ(l.next(t0, true), Step::idle);
    EXPECT_EQ(l.shown_level(), Level::lossless);
    // The next full frame owes it again.
    l.changed(std::nullopt);
    ASSERT_TRUE(l.arrived(2, Level::full));
    EXPECT_EQ(l.next(t0, true), Step::lossless);
}

TEST(Ladder, ALosslessFrameOfAStateThatChangedIsStale) {
    Ladder l(kSettle);
    l.changed(std::nullopt);
    ASSERT_TRUE(l.arrived(1, Level::full));
    l.lossless_started();
    l.changed(t0);  // an update while the lossless frame was encoded
    EXPECT_FALSE(l.arrived(1, Level::lossless)) << "stale: not shown";
    EXPECT_EQ(l.shown_level(), Level::full);
    EXPECT_EQ(l.next(t0, true), Step::render) << "the new state";
    // A full or interactive frame of an older state is shown (it is the newest there is).
    EXPECT_TRUE(l.arrived(1, Level::interactive));
    EXPECT_EQ(l.next(t0, false), Step::render);
}

TEST(Ladder, AFailedStateIsNotTriedAgainUntilItChanges) {
    Ladder l(kSettle);
    l.changed(t0);
    EXPECT_EQ(l.next(t0 + 1s, false), Step::render);
    l.failed();
    EXPECT_EQ(l.next(t0 + 1s, true), Step::idle);
    EXPECT_EQ(l.next(t0 + 10s, true), Step::idle);
    l.changed(t0 + 10s);
    EXPECT_EQ(l.next(t0 + 10s, false), Step::render);
}

}  // namespace
}  // namespace tc
