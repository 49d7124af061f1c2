// Review sessions through the client against the real tensorcast-server: `drive --share`
// (keys from a pipe held open) creates a session and prints its id; `join` and `watch` see its
// shared frames (saved, in their tier) and change with the driver's keys; the floor passes with
// the driver's g, comes back with t, and is granted at once when the driver leaves; a bad id and
// a viewer's --share fail with the documented codes and say what to do.
#include <gtest/gtest.h>

#include <fcntl.h>
#include <poll.h>

#include <atomic>
#include <chrono>
#include <filesystem>
#include <fstream>
#include <mutex>
#include <regex>
#include <thread>

#include <fmt/format.h>
#include <nlohmann/json.hpp>

#include "e2e/e2e_support.hpp"
#include "frame_output.hpp"

namespace {

namespace fs = std::filesystem;
using namespace std::chrono_literals;
using namespace tc::e2e;
using nlohmann::json;

const std::string kCli = TENSORCAST_CLIENT_BIN;

std::vector<std::string> files_in(const std::string& dir) {
    std::vector<std::string> files;
    if (!fs::exists(dir))
        return files;
    for (const auto& e : fs::directory_iterator(dir))
        files.push_back(e.path().string());
    std::sort(files.begin(), files.end());
    return files;
}

/// A command line (through sh) running in the background: its standard input is a pipe the
/// test writes keys to (held open until close_input), its output (stdout and stderr) is
/// collected by a thread.
class Background {
  public:
    explicit Background(const std::string& cmd) {
        // Close-on-exec: no other child inherits the ends (the command sees its end of input
        // when the test closes it).
        int in[2], out[2];
        if (::pipe2(in, O_CLOEXEC) != 0 || ::pipe2(out, O_CLOEXEC) != 0)
            return;
        posix_spawn_file_actions_t fa;
        posix_spawn_file_actions_init(&fa);
        posix_spawn_file_actions_adddup2(&fa, in[0], STDIN_FILENO);
        posix_spawn_file_actions_adddup2(&fa, out[1], STDOUT_FILENO);
        posix_spawn_file_actions_adddup2(&fa, out[1], STDERR_FILENO);
        // Its own process group, so that a test that fails early stops all of it.
        posix_spawnattr_t attr;
        posix_spawnattr_init(&attr);
        posix_spawnattr_setflags(&attr, POSIX_SPAWN_SETPGROUP);
        posix_spawnattr_setpgroup(&attr, 0);
        std::string c = cmd;
        std::string sh = "/bin/sh", dash_c = "-c";
        char* argv[] = {sh.data(), dash_c.data(), c.data(), nullptr};
        if (posix_spawn(&pid_, "/bin/sh", &fa, &attr, argv, environ) != 0)
            pid_ = -1;
        posix_spawn_file_actions_destroy(&fa);
        posix_spawnattr_destroy(&attr);
        ::close(in[0]);
        ::close(out[1]);
        input_ = in[1];
        reader_ = std::thread([this, fd = out[0]] {
            char buf[4096];
            for (;;) {
                const ssize_t n = ::read(fd, buf, sizeof buf);
                if (n <= 0)
                    break;
                std::lock_guard lock(mu_);
                output_.append(buf, static_cast<std::size_t>(n));
            }
            ::close(fd);
        });
    }
    ~Background() {
        close_input();
        if (pid_ > 0) {
            ::kill(-pid_, SIGTERM);
            wait();
        }
        if (reader_.joinable())
            reader_.join();
    }
    void keys(const std::string& k) {
        if (input_ >= 0)
            (void)!::write(input_, k.data(), k.size());
    }
    void close_input() {
        if (input_ >= 0)
            ::close(input_);
        input_ = -1;
    }
    std::string output() {
        std::lock_guard lock(mu_);
        return output_;
    }
    /// Waits until the output matches `re` (or the time is up); returns the first match's
    /// groups.
    std::smatch wait_for(const std::string& re, std::chrono::seconds limit = 30s) {
        const auto deadline = std::chrono::steady_clock::now() + limit;
        std::smatch m;
        while (std::chrono::steady_clock::now() < deadline) {
            held_ = output();
            if (std::regex_search(held_, m, std::regex(re)))
                return m;
            std::this_thread::sleep_for(50ms);
        }
        return m;
    }
    /// Waits until `what` occurs `n` times in the output after offset `from`; returns where the
    /// n-th occurrence ends (npos when the time is up).
    std::size_t wait_count(const std::string& what, std::size_t n = 1, std::size_t from = 0,
                           std::chrono::seconds limit = 30s) {
        const auto deadline = std::chrono::steady_clock::now() + limit;
        while (std::chrono::steady_clock::now() < deadline) {
            const std::string out = output();
            std::size_t seen = 0;
            for (auto p = out.find(what, from); p != std::string::npos; p = out.find(what, p + 1)) {
                if (++seen == n)
                    return p + what.size();
            }
            std::this_thread::sleep_for(50ms);
        }
        return std::string::npos;
    }
    /// The exit status (waits for the process, at most `limit`; -1 past it).
    int wait(std::chrono::seconds limit = 60s) {
        if (pid_ <= 0)
            return status_;
        const auto deadline = std::chrono::steady_clock::now() + limit;
        int st = 0;
        while (::waitpid(pid_, &st, WNOHANG) == 0) {
            if (std::chrono::steady_clock::now() > deadline) {
                ::kill(-pid_, SIGKILL);
                ::waitpid(pid_, &st, 0);
                pid_ = -1;
                return status_ = -1;
            }
            std::this_thread::sleep_for(20ms);
        }
        pid_ = -1;
        if (reader_.joinable())
            reader_.join();
        return status_ = WIFEXITED(st) ? WEXITSTATUS(st) : -1;
    }

