#include "net/floor.hpp"

#include <gtest/gtest.h>

#include <algorithm>
#include <deque>
#include <optional>
#include <ostream>
#include <random>
#include <set>
#include <string>
#include <vector>

namespace tc {

// For gtest messages (found by argument-dependent lookup, so not in the unnamed namespace).
void PrintTo(const FloorChange& c, std::ostream* os) {
    auto opt = [](const std::optional<ParticipantId>& v) {
        return v ? std::to_string(*v) : std::string("-");
    };
    *os << to_string(c.event) << "{by=" << c.by << " from=" << opt(c.from) << " to=" << opt(c.to)
        << " subject=" << opt(c.subject) << "}";
}

namespace {

using Changes = std::vector<FloorChange>;

FloorChange granted(ParticipantId by, ParticipantId to) {
    return {.event = FloorEvent::granted, .by = by, .to = to};
}
FloorChange requested(ParticipantId who) {
    return {.event = FloorEvent::requested, .by = who, .subject = who};
}
FloorChange cancelled(ParticipantId who) {
    return {.event = FloorEvent::cancelled, .by = who, .subject = who};
}
FloorChange released(ParticipantId who) {
    return {.event = FloorEvent::released, .by = who, .from = who};
}
FloorChange handed_over(ParticipantId by, std::optional<ParticipantId> from, ParticipantId to) {
    return {.event = FloorEvent::handed_over, .by = by, .from = from, .to = to};
}
FloorChange taken(ParticipantId by, std::optional<ParticipantId> from) {
    return {.event = FloorEvent::taken, .by = by, .from = from, .to = by};
}
FloorChange denied(ParticipantId by, ParticipantId who) {
    return {.event = FloorEvent::denied, .by = by, .subject = who};
}

std::deque<ParticipantId> q(std::initializer_list<ParticipantId> ids) {
    return std::deque<ParticipantId>(ids);
}

/// Expects a refusal with a non-empty reason and no change of state.
template <class F>
void expect_refused(Floor& f, F&& op) {
    const auto holder = f.holder();
    const auto requests = f.requests();
    const auto r = op(f);
    ASSERT_FALSE(r.has_value());
    EXPECT_FALSE(r.error().empty());
    EXPECT_EQ(f.holder(), holder);
    EXPECT_EQ(f.requests(), requests);
}

/// A floor held by 1 with requests from 2 then 3.
Floor held_by_1_queue_2_3() {
    Floor f;
    EXPECT_TRUE(f.request(1));
    EXPECT_TRUE(f.request(2));
    EXPECT_TRUE(f.request(3));
    EXPECT_EQ(f.holder(), 1u);
    EXPECT_EQ(f.requests(), q({2, 3}));
    return f;
}

TEST(Floor, EventNames) {
    EXPECT_EQ(to_string(FloorEvent::granted), "granted");
    EXPECT_EQ(to_string(FloorEvent::requested), "requested");
    EXPECT_EQ(to_string(FloorEvent::cancelled), "cancelled");
    EXPECT_EQ(to_string(FloorEvent::released), "released");
    EXPECT_EQ(to_string(FloorEvent::handed_over), "handed_over");
    EXPECT_EQ(to_string(FloorEvent::taken), "taken");
    EXPECT_EQ(to_string(FloorEvent::denied), "denied");
}

TEST(Floor, StartsFree) {
    Floor f;
    EXPECT_EQ(f.holder(), std::nullopt);
    EXPECT_FALSE(f.holds(0));
    EXPECT_FALSE(f.holds(1));
    EXPECT_TRUE(f.requests().empty());
}

TEST(Floor, RequestOnFreeFloorGrantsAtOnce) {
    Floor f;
    EXPECT_EQ(f.request(7), Changes{granted(7, 7)});
    EXPECT_EQ(f.holder(), 7u);
    EXPECT_TRUE(f.holds(7));
    EXPECT_TRUE(f.requests().empty());
}

TEST(Floor, RequestOnHeldFloorQueuesOldestFirst) {
    Floor f;
    ASSERT_TRUE(f.request(1));
    EXPECT_EQ(f.request(3), Changes{requested(3)});
    EXPECT_EQ(f.request(2), Changes{requested(2)});
    EXPECT_EQ(f.holder(), 1u);
    EXPECT_EQ(f.requests(), q({3, 2}));
    EXPECT_TRUE(f.requested(3));
    EXPECT_FALSE(f.requested(1));
}

TEST(Floor, RequestRefusedForHolderAndForQueued) {
    Floor f = held_by_1_queue_2_3();
    expect_refused(f, [](Floor& x) { return x.request(1); });
    expect_refused(f, [](Floor& x) { return x.request(2); });
    expect_refused(f, [](Floor& x) { return x.request(3); });
}

TEST(Floor, Cancel) {
    Floor f = held_by_1_queue_2_3();
    EXPECT_EQ(f.cancel(2), Changes{cancelled(2)});
    EXPECT_EQ(f.requests(), q({3}));
    EXPECT_EQ(f.holder(), 1u);
}

TEST(Floor, CancelRefusedUnlessQueued) {
    Floor f = held_by_1_queue_2_3();
    expect_refused(f, [](Floor& x) { return x.cancel(1); });  // the holder
    expect_refused(f, [](Floor& x) { return x.cancel(9); });  // nobody
    Floor empty;
    expect_refused(empty, [](Floor& x) { return x.cancel(1); });
}

TEST(Floor, ReleaseWithNoRequestsFreesTheFloor) {
    Floor f;
    ASSERT_TRUE(f.request(1));
    EXPECT_EQ(f.release(1), Changes{released(1)});
    EXPECT_EQ(f.holder(), std::nullopt);
    EXPECT_TRUE(f.requests().empty());
}

TEST(Floor, ReleasePassesToOldestRequestInOrder) {
    Floor f = held_by_1_queue_2_3();
    ASSERT_TRUE(f.request(4));
    EXPECT_EQ(f.release(1), (Changes{released(1), granted(1, 2)}));
    EXPECT_EQ(f.holder(), 2u);
    EXPECT_EQ(f.requests(), q({3, 4}));
    EXPECT_EQ(f.release(2), (Changes{released(2), granted(2, 3)}));
    EXPECT_EQ(f.holder(), 3u);
    EXPECT_EQ(f.requests(), q({4}));
    EXPECT_EQ(f.release(3), (Changes{released(3), granted(3, 4)}));
    EXPECT_EQ(f.holder(), 4u);
    EXPECT_TRUE(f.requests().empty());
    EXPECT_EQ(f.release(4), Changes{released(4)});
    EXPECT_EQ(f.holder(), std::nullopt);
}

TEST(Floor, ReleaseRefusedUnlessHolder) {
    Floor f = held_by_1_queue_2_3();
    expect_refused(f, [](Floor& x) { return x.release(2); });  // queued, not holding
    expect_refused(f, [](Floor& x) { return x.release(9); });
    Floor empty;
    expect_refused(empty, [](Floor& x) { return x.release(1); });
}

TEST(Floor, GrantByHolderToQueued) {
    Floor f = held_by_1_queue_2_3();
    EXPECT_EQ(f.grant(1, false, 3), Changes{handed_over(1, 1, 3)});
    EXPECT_EQ(f.holder(), 3u);
    EXPECT_EQ(f.requests(), q({2}));  // 3 left the queue; the old holder did not join it
}

TEST(Floor, GrantByHolderToNonRequester) {
    Floor f = held_by_1_queue_2_3();
    EXPECT_EQ(f.grant(1, false, 5), Changes{handed_over(1, 1, 5)});
    EXPECT_EQ(f.holder(), 5u);
    EXPECT_EQ(f.requests(), q({2, 3}));
}

TEST(Floor, GrantByPresenterOnHeldAndFreeFloor) {
    Floor f = held_by_1_queue_2_3();
    EXPECT_EQ(f.grant(9, true, 2), Changes{handed_over(9, 1, 2)});
    EXPECT_EQ(f.holder(), 2u);
    EXPECT_EQ(f.requests(), q({3}));

    Floor free;
    EXPECT_EQ(free.grant(9, true, 4), Changes{handed_over(9, std::nullopt, 4)});
    EXPECT_EQ(free.holder(), 4u);
    // A presenter may also hand the floor to itself.
    Floor free2;
    EXPECT_EQ(free2.grant(9, true, 9), Changes{handed_over(9, std::nullopt, 9)});
    EXPECT_EQ(free2.holder(), 9u);
}

TEST(Floor, GrantRefusals) {
    Floor f = held_by_1_queue_2_3();
    // Neither holder nor presenter (queued or not).
    expect_refused(f, [](Floor& x) { return x.grant(2, false, 3); });
    expect_refused(f, [](Floor& x) { return x.grant(9, false, 3); });
    // To the current holder, by the holder or by a presenter.
    expect_refused(f, [](Floor& x) { return x.grant(1, false, 1); });
    expect_refused(f, [](Floor& x) { return x.grant(9, true, 1); });
    // A free floor cannot be granted by a non-presenter.
    Floor empty;
    expect_refused(empty, [](Floor& x) { return x.grant(1, false, 2); });
}

TEST(Floor, DenyByHolderAndByPresenter) {
    Floor f = held_by_1_queue_2_3();
    EXPECT_EQ(f.deny(1, false, 3), Changes{denied(1, 3)});
    EXPECT_EQ(f.requests(), q({2}));
    EXPECT_EQ(f.deny(9, true, 2), Changes{denied(9, 2)});
    EXPECT_TRUE(f.requests().empty());
    EXPECT_EQ(f.holder(), 1u);
}

TEST(Floor, DenyRefusals) {
    Floor f = held_by_1_queue_2_3();
    expect_refused(f, [](Floor& x) { return x.deny(2, false, 3); });  // not holder nor presenter
    expect_refused(f, [](Floor& x) { return x.deny(9, false, 2); });
    expect_refused(f, [](Floor& x) { return x.deny(1, false, 5); });  // no such request
    expect_refused(f, [](Floor& x) { return x.deny(9, true, 1); });   // the holder: no request
}

TEST(Floor, TakeFromHolderAndFreeFloor) {
    Floor f = held_by_1_queue_2_3();
    EXPECT_EQ(f.take(9, true), Changes{taken(9, 1)});
    EXPECT_EQ(f.holder(), 9u);
    EXPECT_EQ(f.requests(), q({2, 3}));

    Floor free;
    EXPECT_EQ(free.take(9, true), Changes{taken(9, std::nullopt)});
    EXPECT_EQ(free.holder(), 9u);
}

TEST(Floor, TakeRemovesTakerFromQueue) {
    Floor f = held_by_1_queue_2_3();
    EXPECT_EQ(f.take(3, true), Changes{taken(3, 1)});
    EXPECT_EQ(f.holder(), 3u);
    EXPECT_EQ(f.requests(), q({2}));
}

TEST(Floor, TakeRefusals) {
    Floor f = held_by_1_queue_2_3();
    expect_refused(f, [](Floor& x) { return x.take(2, false); });  // not a presenter
    expect_refused(f, [](Floor& x) { return x.take(1, false); });  // the holder, not presenter
    expect_refused(f, [](Floor& x) { return x.take(1, true); });   // already holds it
    Floor empty;
    expect_refused(empty, [](Floor& x) { return x.take(1, false); });
}

TEST(Floor, DropQueuedRemovesTheRequest) {
    Floor f = held_by_1_queue_2_3();
    EXPECT_EQ(f.drop(2), Changes{cancelled(2)});
    EXPECT_EQ(f.holder(), 1u);
    EXPECT_EQ(f.requests(), q({3}));
}

TEST(Floor, DropHolderPassesToOldestRequestInOrder) {
    Floor f = held_by_1_queue_2_3();
    EXPECT_EQ(f.drop(1), (Changes{released(1), granted(1, 2)}));
    EXPECT_EQ(f.holder(), 2u);
    EXPECT_EQ(f.requests(), q({3}));
    EXPECT_EQ(f.drop(2), (Changes{released(2), granted(2, 3)}));
    EXPECT_EQ(f.holder(), 3u);
    EXPECT_TRUE(f.requests().empty());
    EXPECT_EQ(f.drop(3), Changes{released(3)});
    EXPECT_EQ(f.holder(), std::nullopt);
}

TEST(Floor, DropStrangerChangesNothing) {
    Floor f = held_by_1_queue_2_3();
    EXPECT_TRUE(f.drop(9).empty());
    EXPECT_EQ(f.holder(), 1u);
    EXPECT_EQ(f.requests(), q({2, 3}));
    Floor empty;
    EXPECT_TRUE(empty.drop(1).empty());
    EXPECT_EQ(empty.holder(), std::nullopt);
}

TEST(Floor, RefusalReasonsNameTheParticipant) {
    Floor f = held_by_1_queue_2_3();
    EXPECT_NE(f.request(2).error().find('2'), std::string::npos);
    EXPECT_NE(f.release(3).error().find("holds"), std::string::npos);
    EXPECT_NE(f.take(4, false).error().find("presenter"), std::string::npos);
}

// ---------------------------------------------------------------------------------------------
// Property test: random operations over a few participants keep the invariants, and the
// reported changes, replayed step by step on a model of the state before, give the state after.

struct Model {
    std::optional<ParticipantId> holder;
    std::deque<ParticipantId> requests;
};

bool in(const std::deque<ParticipantId>& d, ParticipantId id) {
    return std::find(d.begin(), d.end(), id) != d.end();
}

void erase_from(std::deque<ParticipantId>& d, ParticipantId id) {
    d.erase(std::remove(d.begin(), d.end(), id), d.end());
}

/// Applies one change to the model, checking that it fits the state it is applied to.
void replay(Model& m, const FloorChange& c) {
    SCOPED_TRACE(::testing::PrintToString(c));
    switch (c.event) {
        case FloorEvent::granted:
            // The floor was free, and goes to `to` (the requester, or the oldest in the queue).
            ASSERT_EQ(c.from, std::nullopt);
            ASSERT_EQ(m.holder, std::nullopt);
            ASSERT_TRUE(c.to.has_value());
            ASSERT_EQ(c.subject, std::nullopt);
            if (!m.requests.empty()) {
                ASSERT_EQ(m.requests.front(), *c.to);  // an automatic pass: the oldest first
                m.requests.pop_front();
            } else {
                ASSERT_EQ(c.by, *c.to);  // a request on a free floor
            }
            m.holder = c.to;
            break;
        case FloorEvent::requested:
            ASSERT_EQ(c.subject, c.by);
            ASSERT_EQ(c.from, std::nullopt);
            ASSERT_EQ(c.to, std::nullopt);
            ASSERT_TRUE(m.holder.has_value());
            ASSERT_NE(m.holder, c.subject);
            ASSERT_FALSE(in(m.requests, *c.subject));
            m.requests.push_back(*c.subject);
            break;
        case FloorEvent::cancelled:
        case FloorEvent::denied:
            ASSERT_TRUE(c.subject.has_value());
            ASSERT_EQ(c.from, std::nullopt);
            ASSERT_EQ(c.to, std::nullopt);
            if (c.event == FloorEvent::cancelled) {
                ASSERT_EQ(c.by, *c.subject);
            }
            ASSERT_TRUE(in(m.requests, *c.subject));
            erase_from(m.requests, *c.subject);
            break;
        case FloorEvent::released:
            ASSERT_TRUE(m.holder.has_value());
            ASSERT_EQ(c.from, m.holder);
            ASSERT_EQ(c.by, *m.holder);
            ASSERT_EQ(c.to, std::nullopt);
            m.holder.reset();
            break;
        case FloorEvent::handed_over:
        case FloorEvent::taken:
            ASSERT_EQ(c.from, m.holder);
            ASSERT_TRUE(c.to.has_value());
            ASSERT_NE(m.holder, c.to);
            if (c.event == FloorEvent::taken) {
                ASSERT_EQ(c.to, c.by);
            }
            erase_from(m.requests, *c.to);
            m.holder = c.to;
            break;
    }
}

void check_invariants(const Floor& f) {
    const auto& r = f.requests();
    if (f.holder()) {
        ASSERT_FALSE(in(r, *f.holder())) << "holder " << *f.holder() << " is queued";
    }
    const std::set<ParticipantId> unique(r.begin(), r.end());
    ASSERT_EQ(unique.size(), r.size()) << "duplicate in the queue";
}

TEST(Floor, RandomOperationsKeepInvariants) {
    for (std::uint32_t seed = 1; seed <= 8; ++seed) {
        SCOPED_TRACE(::testing::Message() << "seed " << seed);
        std::mt19937 rng(seed);
        constexpr ParticipantId kParticipants = 6;
        auto pick = [&] {
            return std::uniform_int_distribution<ParticipantId>(1, kParticipants)(rng);
        };
        std::bernoulli_distribution coin(0.3);
        Floor f;
        std::size_t accepted = 0;
        std::size_t refused = 0;
        std::set<FloorEvent> seen;
        for (int step = 0; step < 4000; ++step) {
            SCOPED_TRACE(::testing::Message() << "step " << step);
            Model before{f.holder(), f.requests()};
            const ParticipantId a = pick();
            const ParticipantId b = pick();
            const bool presenter = coin(rng);
            std::expected<Changes, std::string> r;
            // request and release more often, so the queue fills and drains.
            switch (std::uniform_int_distribution<int>(0, 9)(rng)) {
                case 0:
                case 1:
                case 2:
                    r = f.request(a);
                    break;
                case 3:
                    r = f.cancel(a);
                    break;
                case 4:
                case 5:
                    r = f.release(coin(rng) && f.holder() ? *f.holder() : a);
                    break;
                case 6:
                    r = f.grant(coin(rng) && f.holder() ? *f.holder() : a, presenter, b);
                    break;
                case 7:
                    r = f.deny(a, presenter, b);
                    break;
                case 8:
                    r = f.take(a, presenter);
                    break;
                default:
                    r = f.drop(a);
                    break;
            }
            ASSERT_NO_FATAL_FAILURE(check_invariants(f));
            if (!r) {
                ++refused;
                EXPECT_FALSE(r.error().empty());
                ASSERT_EQ(f.holder(), before.holder);
                ASSERT_EQ(f.requests(), before.requests);
                continue;
            }
            ++accepted;
            ASSERT_LE(r->size(), 2u);
            Model m = before;
            for (const FloorChange& c : *r) {
                seen.insert(c.event);
                ASSERT_NO_FATAL_FAILURE(replay(m, c));
            }
            ASSERT_EQ(m.holder, f.holder());
            ASSERT_EQ(m.requests, f.requests());
            // Two changes only for a release that passes the floor on.
            if (r->size() == 2) {
                ASSERT_EQ((*r)[0].event, FloorEvent::released);
                ASSERT_EQ((*r)[1].event, FloorEvent::granted);
            }
        }
        EXPECT_GT(accepted, 1000u);
        EXPECT_GT(refused, 100u);
        EXPECT_EQ(seen.size(), 7u) << "not every event happened";
    }
}

}  // namespace
}  // namespace tc
