// Review sessions over loopback with real clients (the CPU reference backend; no GL, so they
// run under the sanitizers): create and join, the participant list, followers watching the
// driver's frames (one render shared by all), late join, floor control, detaching to a private
// camera and the cap on it, tiers, pointers and annotations, bookmarks (save, list, restore,
// fork), a stalled follower that delays nobody and is closed, a vanished participant getting
// its place back within the grace period, and a session closing when nobody is left.
#include <gtest/gtest.h>

#include <functional>

#include <fmt/format.h>

#include "net/auth.hpp"
#include "net/bookmarks.hpp"
#include "protocol_fixture.hpp"

namespace tc {
namespace {

using protocol::Level;

constexpr const char* kPresenter = "presenter-token-0123456789";
constexpr const char* kPresenter2 = "presenter2-token-012345678";
constexpr const char* kViewerA = "viewer-a-token-0123456789";
constexpr const char* kViewerB = "viewer-b-token-0123456789";
constexpr const char* kViewerC = "viewer-c-token-0123456789";

class SessionProtocol : public LoopbackProtocol {
  protected:
    static ServerConfig session_config() {
        ServerConfig c = base_config();
        auto tokens = TokenStore::from_json(
            json{{"tokens",
                  {{{"name", "dr-chen"}, {"role", "presenter"}, {"token", kPresenter}},
                   {{"name", "dr-roy"}, {"role", "presenter"}, {"token", kPresenter2}},
                   {{"name", "dr-lee"}, {"role", "viewer"}, {"token", kViewerA}},
                   {{"name", "dr-park"}, {"role", "viewer"}, {"token", kViewerB}},
                   {{"name", "dr-kim"}, {"role", "viewer"}, {"token", kViewerC}}}}});
        EXPECT_TRUE(tokens) << tokens.error();
        c.tokens = std::make_shared<const TokenStore>(std::move(*tokens));
        auto db = BookmarkStore::open(":memory:");
        EXPECT_TRUE(db) << db.error();
        c.bookmarks = std::move(*db);
        c.rejoin_grace = 0ms;  // by default a dropped participant leaves at once
        return c;
    }

    static void hello(client::WsClient& c, const char* token) {
        const json w = roundtrip(c, {{"type", "hello"}, {"protocol", 1}, {"token", token}});
        ASSERT_EQ(w["type"], "welcome") << w.dump();
        EXPECT_NE(std::ranges::find(w["capabilities"]["features"], "sessions"),
                  w["capabilities"]["features"].end());
    }

    /// Reads until a JSON message `pred` accepts (returned); frames before it are acked and
    /// kept in `frames`, other messages in `others`.
    static json read_until(client::WsClient& c, const std::function<bool(const json&)>& pred,
                           std::vector<Frame>* frames = nullptr,
                           std::vector<json>* others = nullptr) {
        for (;;) {
            auto m = c.read(20s);
            EXPECT_TRUE(m) << m.error();
            if (!m)
                return json();
            if (m->binary) {
                auto f = protocol::decode_frame(m->data);
                EXPECT_TRUE(f) << f.error();
                if (!f)
                    return json();
                send(c, {{"type", "ack"}, {"frame", f->header.frame_number}});
                if (frames)
                    frames->push_back({f->header, std::vector<std::uint8_t>(f->payload.begin(),
                                                                            f->payload.end())});
                continue;
            }
            json j = json::parse(m->text());
            if (pred(j))
                return j;
            if (others)
                others->push_back(std::move(j));
        }
    }
    static json read_type(client::WsClient& c, const std::string& type,
                          std::vector<Frame>* frames = nullptr,
                          std::vector<json>* others = nullptr) {
        return read_until(
            c, [&](const json& j) { return j.value("type", "") == type; }, frames, others);
    }
    static json read_error(client::WsClient& c, const std::string& code) {
        std::vector<json> others;
        json e = read_until(
            c, [&](const json& j) { return j.value("type", "") == "error"; }, nullptr, &others);
        EXPECT_EQ(e.value("code", ""), code) << e.dump();
        return e;
    }
    /// Reads (acking) until a frame showing state seq >= `seq` (JSON messages go to `others`).
    static Frame frame_showing(client::WsClient& c, std::uint64_t seq,
                               std::vector<json>* others = nullptr) {
        for (;;) {
            auto m = c.read(20s);
            EXPECT_TRUE(m) << m.error();
            if (!m)
                return {};
            if (!m->binary) {
                if (others)
                    others->push_back(json::parse(m->text()));
                continue;
            }
            auto f = protocol::decode_frame(m->data);
            EXPECT_TRUE(f) << f.error();
            if (!f)
                return {};
            send(c, {{"type", "ack"}, {"frame", f->header.frame_number}});
            if (f->header.state_seq >= seq)
                return {f->header, std::vector<std::uint8_t>(f->payload.begin(), f->payload.end())};
        }
    }

