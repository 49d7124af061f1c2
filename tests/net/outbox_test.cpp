// A connection's outgoing queue (server/net/outbox.hpp) on an injected clock: the write in
// flight is never touched before its end, what replaces what, and when a client counts as not
// reading. The connection's use of it over a real socket is in the protocol tests
// (hardening_protocol_test.cpp: the non-reading floods).
#include <gtest/gtest.h>

#include <string>

#include "net/outbox.hpp"

namespace tc {
namespace {

using namespace std::chrono_literals;
using Kind = Outbox::Kind;
using Pushed = Outbox::Pushed;

const Outbox::Clock::time_point t0 = Outbox::Clock::time_point{} + 1h;

Outbox::Bytes bytes(const std::string& s) {
    return std::make_shared<const std::vector<std::uint8_t>>(s.begin(), s.end());
}

std::string text(const Outbox::Bytes& b) {
    return std::string(b->begin(), b->end());
}

Outbox small_box() {
    Outbox::Limits l;
    l.max_control_messages = 3;
    l.backlog_time = 1s;
    l.backlog_bytes = 100;
    return Outbox(l);
}

TEST(Outbox, MessagesLeaveInOrderOneWriteAtATime) {
    Outbox box = small_box();
    EXPECT_EQ(box.push(Kind::control, bytes("a"), t0), Pushed::queued);
    EXPECT_EQ(box.push(Kind::reply_frame, bytes("frame"), t0), Pushed::queued);
    EXPECT_EQ(box.size(), 2u);
    EXPECT_EQ(box.control_messages(), 1u);
    EXPECT_EQ(box.control_bytes(), 1u);
    EXPECT_FALSE(box.writing());
    EXPECT_EQ(text(box.begin_write().bytes), "a");
    EXPECT_TRUE(box.writing());
    EXPECT_EQ(box.end_write(), Kind::control);
    EXPECT_EQ(box.control_messages(), 0u);
    EXPECT_EQ(box.control_bytes(), 0u);
    EXPECT_EQ(text(box.begin_write().bytes), "frame");
    EXPECT_EQ(box.end_write(), Kind::reply_frame);
    EXPECT_TRUE(box.empty());
}

TEST(Outbox, TheMessageBeingWrittenKeepsItsBuffersUntilItsWriteEnds) {
    Outbox box = small_box();
    const auto first = bytes("being written");
    std::weak_ptr<const std::vector<std::uint8_t>> watch = first;
    box.push(Kind::stream_frame, first, t0);
    box.push(Kind::control, bytes("b"), t0);
    Outbox::Message& m = box.begin_write();
    const auto* data = m.bytes->data();
    // A newer stream frame does not replace the one in flight: it queues behind it.
    EXPECT_EQ(box.push_stream_frame(bytes("newer"), t0), Pushed::queued);
    EXPECT_EQ(box.unsent_stream_frames(), 1u);
    // A close drops everything else, not the write in flight.
    box.drop_unsent();
    EXPECT_EQ(box.size(), 1u);
    EXPECT_EQ(box.control_messages(), 0u) << "the dropped control message is not counted";
    ASSERT_FALSE(watch.expired());
    EXPECT_EQ(m.bytes->data(), data);
    EXPECT_EQ(text(m.bytes), "being written");
    EXPECT_EQ(box.end_write(), Kind::stream_frame);
    EXPECT_TRUE(box.empty());
}

TEST(Outbox, AnUnsentStreamFrameIsReplacedByTheNewestInPlace) {
    Outbox box = small_box();
    box.push(Kind::control, bytes("reply"), t0);
    EXPECT_EQ(box.push_stream_frame(bytes("frame 1"), t0), Pushed::queued);
    box.push(Kind::control, bytes("event"), t0);
    EXPECT_EQ(box.push_stream_frame(bytes("frame 2"), t0), Pushed::replaced);
    EXPECT_EQ(box.unsent_stream_frames(), 1u);
    EXPECT_EQ(text(box.begin_write().bytes), "reply");
    box.end_write();
    EXPECT_EQ(text(box.begin_write().bytes), "frame 2") << "in frame 1's place, before the event";
    box.end_write();
    EXPECT_EQ(text(box.begin_write().bytes), "event");
}

TEST(Outbox, AMessageWithATagReplacesTheUnsentOneWithThatTag) {
    Outbox box = small_box();
    box.push(Kind::control, bytes("pointer 1 of 7"), t0, 7);
    box.begin_write();  // in flight: not replaced
    EXPECT_EQ(box.push(Kind::control, bytes("pointer 2 of 7"), t0, 7), Pushed::queued);
    EXPECT_EQ(box.push(Kind::control, bytes("pointer of 8"), t0, 8), Pushed::queued);
    EXPECT_EQ(box.push(Kind::control, bytes("pointer 3 of 7!"), t0, 7), Pushed::replaced);
    EXPECT_EQ(box.size(), 3u);
    EXPECT_EQ(box.control_messages(), 3u);
    EXPECT_EQ(box.control_bytes(), std::string("pointer 1 of 7pointer 3 of 7!pointer of 8").size())
        << "the replaced message's bytes no longer count";
    box.end_write();
    EXPECT_EQ(text(box.begin_write().bytes), "pointer 3 of 7!");
}

TEST(Outbox, AClientIsNotReadingWhenItsRepliesPileUpForTheBacklogTime) {
    Outbox box = small_box();
    for (int i = 0; i < 3; ++i)
        ASSERT_EQ(box.push(Kind::control, bytes("x"), t0), Pushed::queued);
    // Three queued (the limit) but the oldest only just: a reader that lags is let catch up.
    EXPECT_EQ(box.push(Kind::control, bytes("x"), t0 + 999ms), Pushed::queued);
    // The oldest unsent one has waited the backlog time with the count over the limit.
    EXPECT_EQ(box.push(Kind::control, bytes("x"), t0 + 1s), Pushed::not_reading);
    EXPECT_EQ(box.size(), 4u) << "the refused message is not queued";
    // Frames are bounded elsewhere: they still queue.
    EXPECT_EQ(box.push(Kind::reply_frame, bytes("frame"), t0 + 1s), Pushed::queued);
}

TEST(Outbox, TheBacklogClockIsTheOldestMessageNotYetBeingWritten) {
    Outbox box = small_box();
    box.push(Kind::control, bytes("x"), t0);
    box.push(Kind::control, bytes("x"), t0 + 900ms);
    box.push(Kind::control, bytes("x"), t0 + 900ms);
    box.begin_write();  // the one from t0 is being written: a slow write, not a pile-up
    EXPECT_EQ(box.push(Kind::control, bytes("x"), t0 + 1500ms), Pushed::queued);
    EXPECT_EQ(box.push(Kind::control, bytes("x"), t0 + 1900ms), Pushed::not_reading);
}

TEST(Outbox, TooManyBytesOfRepliesIsNotReadingAtOnce) {
    Outbox box = small_box();
    EXPECT_EQ(box.push(Kind::control, bytes(std::string(60, 'a')), t0), Pushed::queued);
    EXPECT_EQ(box.push(Kind::control, bytes(std::string(40, 'b')), t0), Pushed::queued)
        << "exactly the limit";
    EXPECT_EQ(box.push(Kind::control, bytes("c"), t0), Pushed::not_reading);
    box.begin_write();
    box.end_write();  // 60 bytes written: room again
    EXPECT_EQ(box.push(Kind::control, bytes(std::string(60, 'c')), t0), Pushed::queued);
}

}  // namespace
}  // namespace tc