  private:
    pid_t pid_ = -1;
    int input_ = -1;
    int status_ = -1;
    std::thread reader_;
    std::mutex mu_;
    std::string output_;
    std::string held_;  // the text the last wait_for matched in (its smatch points into it)
};

const std::string kNoDisplay = "env -u DISPLAY -u WAYLAND_DISPLAY";

TEST(ClientSession, JoinAndWatchHaveATrueHelpAndCheckTheirOptions) {
    for (const std::string& cmd : std::vector<std::string>{"join", "watch"}) {
        const auto r = run(fmt::format("{} {} --help", kCli, cmd));
        EXPECT_EQ(r.status, 0) << cmd;
        for (const std::string& o : std::vector<std::string>{
                 "Usage: tensorcast " + cmd + " --session ID", "--tier", "--frames", "--duration",
                 "--out", "--server", "--token-file", "Exit codes: 0", "unknown session id"})
            EXPECT_NE(r.output.find(o), std::string::npos) << cmd << " --help lacks " << o;
        EXPECT_EQ(r.output.find("--request-floor") != std::string::npos, cmd == "join") << cmd;
    }
    const auto top = run(kCli + " --help");
    EXPECT_NE(top.output.find("  join "), std::string::npos);
    EXPECT_NE(top.output.find("  watch "), std::string::npos);
    const auto drive = run(kCli + " drive --help");
    for (const char* o : {"--share", "--session-name", "--spacemouse", "b                 review",
                          "grant the floor"})
        EXPECT_NE(drive.output.find(o), std::string::npos) << "drive --help lacks " << o;

    struct Usage {
        std::string args, says;
    };
    for (const Usage& u : std::vector<Usage>{
             {"join", "--session ID"},
             {"join --session x --tier huge", "--tier must be full, low or small"},
             {"join --session x --detach --request-floor", "exclude each other"},
             {"join --session x --frames 0", "--frames"},
             {"watch --session x --request-floor", "unrecognised option"},
             {"drive --session-name x", "--session-name needs --share"},
             {"drive --spacemouse-button 1=fly --spacemouse", "--spacemouse-button"},
         }) {
        const auto r = run(fmt::format("{} {}", kCli, u.args));
        EXPECT_EQ(r.status, 2) << u.args << "\n" << r.output;
        EXPECT_NE(r.output.find(u.says), std::string::npos) << u.args << "\n" << r.output;
    }
    const auto nowhere =
        run(fmt::format("{} join --session x --server ws://127.0.0.1:1 --timeout 5", kCli));
    EXPECT_EQ(nowhere.status, 3) << nowhere.output;
}

TEST(ClientSession, DriveSharesJoinAndWatchFollowAndTheFloorPasses) {
    Server server({"--bookmarks-db", ":memory:"});
    ASSERT_TRUE(server.ready());
    const TempDir dir("session_share");
    Background driver(
        fmt::format("{} {} drive --share --session-name review --server {} --size 96x72 --out {}",
                    kNoDisplay, kCli, server.url(), dir / "driver"));
    const auto sid = driver.wait_for(R"((?:^|\n)session (\S+)\n)");
    ASSERT_FALSE(sid.empty()) << driver.output();
    const std::string id = sid[1];
    EXPECT_NE(driver.output().find("tensorcast join --session " + id), std::string::npos);

    // A bad id: exit 4, and what to do.
    const auto bad = run(
        fmt::format("{} join --session nosuchsession --server {} --frames 1", kCli, server.url()));
    EXPECT_EQ(bad.status, 4) << bad.output;
    EXPECT_NE(bad.output.find("unknown_session"), std::string::npos) << bad.output;
    EXPECT_NE(bad.output.find("Check the id"), std::string::npos) << bad.output;

    // join (full tier, a bookmark at the start) and watch (small tier) at once, while the
    // driver orbits; each stops after its frames.
    const std::string join_cmd = fmt::format(
        "{} {} join --session {} --server {} --frames 4 --out {} --bookmark start "
        "< /dev/null",
        kNoDisplay, kCli, id, server.url(), dir / "join");
    const std::string watch_cmd =
        fmt::format("{} {} watch --session {} --server {} --tier small --frames 3 --out {}",
                    kNoDisplay, kCli, id, server.url(), dir / "watch");
    CommandResult joined, watched;
    std::atomic<int> done{0};
    std::thread tj([&] {
        joined = run(join_cmd);
        ++done;
    });
    std::thread tw([&] {
        watched = run(watch_cmd);
        ++done;
    });
    // Each sees the newest frame at once; then every key of the driver brings new ones.
    for (int i = 0; i < 100 && (files_in(dir / "join").empty() || files_in(dir / "watch").empty());
         ++i)
        std::this_thread::sleep_for(100ms);
    const auto first_join = files_in(dir / "join");
    ASSERT_FALSE(first_join.empty()) << driver.output();
    const std::string first_file = first_join.front();
    auto first_img = tc::cli::read_image(first_file);
    ASSERT_TRUE(first_img);
    for (int i = 0; i < 60 && done.load() < 2; ++i) {
        driver.keys("d");
        std::this_thread::sleep_for(500ms);
    }
    tj.join();
    tw.join();
    std::printf("join:\n%s\nwatch:\n%s\n", joined.output.c_str(), watched.output.c_str());
    ASSERT_EQ(joined.status, 0) << joined.output;
    ASSERT_EQ(watched.status, 0) << watched.output;
    EXPECT_NE(joined.output.find("joined session " + id + " \"review\" on phantom: you are"),
              std::string::npos)
        << joined.output;
    EXPECT_EQ(count(joined.output, ", shared tier full, state seq"), 4u) << joined.output;
    EXPECT_NE(joined.output.find("bookmark "), std::string::npos);
    EXPECT_NE(joined.output.find("saved: \"start\""), std::string::npos) << joined.output;
    EXPECT_NE(joined.output.find("4 frames (interactive"), std::string::npos) << joined.output;
    EXPECT_NE(joined.output.find("tier full 4, low 0, small 0"), std::string::npos);
    const auto join_files = files_in(dir / "join");
    ASSERT_EQ(join_files.size(), 4u);
    auto last_img = tc::cli::read_image(join_files.back());
    ASSERT_TRUE(last_img);
    EXPECT_EQ(first_img->width, 96);
    EXPECT_EQ(first_img->height, 72);
    auto diff = tc::cli::compare_images(*first_img, *last_img);
    ASSERT_TRUE(diff);
    EXPECT_GT(diff->max_abs, 30) << "the driver's keys turned the joiner's view";
    // watch: half-size frames of the small tier.
    EXPECT_EQ(count(watched.output, ", shared tier small, state seq"), 3u) << watched.output;
    const auto watch_files = files_in(dir / "watch");
    ASSERT_EQ(watch_files.size(), 3u);
    for (const auto& f : watch_files) {
        auto img = tc::cli::read_image(f);
        ASSERT_TRUE(img);
        EXPECT_EQ(img->width, 48);
        EXPECT_EQ(img->height, 36);
    }
    // The driver heard of them (participants, the bookmark); its frames are the shared ones.
    driver.wait_for("participant left: ");
    std::string out = driver.output();
    EXPECT_GE(count(out, "participant joined: "), 2u) << out;
    EXPECT_NE(out.find("saved: \"start\""), std::string::npos) << out;
    EXPECT_NE(out.find(", shared tier full"), std::string::npos) << out;

    // Detached: its own camera; the keys move only its view (its own frames, no shared bit).
    const auto det =
        run(fmt::format("printf 'ddq' | {} {} join --session {} --server {} --detach --duration 60 "
                        "--out {}",
                        kNoDisplay, kCli, id, server.url(), dir / "detached"));
    EXPECT_EQ(det.status, 0) << det.output;
    EXPECT_EQ(count(det.output, "action orbit_right"), 2u) << det.output;
    EXPECT_NE(det.output.find(", own view, state seq"), std::string::npos) << det.output;
    EXPECT_TRUE(std::regex_search(det.output, std::regex(R"(2 updates; latency p50 [0-9.]+ ms)")))
        << det.output;
    EXPECT_NE(driver.wait_count(": detached, tier full"), std::string::npos) << driver.output();

    // The floor: a joiner asks; its keys wait until the driver grants it (g).
    Background asker(
        fmt::format("{} {} join --session {} --server {} --request-floor --duration 60 --out {}",
                    kNoDisplay, kCli, id, server.url(), dir / "asker"));
    asker.keys("d");
    ASSERT_NE(driver.wait_count("floor: anonymous ("), std::string::npos)
        << driver.output() << asker.output();
    EXPECT_NE(driver.output().find("asks for it (held by you (1))"), std::string::npos)
        << driver.output();
    EXPECT_EQ(asker.output().find("update seq"), std::string::npos) << "no key before the floor";
    driver.keys("g");
    ASSERT_NE(asker.wait_count("(you have the floor)"), std::string::npos) << asker.output();
    const std::size_t moved = asker.wait_count("update seq");
    ASSERT_NE(moved, std::string::npos) << asker.output();
    ASSERT_NE(asker.wait_count("state seq", 1, moved), std::string::npos) << asker.output();
    // The driver takes it back (t) and drives again; the asker's keys change nothing now.
    driver.keys("t");
    ASSERT_NE(asker.wait_count("(you no longer have the floor)"), std::string::npos)
        << asker.output();
    ASSERT_NE(driver.wait_count("floor: taken by you (1)"), std::string::npos) << driver.output();
    driver.keys("a");
    ASSERT_NE(driver.wait_count("action orbit_left"), std::string::npos) << driver.output();
    EXPECT_NE(driver.wait_count("update seq", 1, driver.wait_count("action orbit_left")),
              std::string::npos)
        << driver.output();
    asker.keys("dq");
    EXPECT_EQ(asker.wait(), 0) << asker.output();
    const std::string a = asker.output();
    std::printf("asker:\n%s\n", a.c_str());
    EXPECT_NE(a.find("floor: handed over from anonymous (1) to you ("), std::string::npos) << a;
    EXPECT_NE(a.find("floor: taken by anonymous (1) from you ("), std::string::npos) << a;
    EXPECT_NE(a.find("keys: not holding the floor"), std::string::npos) << a;
    EXPECT_EQ(count(a, "action orbit_right"), 1u) << "the second d was refused\n" << a;
    EXPECT_TRUE(std::regex_search(a, std::regex(R"(1 updates; latency p50 [0-9.]+ ms)"))) << a;
    out = driver.output();
    EXPECT_NE(out.find("action grant_floor: to anonymous ("), std::string::npos) << out;
    EXPECT_NE(out.find("floor: taken by you (1) from anonymous ("), std::string::npos) << out;

    // A request while the driver holds the floor is granted at once when the driver leaves.
    Background next(fmt::format(
        "printf 'wq' | {} {} join --session {} --server {} --request-floor --duration 60 --out {}",
        kNoDisplay, kCli, id, server.url(), dir / "next"));
    ASSERT_NE(driver.wait_count(") asks for it", 2), std::string::npos) << driver.output();
    driver.close_input();  // end of the keys: drive waits for the settled frame and leaves
    EXPECT_EQ(driver.wait(), 0) << driver.output();
    EXPECT_EQ(next.wait(), 0) << next.output();
    const std::string n = next.output();
    EXPECT_NE(n.find("granted to you ("), std::string::npos) << n;
    EXPECT_NE(n.find("action orbit_up"), std::string::npos) << n;
    out = driver.output();
    EXPECT_NE(out.find("tensorcast drive: session " + id), std::string::npos) << out;
    EXPECT_FALSE(files_in(dir / "driver").empty());
}

TEST(ClientSession, DriveGoesOnWithoutASpaceMouse) {
    Server server;
    ASSERT_TRUE(server.ready());
    const TempDir dir("spacemouse");
    const auto r =
        run(fmt::format("printf 'dq' | {} {} drive --spacemouse --server {} --size "
                        "64x48 --out {}",
                        kNoDisplay, kCli, server.url(), dir / "f"));
    EXPECT_EQ(r.status, 0) << r.output;
    EXPECT_NE(r.output.find("SpaceMouse"), std::string::npos) << r.output;
    EXPECT_EQ(r.output.find("SpaceMouse lost"), std::string::npos) << r.output;
    EXPECT_EQ(count(r.output, "action orbit_right"), 1u) << r.output;
    EXPECT_NE(r.output.find("update seq 3: camera"), std::string::npos) << r.output;
}

TEST(ClientSession, AViewerCannotShareButMayJoin) {
    const TempDir dir("session_roles");
    auto token = [&](const std::string& name, const std::string& role) {
        const auto made = run(fmt::format("{} token {} {}", TENSORCAST_SERVER_BIN, name, role));
        EXPECT_EQ(made.status, 0) << made.output;
        const auto nl = made.output.find('\n');
        return std::pair{made.output.substr(0, nl), json::parse(made.output.substr(nl + 1))};
    };
    const auto viewer = token("dr-lee", "viewer");
    const auto presenter = token("dr-chen", "presenter");
    std::ofstream(dir / "tokens.json")
        << json{{"tokens", {viewer.second, presenter.second}}}.dump();
    Server server({"--tokens", dir / "tokens.json", "--bookmarks-db", ":memory:"});
    ASSERT_TRUE(server.ready());
    const auto refused =
        run(fmt::format("printf q | {} TENSORCAST_TOKEN={} {} drive --share --server {} --out {}",
                        kNoDisplay, viewer.first, kCli, server.url(), dir / "v"));
    EXPECT_EQ(refused.status, 4) << refused.output;
    EXPECT_NE(refused.output.find("forbidden"), std::string::npos) << refused.output;
    EXPECT_NE(refused.output.find("needs a presenter or admin token (you are dr-lee, viewer)"),
              std::string::npos)
        << refused.output;

    Background driver(
        fmt::format("{} TENSORCAST_TOKEN={} {} drive --share --server {} --size "
                    "64x48 --out {}",
                    kNoDisplay, presenter.first, kCli, server.url(), dir / "p"));
    const auto sid = driver.wait_for(R"((?:^|\n)session (\S+)\n)");
    ASSERT_FALSE(sid.empty()) << driver.output();
    const std::string id = sid[1];
    const auto w =
        run(fmt::format("{} TENSORCAST_TOKEN={} {} watch --session {} --server {} "
                        "--frames 1 --out {}",
                        kNoDisplay, viewer.first, kCli, id, server.url(), dir / "w"));
    EXPECT_EQ(w.status, 0) << w.output;
    EXPECT_NE(w.output.find("shared tier full"), std::string::npos) << w.output;
    ASSERT_FALSE(driver.wait_for("participant joined: dr-lee \\(2\\), viewer").empty())
        << driver.output();
    driver.close_input();
    EXPECT_EQ(driver.wait(), 0) << driver.output();
}

}  // namespace