    /// The first frame showing state seq >= `seq` from the shared stream (`shared`) or from the
    /// connection's own. Right after a `view` message, frames of the stream it left may still be
    /// on the way (those the server sent before it handled the message: the rest of a quality
    /// ladder, so a few), and they come first.
    static Frame first_frame_of(client::WsClient& c, bool shared, std::uint64_t seq) {
        Frame f = frame_showing(c, seq);
        for (int i = 0; i < 10 && f.header.shared != shared; ++i)
            f = frame_showing(c, seq);
        return f;
    }

    /// The presenter's own 40x40 view of the small phantom, then a session of it: returns the
    /// session message.
    static json create(client::WsClient& p, const char* token = kPresenter, json extra = {}) {
        hello(p, token);
        EXPECT_EQ(roundtrip(p, {{"type", "load"}, {"dataset", "small"}})["type"], "loaded");
        send(p, {{"type", "update"},
                 {"seq", 1},
                 {"scene", {{"viewport", {{"width", 40}, {"height", 40}}}}}});
        json m = {{"type", "session_create"}, {"dataset", "small"}, {"seq", 2}};
        if (extra.is_object())
            m.update(extra);
        send(p, m);
        json s = read_type(p, "session");
        EXPECT_EQ(s.value("seq", 0), 2);
        return s;
    }
    static json join(client::WsClient& c, const char* token, const std::string& id,
                     const std::string& tier = "full") {
        hello(c, token);
        send(c, {{"type", "session_join"}, {"id", id}, {"tier", tier}, {"seq", 9}});
        json s = read_type(c, "session");
        EXPECT_EQ(s.value("seq", 0), 9);
        return s;
    }
    static bool has_participant(const json& session, std::uint64_t id) {
        return std::ranges::any_of(session["participants"],
                                   [&](const json& p) { return p["id"] == id; });
    }
};

TEST_F(SessionProtocol, FollowersWatchTheDriverAndALateJoinerGetsTheStateAtOnce) {
    auto& s = server(session_config());
    auto& p = connect(s);
    const json created = create(p);
    const std::string id = created["id"];
    EXPECT_EQ(id.size(), 10u);
    EXPECT_EQ(created["you"], 1);
    EXPECT_EQ(created["floor"]["holder"], 1);
    EXPECT_EQ(created["dataset"], "small");
    EXPECT_EQ(created["scene"]["viewport"]["width"], 40);  // the creator's own view
    EXPECT_EQ(s.server.review_sessions(), 1u);
    // The session has had no update yet: its frames show state seq 0.
    const Frame first = frame_showing(p, 0);
    EXPECT_EQ(first.header.state_seq, 0u);
    EXPECT_TRUE(first.header.shared);
    EXPECT_TRUE(first.header.streamed);
    EXPECT_EQ(first.header.width, 40u);

    auto& a = connect(s);
    const json ja = join(a, kViewerA, id);
    EXPECT_EQ(ja["you"], 2);
    EXPECT_FALSE(ja["rejoined"]);
    EXPECT_EQ(ja["participants"].size(), 2u);
    EXPECT_EQ(ja["floor"]["holder"], 1);
    EXPECT_EQ(ja["scene"]["viewport"]["width"], 40);
    // The newest frame at once, without any update.
    const Frame newest = frame_showing(a, 0);
    EXPECT_TRUE(newest.header.shared);
    EXPECT_EQ(newest.payload, first.payload);
    const json joined = read_type(p, "participant");
    EXPECT_EQ(joined["event"], "joined");
    EXPECT_EQ(joined["participant"]["user"], "dr-lee");
    EXPECT_EQ(joined["participant"]["role"], "viewer");

    // The driver moves: both see the frame of that state; it was rendered and encoded once
    // (the same bytes, the same server timings).
    send(p, {{"type", "update"}, {"seq", 3}, {"scene", {{"camera", camera_at(0.5)}}}});
    std::vector<json> a_texts;
    const Frame fp = frame_showing(p, 3);
    const Frame fa = frame_showing(a, 3, &a_texts);
    EXPECT_EQ(fp.header.state_seq, 3u);
    EXPECT_EQ(fa.header.state_seq, 3u);
    EXPECT_EQ(fp.payload, fa.payload);
    EXPECT_EQ(fp.header.render_ms, fa.header.render_ms);
    EXPECT_EQ(fp.header.encode_ms, fa.header.encode_ms);
    EXPECT_NE(fp.payload, first.payload);
    // The follower got the driver's patch too (to draw world-space annotations).
    ASSERT_FALSE(a_texts.empty());
    EXPECT_EQ(a_texts.front()["type"], "scene");
    EXPECT_EQ(a_texts.front()["state_seq"], 3);
    EXPECT_EQ(a_texts.front()["patch"]["camera"]["up"], json::array({0, 0, 1}));

    // A follower without the floor cannot change the scene.
    send(a, {{"type", "update"}, {"seq", 1}, {"scene", {{"camera", camera_at(1.0)}}}});
    EXPECT_EQ(read_error(a, "not_driver").value("seq", 0), 1);

    // Pointers go to the others; annotations to everyone, and to later joiners.
    send(a, {{"type", "pointer"}, {"screen", {0.25, 0.75}}, {"label", "here"}});
    const json ptr = read_type(p, "pointer");
    EXPECT_EQ(ptr["from"], 2);
    EXPECT_EQ(ptr["user"], "dr-lee");
    EXPECT_EQ(ptr["screen"], json::array({0.25, 0.75}));
    EXPECT_TRUE(ptr["visible"]);
    send(p, {{"type", "annotate"}, {"world", {1.5, -2, 30}}, {"label", "genu"}, {"seq", 4}});
    const json mine = read_type(p, "annotation");
    EXPECT_EQ(mine["seq"], 4);
    const json theirs = read_type(a, "annotation");
    EXPECT_EQ(theirs["id"], mine["id"]);
    EXPECT_EQ(theirs["world"], json::array({1.5, -2, 30}));
    EXPECT_FALSE(theirs.contains("seq"));

    auto& b = connect(s);
    const json jb = join(b, kViewerB, id);
    EXPECT_EQ(jb["state_seq"], 3);
    ASSERT_EQ(jb["annotations"].size(), 1u);
    EXPECT_EQ(jb["annotations"][0]["label"], "genu");
    EXPECT_EQ(jb["scene"]["camera"]["up"], json::array({0, 0, 1}));
    // At once, no update since: the newest frame of seq 3 (the full one, once settled).
    const Frame fb = frame_showing(b, 3);
    EXPECT_TRUE(fb.header.shared);
    EXPECT_EQ(fb.header.state_seq, 3u);

    // A follower's on-demand render shows the shared view.
    send(b, {{"type", "render"}, {"level", "full"}, {"seq", 7}});
    const Frame r = frame_showing(b, 3);
    EXPECT_FALSE(r.header.shared);
    EXPECT_EQ(r.header.request_seq, 7u);

    // Leaving is announced; the others go on.
    send(a, {{"type", "session_leave"}, {"seq", 11}});
    EXPECT_EQ(read_type(a, "session_left")["seq"], 11);
    const json left = read_until(p, [](const json& j) {
        return j.value("type", "") == "participant" && j["event"] == "left";
    });
    EXPECT_EQ(left["participant"]["id"], 2);
    send(p, {{"type", "update"}, {"seq", 5}, {"scene", {{"camera", camera_at(0.9)}}}});
    EXPECT_EQ(frame_showing(b, 5).header.state_seq, 5u);
}

TEST_F(SessionProtocol, MessagesOutsideTheirPlaceGetClearErrors) {
    auto& s = server(session_config());
    auto& v = connect(s);
    hello(v, kViewerA);
    send(v, {{"type", "session_create"}, {"dataset", "small"}, {"seq", 1}});
    EXPECT_NE(read_error(v, "forbidden")["message"].get<std::string>().find("presenter"),
              std::string::npos);
    send(v, {{"type", "session_join"}, {"id", "nosuchsess1"}});
    read_error(v, "unknown_session");
    send(v, {{"type", "floor"}, {"action", "request"}});
    read_error(v, "not_in_session");
    send(v, {{"type", "bookmark_save"}, {"name", "x"}});
    read_error(v, "not_in_session");
    send(v, {{"type", "session_join"}, {"id", "x"}, {"tier", "huge"}});
    EXPECT_EQ(read_error(v, "bad_field")["field"], "tier");

    auto& p = connect(s);
    const std::string id = create(p)["id"];
    send(p, {{"type", "load"}, {"dataset", "small"}, {"seq", 3}});
    read_error(p, "in_session");
    send(p, {{"type", "stream"}, {"enabled", true}});
    read_error(p, "in_session");
    send(p, {{"type", "session_create"}, {"dataset", "small"}});
    read_error(p, "in_session");
    send(p, {{"type", "session_create"}, {"dataset", "nope"}});
    read_error(p, "in_session");

    // A client that does not decode JPEG cannot join (sessions stream JPEG).
    auto& png = connect(s);
    ASSERT_EQ(
        roundtrip(
            png,
            {{"type", "hello"}, {"protocol", 1}, {"token", kViewerB}, {"accept", {"png"}}})["type"],
        "welcome");
    send(png, {{"type", "session_join"}, {"id", id}});
    EXPECT_EQ(read_error(png, "bad_field")["field"], "accept");
}

TEST_F(SessionProtocol, FloorControlPassesTakesAndReleasesTheDriver) {
    auto& s = server(session_config());
    auto& p = connect(s);
    const std::string id = create(p)["id"];
    auto& a = connect(s);
    auto& b = connect(s);
    join(a, kViewerA, id);  // participant 2
    join(b, kViewerB, id);  // participant 3
    auto floor_event = [](client::WsClient& c, const std::string& event) {
        return read_until(c, [&](const json& j) {
            return j.value("type", "") == "floor_state" && j["event"] == event;
        });
    };

    send(a, {{"type", "floor"}, {"action", "request"}, {"seq", 1}});
    json e = floor_event(p, "requested");
    EXPECT_EQ(e["subject"], 2);
    EXPECT_EQ(e["floor"]["holder"], 1);
    EXPECT_EQ(e["floor"]["requests"], json::array({2}));
    send(b, {{"type", "floor"}, {"action", "request"}});
    EXPECT_EQ(floor_event(p, "requested")["floor"]["requests"], json::array({2, 3}));
    send(a, {{"type", "floor"}, {"action", "request"}, {"seq", 2}});
    EXPECT_EQ(read_error(a, "floor_refused")["seq"], 2);  // already asked

    // The driver hands over to the first requester.
    send(p, {{"type", "floor"}, {"action", "grant"}, {"participant", 2}});
    e = floor_event(b, "handed_over");
    EXPECT_EQ(e["from"], 1);
    EXPECT_EQ(e["to"], 2);
    EXPECT_EQ(e["floor"]["requests"], json::array({3}));
    send(a, {{"type", "update"}, {"seq", 1}, {"scene", {{"camera", camera_at(1.1)}}}});
    EXPECT_EQ(frame_showing(p, 1).header.state_seq, 1u);  // a's seq, in everyone's frames
    send(p, {{"type", "update"}, {"seq", 9}, {"scene", {{"camera", camera_at(1.2)}}}});
    read_error(p, "not_driver");

    // A viewer may not take the floor; a presenter may.
    send(b, {{"type", "floor"}, {"action", "take"}});
    read_error(b, "forbidden");
    send(p, {{"type", "floor"}, {"action", "take"}});
    e = floor_event(a, "taken");
    EXPECT_EQ(e["from"], 2);
    EXPECT_EQ(e["to"], 1);
    send(a, {{"type", "floor"}, {"action", "release"}});
    read_error(a, "floor_refused");  // it no longer holds it

    // Releasing passes the floor to the oldest request.
    send(p, {{"type", "floor"}, {"action", "release"}});
    floor_event(b, "released");
    e = floor_event(b, "granted");
    EXPECT_EQ(e["to"], 3);
    EXPECT_EQ(e["floor"]["holder"], 3);
    floor_event(p, "granted");
    floor_event(a, "granted");

    // A driver that vanishes releases the floor at once.
    clients_[2]->close();  // b
    e = floor_event(p, "released");
    EXPECT_EQ(e["by"], 3);
    EXPECT_TRUE(e["floor"]["holder"].is_null());
    send(a, {{"type", "floor"}, {"action", "request"}});
    EXPECT_EQ(floor_event(p, "granted")["to"], 2);
}

TEST_F(SessionProtocol, DetachedViewersHaveTheirOwnCameraUpToTheServersCap) {
    ServerConfig config = session_config();
    config.max_detached = 1;
    auto& s = server(config);
    auto& p = connect(s);
    const std::string id = create(p)["id"];
    auto& a = connect(s);
    auto& b = connect(s);
    join(a, kViewerA, id);
    join(b, kViewerB, id);

    send(a, {{"type", "view"}, {"follow", false}, {"seq", 1}});
    const Frame own = first_frame_of(a, false, 0);
    EXPECT_FALSE(own.header.shared);  // its own stream now
    const json changed = read_until(p, [](const json& j) {
        return j.value("type", "") == "participant" && j["event"] == "changed";
    });
    EXPECT_FALSE(changed["participant"]["following"]);
    send(b, {{"type", "view"}, {"follow", false}, {"seq", 2}});
    EXPECT_NE(read_error(b, "limit_reached")["message"].get<std::string>().find("limit"),
              std::string::npos);

    // Its camera is its own; the rest of the scene is shared.
    send(a, {{"type", "update"}, {"seq", 5}, {"scene", {{"camera", camera_at(2.0)}}}});
    const Frame moved = frame_showing(a, 5);
    EXPECT_FALSE(moved.header.shared);
    EXPECT_NE(moved.payload, own.payload);
    send(a, {{"type", "update"}, {"seq", 6}, {"scene", {{"background", {0, 0, 0, 1}}}}});
    EXPECT_EQ(read_error(a, "not_driver")["field"], "scene.background");
    send(a, {{"type", "floor"}, {"action", "request"}});
    read_error(a, "floor_refused");

    // The driver's change of the shared scene reaches the detached view, seen from its camera.
    send(p, {{"type", "update"}, {"seq", 7}, {"scene", {{"dti", {{"weight", 0.4}}}}}});
    const Frame shared_p = frame_showing(p, 7);
    const Frame own_a = frame_showing(a, 7);
    EXPECT_FALSE(own_a.header.shared);
    EXPECT_NE(own_a.payload, shared_p.payload);  // another camera
    // Following again: the shared frame at once, and the slot is free for b.
    send(a, {{"type", "view"}, {"follow", true}});
    const Frame back = first_frame_of(a, true, 7);
    EXPECT_TRUE(back.header.shared);
    // The newest shared frame: the one the driver got at that point of the quality ladder
    // (the still frame follows the interactive one once the scene settles, so it may be either).
    Frame same_p = shared_p;
    for (int i = 0; i < 10 && same_p.header.level != back.header.level; ++i)
        same_p = frame_showing(p, 7);
    EXPECT_EQ(back.header.level, same_p.header.level);
    EXPECT_EQ(back.payload, same_p.payload);
    send(b, {{"type", "view"}, {"follow", false}});
    EXPECT_FALSE(first_frame_of(b, false, 7).header.shared);
    // The driver cannot detach.
    send(p, {{"type", "view"}, {"follow", false}});
    read_error(p, "floor_refused");
}

TEST_F(SessionProtocol, TiersComeFromTheSameRender) {
    auto& s = server(session_config());
    auto& p = connect(s);
    const std::string id = create(p)["id"];
    auto& small = connect(s);
    auto& low = connect(s);
    join(small, kViewerA, id, "small");
    join(low, kViewerB, id, "low");
    send(p, {{"type", "update"}, {"seq", 3}, {"scene", {{"camera", camera_at(0.3)}}}});
    // Wait for the still (full) frame of seq 3 in each tier.
    auto still = [](client::WsClient& c) {
        for (;;) {
            Frame f = frame_showing(c, 3);
            if (f.header.level == Level::full || f.header.width == 0)
                return f;
        }
    };
    const Frame full = still(p);
    const Frame fs = still(small);
    const Frame fl = still(low);
    EXPECT_EQ(full.header.tier, protocol::Tier::full);
    EXPECT_EQ(fs.header.tier, protocol::Tier::small);
    EXPECT_EQ(fl.header.tier, protocol::Tier::low);
    EXPECT_EQ(fs.header.width, 20u);
    EXPECT_EQ(fs.header.height, 20u);
    EXPECT_EQ(fl.header.width, 40u);
    EXPECT_TRUE(fl.header.subsampled);
    EXPECT_LT(fl.payload.size(), full.payload.size());
    // The same render: the render time is the full frame's.
    EXPECT_EQ(fs.header.render_ms, full.header.render_ms);
    EXPECT_EQ(fl.header.render_ms, full.header.render_ms);
    // Switching tier sends the newest frame in the new tier.
    send(small, {{"type", "view"}, {"tier", "full"}});
    const Frame now_full = frame_showing(small, 3);
    EXPECT_EQ(now_full.header.tier, protocol::Tier::full);
    EXPECT_EQ(now_full.header.width, 40u);
}

TEST_F(SessionProtocol, AStalledFollowerDelaysNobodyAndIsClosed) {
    ServerConfig config = session_config();
    config.stall_timeout = 1500ms;
    auto& s = server(config);
    auto& p = connect(s);
    const std::string id = create(p)["id"];
    auto& a = connect(s);
    auto& stalled = connect(s);
    join(a, kViewerA, id);
    join(stalled, kViewerB, id);  // and then it never reads again
    const auto t0 = std::chrono::steady_clock::now();
    for (int i = 0; i < 12; ++i) {
        const std::uint64_t seq = 10 + static_cast<std::uint64_t>(i);
        send(p, {{"type", "update"}, {"seq", seq}, {"scene", {{"camera", camera_at(0.2 * i)}}}});
        EXPECT_GE(frame_showing(p, seq).header.state_seq, seq);
        EXPECT_GE(frame_showing(a, seq).header.state_seq, seq);
    }
    // Twelve frames each for the others, while the stalled one had at most 2 in flight.
    // It vanishes once its frame waited stall_timeout for an ack. (a leaves now: while this
    // thread waits on the driver's connection, nobody would read a's.)
    send(a, {{"type", "session_leave"}});
    read_type(a, "session_left");
    const json away = read_until(p, [](const json& j) {
        return j.value("type", "") == "participant" && j["participant"]["user"] == "dr-park" &&
               j["event"] == "left";
    });
    EXPECT_GE(std::chrono::steady_clock::now() - t0, 1500ms);
    // What it had been sent, then the error, then the close.
    // (Read without acking: the server has closed, so an ack would fail.)
    std::size_t frames = 0;
    json err;
    while (auto m = stalled.read(5s)) {
        if (m->binary) {
            ++frames;
            continue;
        }
        const json j = json::parse(m->text());
        if (j.value("type", "") == "error") {
            err = j;
            break;
        }
    }
    EXPECT_EQ(err.value("code", ""), "not_reading") << err.dump();
    EXPECT_TRUE(err.value("fatal", false));
    EXPECT_LE(frames, 3u);
    EXPECT_FALSE(stalled.read(5s));
    EXPECT_EQ(stalled.close_code(), 4009);
}

TEST_F(SessionProtocol, AVanishedViewerGetsItsPlaceBackWithinTheGracePeriod) {
    ServerConfig config = session_config();
    config.rejoin_grace = 1500ms;
    auto& s = server(config);
    auto& p = connect(s);
    const std::string id = create(p)["id"];
    {
        auto& a = connect(s);
        const json j = join(a, kViewerA, id);
        EXPECT_EQ(j["you"], 2);
        send(a, {{"type", "view"}, {"tier", "small"}});
        read_until(p, [](const json& m) {
            return m.value("type", "") == "participant" && m["event"] == "changed";
        });
        a.close();
    }
    const json away = read_until(p, [](const json& j) {
        return j.value("type", "") == "participant" && j["event"] == "away";
    });
    EXPECT_EQ(away["participant"]["id"], 2);
    EXPECT_FALSE(away["participant"]["present"]);
    auto& again = connect(s);
    const json back = join(again, kViewerA, id);
    EXPECT_TRUE(back["rejoined"]);
    EXPECT_EQ(back["you"], 2);
    const Frame f = frame_showing(again, 0);
    EXPECT_EQ(f.header.tier, protocol::Tier::small);  // its tier was kept
    EXPECT_EQ(read_until(p,
                         [](const json& j) {
                             return j.value("type", "") == "participant" && j["event"] != "changed";
                         })["event"],
              "back");

    // Gone for longer than the grace period: it has left.
    again.close();
    read_until(p, [](const json& j) {
        return j.value("type", "") == "participant" && j["event"] == "away";
    });
    const auto t0 = std::chrono::steady_clock::now();
    const json left = read_until(p, [](const json& j) {
        return j.value("type", "") == "participant" && j["event"] == "left";
    });
    EXPECT_GE(std::chrono::steady_clock::now() - t0, 1000ms);
    EXPECT_EQ(left["participant"]["id"], 2);
    auto& late = connect(s);
    EXPECT_NE(join(late, kViewerA, id)["you"], 2);  // a new place now
}

TEST_F(SessionProtocol, ASessionWithNobodyLeftClosesAndFreesItsDataset) {
    auto& s = server(session_config());
    auto& p = connect(s);
    const std::string id = create(p)["id"];
    auto& a = connect(s);
    join(a, kViewerA, id);
    frame_showing(a, 0);
    EXPECT_EQ(s.server.review_sessions(), 1u);
    send(a, {{"type", "session_leave"}});
    read_type(a, "session_left");
    send(p, {{"type", "session_leave"}});
    read_type(p, "session_left");
    EXPECT_EQ(s.server.review_sessions(), 0u);
    auto& b = connect(s);
    hello(b, kViewerB);
    send(b, {{"type", "session_join"}, {"id", id}});
    read_error(b, "unknown_session");
    // Nothing holds the dataset any more (the store releases it when its last lease goes).
    const auto deadline = std::chrono::steady_clock::now() + 10s;
    while (store_->usage().resident > 0 && std::chrono::steady_clock::now() < deadline)
        std::this_thread::sleep_for(20ms);
    EXPECT_EQ(store_->usage().resident, 0u);
}

TEST_F(SessionProtocol, BookmarksAreSavedListedRestoredAndForked) {
    auto& s = server(session_config());
    auto& p = connect(s);
    const std::string id = create(p)["id"];
    auto& a = connect(s);
    join(a, kViewerA, id);

    send(p, {{"type", "update"}, {"seq", 3}, {"scene", {{"camera", camera_at(0.7)}}}});
    send(p, {{"type", "bookmark_save"}, {"name", "corpus callosum"}, {"seq", 4}});
    const json saved = read_type(p, "bookmark");
    EXPECT_EQ(saved["seq"], 4);
    const json bm = saved["bookmark"];
    EXPECT_EQ(bm["name"], "corpus callosum");
    EXPECT_EQ(bm["session"], id);
    EXPECT_EQ(bm["dataset"], "small");
    EXPECT_EQ(bm["created_by"], "dr-chen");
    EXPECT_GT(bm["created_at_ms"].get<std::int64_t>(), 1700000000000);
    EXPECT_EQ(read_type(a, "bookmark")["bookmark"]["id"], bm["id"]);

    send(a, {{"type", "bookmark_list"}, {"seq", 5}});
    const json list = read_type(a, "bookmarks");
    EXPECT_EQ(list["seq"], 5);
    ASSERT_EQ(list["items"].size(), 1u);
    EXPECT_EQ(list["items"][0]["id"], bm["id"]);

    // Only the driver restores.
    send(p, {{"type", "update"}, {"seq", 6}, {"scene", {{"camera", camera_at(2.5)}}}});
    const Frame elsewhere = frame_showing(p, 6);
    send(a, {{"type", "bookmark_restore"}, {"id", bm["id"]}});
    read_error(a, "not_driver");
    send(p, {{"type", "bookmark_restore"}, {"id", 987654}, {"seq", 7}});
    EXPECT_EQ(read_error(p, "unknown_bookmark")["seq"], 7);
    send(p, {{"type", "bookmark_restore"}, {"id", bm["id"]}, {"seq", 8}});
    const json restored = read_type(p, "scene");
    EXPECT_EQ(restored["seq"], 8);
    EXPECT_EQ(restored["restored"], bm["id"]);
    const json seen = read_until(
        a, [](const json& j) { return j.value("type", "") == "scene" && j.contains("restored"); });
    EXPECT_EQ(seen["scene"]["camera"], restored["scene"]["camera"]);
    EXPECT_EQ(seen["scene"]["camera"]["up"], json::array({0, 0, 1}));
    // The frames show the bookmarked view again.
    Frame f;
    for (int i = 0; i < 20 && (f.payload.empty() || f.header.level != Level::full); ++i)
        f = frame_showing(a, 6);
    EXPECT_NE(f.payload, elsewhere.payload);

    // Forking: a new session from the bookmark.
    auto& q = connect(s);
    hello(q, kPresenter2);
    send(q, {{"type", "session_create"}, {"from_bookmark", bm["id"]}, {"seq", 1}});
    const json fork = read_type(q, "session");
    EXPECT_NE(fork["id"], id);
    EXPECT_EQ(fork["from_bookmark"], bm["id"]);
    EXPECT_EQ(fork["name"], "corpus callosum");
    EXPECT_EQ(fork["scene"]["camera"], seen["scene"]["camera"]);
    EXPECT_EQ(fork["floor"]["holder"], fork["you"]);
    EXPECT_EQ(s.server.review_sessions(), 2u);
    send(q, {{"type", "session_create"}, {"from_bookmark", 424242}});
    read_error(q, "in_session");
}

// ---- bookmarks: quotas, rate, a full database (PROTOCOL.md, bookmark_save) ------------------

/// `c` with a new in-memory bookmark store that has `limits`.
ServerConfig with_bookmark_limits(ServerConfig c, const BookmarkLimits& limits) {
    auto db = BookmarkStore::open(":memory:", limits);
    EXPECT_TRUE(db) << db.error();
    if (db)
        c.bookmarks = std::move(*db);
    return c;
}

bool mentions(const json& error, const std::string& word) {
    return error.value("message", "").find(word) != std::string::npos;
}

TEST_F(SessionProtocol, BookmarkQuotasAreRefusedNamingTheLimitAndViewersCountToo) {
    BookmarkLimits limits;
    limits.per_user = 2;
    limits.per_session = 3;
    auto& s = server(with_bookmark_limits(session_config(), limits));
    auto& p = connect(s);
    const std::string id = create(p)["id"];
    auto& a = connect(s);
    join(a, kViewerA, id);
    // Reads until the reply to the save with `seq`: its `bookmark`, or an error.
    auto save = [&](client::WsClient& c, const std::string& name, int seq) {
        send(c, {{"type", "bookmark_save"}, {"name", name}, {"seq", seq}});
        return read_until(c, [&](const json& j) {
            const std::string t = j.value("type", "");
            return (t == "bookmark" && j.value("seq", -1) == seq) || t == "error";
        });
    };
    // A viewer may save, within its user's quota.
    EXPECT_EQ(save(a, "lee 0", 10)["type"], "bookmark");
    EXPECT_EQ(save(a, "lee 1", 11)["type"], "bookmark");
    const json user_full = save(a, "lee 2", 12);
    EXPECT_EQ(user_full.value("code", ""), "limit_reached") << user_full.dump();
    EXPECT_EQ(user_full["seq"], 12);
    EXPECT_FALSE(user_full["fatal"]);
    EXPECT_TRUE(mentions(user_full, "bookmarks-per-user 2")) << user_full.dump();
    EXPECT_TRUE(mentions(user_full, "dr-lee")) << user_full.dump();
    // Another user has room, but the session holds 3 at most.
    EXPECT_EQ(save(p, "chen 0", 20)["type"], "bookmark");
    const json session_full = save(p, "chen 1", 21);
    EXPECT_EQ(session_full.value("code", ""), "limit_reached") << session_full.dump();
    EXPECT_EQ(session_full["seq"], 21);
    EXPECT_TRUE(mentions(session_full, "bookmarks-per-session 3")) << session_full.dump();
    // The refused saves were stored nowhere; both connections go on.
    send(a, {{"type", "bookmark_list"}, {"seq", 13}});
    const json list = read_type(a, "bookmarks");
    EXPECT_EQ(list["seq"], 13);
    EXPECT_EQ(list["items"].size(), 3u);
}

TEST_F(SessionProtocol, BookmarkRateIsPerUserAndRefusedAsRateLimited) {
    BookmarkLimits limits;
    limits.rate_per_s = 0.01;  // no refill within the test
    limits.burst = 2;
    auto& s = server(with_bookmark_limits(session_config(), limits));
    auto& p = connect(s);
    const std::string id = create(p)["id"];
    auto& a = connect(s);
    join(a, kViewerA, id);
    auto save = [&](client::WsClient& c, const std::string& name, int seq) {
        send(c, {{"type", "bookmark_save"}, {"name", name}, {"seq", seq}});
        return read_until(c, [&](const json& j) {
            const std::string t = j.value("type", "");
            return (t == "bookmark" && j.value("seq", -1) == seq) || t == "error";
        });
    };
    EXPECT_EQ(save(p, "a", 10)["type"], "bookmark");
    EXPECT_EQ(save(p, "b", 11)["type"], "bookmark");
    const json fast = save(p, "c", 12);
    EXPECT_EQ(fast.value("code", ""), "rate_limited") << fast.dump();
    EXPECT_EQ(fast["seq"], 12);
    EXPECT_FALSE(fast["fatal"]);
    EXPECT_TRUE(mentions(fast, "bookmark-rate 0.01")) << fast.dump();
    EXPECT_TRUE(mentions(fast, "bookmark-burst 2")) << fast.dump();
    // Per user: the viewer has its own.
    EXPECT_EQ(save(a, "lee", 20)["type"], "bookmark");
    send(p, {{"type", "bookmark_list"}, {"seq", 13}});
    EXPECT_EQ(read_type(p, "bookmarks")["items"].size(), 3u);
}

TEST_F(SessionProtocol, FullBookmarkDatabaseAnswersStorageFailedAndTheServerGoesOn) {
    // A 40 KiB cap on the database (PRAGMA max_page_count): SQLITE_FULL, as from a full disk.
    BookmarkLimits limits;
    limits.max_db_bytes = 40 * 1024;
    auto& s = server(with_bookmark_limits(session_config(), limits));
    auto& p = connect(s);
    const std::string id = create(p)["id"];
    auto& a = connect(s);
    join(a, kViewerA, id);
    std::vector<json> acked;
    json failure;
    // Long names make each row take room.
    const std::string pad(180, 'x');
    for (int seq = 10; seq < 400 && failure.is_null(); ++seq) {
        send(p,
             {{"type", "bookmark_save"}, {"name", fmt::format("{} {}", seq, pad)}, {"seq", seq}});
        json r = read_until(p, [&](const json& j) {
            const std::string t = j.value("type", "");
            return (t == "bookmark" && j.value("seq", -1) == seq) || t == "error";
        });
        if (r.value("type", "") == "bookmark")
            acked.push_back(r["bookmark"]);
        else
            failure = r;
    }
    ASSERT_FALSE(failure.is_null()) << acked.size() << " saves fit in 40 KiB";
    EXPECT_GT(acked.size(), 0u);
    EXPECT_EQ(failure.value("code", ""), "storage_failed") << failure.dump();
    EXPECT_FALSE(failure["fatal"]);
    EXPECT_TRUE(failure.contains("seq")) << failure.dump();
    EXPECT_TRUE(mentions(failure, "full")) << failure.dump();
    // Everything acknowledged is listed; the viewer was told of each of those and of no other.
    send(a, {{"type", "bookmark_list"}, {"seq", 5}});
    const json list = read_type(a, "bookmarks");
    ASSERT_EQ(list["items"].size(), acked.size());
    for (std::size_t i = 0; i < acked.size(); ++i)
        EXPECT_EQ(list["items"][acked.size() - 1 - i]["id"], acked[i]["id"]);  // newest first
    // The session goes on: an annotation round trip, and the driver still drives.
    send(p, {{"type", "annotate"}, {"screen", {0.5, 0.5}}, {"label", "still here"}, {"seq", 900}});
    EXPECT_EQ(read_type(p, "annotation")["seq"], 900);
    send(p, {{"type", "update"}, {"seq", 901}, {"scene", {{"camera", camera_at(1.1)}}}});
    EXPECT_EQ(frame_showing(a, 901).header.state_seq, 901u);
}

}  // namespace
}  // namespace tc
