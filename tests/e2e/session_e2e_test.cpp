// Review sessions with the real server binary: bookmarks survive the server being killed
// (SIGKILL, while saves are in flight) and a restart: every bookmark the server acknowledged is
// there, whole, and can be forked into a new session.
#include <gtest/gtest.h>

#include <filesystem>
#include <map>

#include <fmt/format.h>
#include <nlohmann/json.hpp>

#include "e2e_support.hpp"
#include "tensorcast/protocol/frame.hpp"
#include "ws_client.hpp"

namespace {

using namespace tc::e2e;
using nlohmann::json;
using namespace std::chrono_literals;

std::unique_ptr<tc::client::WsClient> connect_to(const Server& s) {
    auto c = std::make_unique<tc::client::WsClient>();
    auto ok = c->connect({"127.0.0.1", std::to_string(s.port()), "/v1"}, 10s);
    EXPECT_TRUE(ok) << ok.error();
    return c;
}

/// The next JSON message (frames are acknowledged and skipped).
json next_json(tc::client::WsClient& c) {
    for (;;) {
        auto m = c.read(60s);
        if (!m)
            return json{{"type", "read failed"}, {"message", m.error()}};
        if (m->binary) {
            auto f = tc::protocol::decode_frame(m->data);
            if (f)
                (void)c.send_json({{"type", "ack"}, {"frame", f->header.frame_number}}, 5s);
            continue;
        }
        return json::parse(m->text());
    }
}

json camera(int i) {
    return {{"eye", {200.0 + i, -250.0, 40.0 + i}}, {"target", {0, 0, 0}}, {"up", {0, 0, 1}}};
}

TEST(SessionEndToEnd, AcknowledgedBookmarksSurviveAKilledServer) {
    const std::filesystem::path dir = temp_path("bookmarks");
    std::filesystem::remove_all(dir);
    const std::string db = (dir / "nested" / "bookmarks.db").string();  // parents are created
    std::map<std::int64_t, std::pair<std::string, json>> acknowledged;  // id -> name, camera
    std::string session;
    int sent = 0;
    {
        // Bursts of 40 saves: what is tested is durability, not the per-user rate (off here).
        Server s({"--bookmarks-db", db, "--bookmark-rate", "0"});
        ASSERT_TRUE(s.ready()) << "the server did not start";
        auto p = connect_to(s);
        ASSERT_TRUE(p->send_json({{"type", "hello"}, {"protocol", 1}}, 5s));
        ASSERT_EQ(next_json(*p)["type"], "welcome");
        ASSERT_TRUE(p->send_json({{"type", "session_create"}, {"dataset", "phantom"}}, 5s));
        json created = next_json(*p);
        while (created["type"] != "session" && created["type"] != "error" &&
               created["type"] != "read failed")
            created = next_json(*p);
        ASSERT_EQ(created["type"], "session") << created.dump();
        session = created["id"];
        // Each bookmark holds a different camera; the scene goes with it.
        auto save = [&](int i) {
            ++sent;
            ASSERT_TRUE(p->send_json(
                {{"type", "update"},
                 {"seq", i},
                 {"scene", {{"viewport", {{"width", 48}, {"height", 48}}}, {"camera", camera(i)}}}},
                5s));
            ASSERT_TRUE(p->send_json(
                {{"type", "bookmark_save"}, {"name", fmt::format("view {}", i)}, {"seq", i}}, 5s));
        };
        auto collect = [&](std::size_t until) {
            while (acknowledged.size() < until) {
                const json m = next_json(*p);
                ASSERT_NE(m["type"], "read failed") << m.dump();
                ASSERT_NE(m["type"], "error") << m.dump();
                if (m["type"] == "bookmark" && m.contains("seq")) {
                    const int i = m["seq"];
                    acknowledged[m["bookmark"]["id"]] = {m["bookmark"]["name"], camera(i)};
                }
            }
        };
        for (int i = 1; i <= 10; ++i)
            save(i);
        collect(10);
        // Saves in flight when the server is killed: the acknowledged ones must all be there.
        for (int i = 11; i <= 40; ++i)
            save(i);
        collect(15);
        s.kill_now();  // SIGKILL: no shutdown, no flush
    }
    ASSERT_GE(acknowledged.size(), 15u);

    Server again({"--bookmarks-db", db});
    ASSERT_TRUE(again.ready()) << "the server did not start on the killed server's database";
    auto c = connect_to(again);
    ASSERT_TRUE(c->send_json({{"type", "hello"}, {"protocol", 1}}, 5s));
    ASSERT_EQ(next_json(*c)["type"], "welcome");
    ASSERT_TRUE(c->send_json({{"type", "bookmark_list"}, {"session", session}, {"seq", 1}}, 5s));
    const json list = next_json(*c);
    ASSERT_EQ(list["type"], "bookmarks") << list.dump();
    std::map<std::int64_t, std::string> stored;
    for (const auto& b : list["items"]) {
        stored[b["id"]] = b["name"];
        EXPECT_EQ(b["session"], session);
        EXPECT_EQ(b["dataset"], "phantom");
    }
    for (const auto& [id, saved] : acknowledged) {
        ASSERT_TRUE(stored.contains(id)) << "acknowledged bookmark " << id << " was lost";
        EXPECT_EQ(stored[id], saved.first);
    }
    EXPECT_LE(stored.size(), static_cast<std::size_t>(sent));  // nothing made up either
    std::cout << fmt::format(
        "[ bookmarks ] {} sent, {} acknowledged before SIGKILL, {} stored after the restart\n",
        sent, acknowledged.size(), stored.size());

    // A stored bookmark forks into a new session with its whole scene.
    const auto& [id, saved] = *acknowledged.rbegin();
    ASSERT_TRUE(c->send_json({{"type", "session_create"}, {"from_bookmark", id}}, 5s));
    json fork = next_json(*c);
    while (fork["type"] != "session" && fork["type"] != "error" && fork["type"] != "read failed")
        fork = next_json(*c);
    ASSERT_EQ(fork["type"], "session") << fork.dump();
    EXPECT_NE(fork["id"], session);
    EXPECT_EQ(fork["name"], saved.first);
    EXPECT_EQ(fork["scene"]["camera"]["eye"], saved.second["eye"]);
    EXPECT_EQ(fork["scene"]["viewport"]["width"], 48);
    std::filesystem::remove_all(dir);
}

}  // namespace
