// soak_bench: many clients doing everything a client may do, good and bad, against the real
// tensorcast-server binary (a child process on a free loopback port, open), while the server's
// resident memory, open file descriptors and threads are sampled from /proc every second.
//
// Each of --clients workers loops until --seconds have passed: it connects, says hello, loads the
// phantom and then does one of (chosen at random, seeded): stream at a random small viewport with
// random scene features (filter count, clip-plane count, measure: every new combination is a new
// shader program, so this also drives the program cache), acknowledging each frame; render a few
// frames; send invalid messages (bad JSON, unknown types, bad fields, a 60 KB unknown member,
// binary); create a review session, let another worker join it, point and annotate, leave; stop
// reading (streaming, never acking) until the server closes it; vanish (the socket closed without
// a close frame, mid-frame). Then it disconnects and starts over.
//
// Reported: connections made, what each worker did, the server's RSS, fds and threads at the
// start (after one warm-up connection), at the peak and at the end, and idle 5 s after the
// clients stop; growth per 1000 connections (end minus start). The aim: no growth beyond the
// caches' documented bounds (the shader program cache, the phantom's textures).
//
// Exit status: 1 if the server died or stopped answering; the figures are not judged (a
// benchmark, not a test).
//
// Usage: soak_bench [--smoke] [--seconds S] [--clients N] [--seed N] [--out DIR]
#include <signal.h>
#include <spawn.h>
#include <sys/wait.h>
#include <unistd.h>

#include <atomic>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <mutex>
#include <optional>
#include <random>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include <fmt/format.h>
#include <nlohmann/json.hpp>

#include "tensorcast/protocol/frame.hpp"
#include "ws_client.hpp"

extern char** environ;

namespace {

namespace fs = std::filesystem;
using json = nlohmann::json;
using Clock = std::chrono::steady_clock;
using namespace std::chrono_literals;

struct Options {
    double seconds = 180;
    int clients = 8;
    unsigned seed = 1;
    std::optional<fs::path> out;
};

struct Sample {
    double t_s = 0;
    double rss_mb = 0;
    int fds = 0;
    int threads = 0;
    long connections = 0;
};

/// The server's RSS (MB), fds and threads from /proc.
Sample sample(pid_t pid) {
    Sample s;
    std::ifstream status(fmt::format("/proc/{}/status", pid));
    std::string line;
    while (std::getline(status, line)) {
        if (line.rfind("VmRSS:", 0) == 0)
            s.rss_mb = std::stod(line.substr(6)) / 1024.0;
        else if (line.rfind("Threads:", 0) == 0)
            s.threads = std::stoi(line.substr(8));
    }
    std::error_code ec;
    for (auto it = fs::directory_iterator(fmt::format("/proc/{}/fd", pid), ec);
         !ec && it != fs::directory_iterator(); it.increment(ec))
        ++s.fds;
    return s;
}

class ServerProcess {
  public:
    bool start() {
        int out[2];
        if (::pipe(out) != 0)
            return false;
        std::vector<std::string> args{TENSORCAST_SERVER_BIN,
                                      "serve",
                                      "--open",
                                      "--listen",
                                      "127.0.0.1:0",
                                      "--log-level",
                                      "warn",
                                      "--bookmarks-db",
                                      ":memory:",
                                      "--stall-timeout-s",
                                      "2"};
        std::vector<char*> argv;
        for (auto& a : args)
            argv.push_back(a.data());
        argv.push_back(nullptr);
        posix_spawn_file_actions_t fa;
        posix_spawn_file_actions_init(&fa);
        posix_spawn_file_actions_adddup2(&fa, out[1], STDOUT_FILENO);
        posix_spawn_file_actions_addclose(&fa, out[0]);
        const int rc = posix_spawn(&pid_, argv[0], &fa, nullptr, argv.data(), environ);
        posix_spawn_file_actions_destroy(&fa);
        ::close(out[1]);
        if (rc != 0) {
            ::close(out[0]);
            return false;
        }
        out_ = ::fdopen(out[0], "r");
        char line[512];
        while (out_ && std::fgets(line, sizeof line, out_)) {
            const std::string l(line);
            if (auto p = l.find("127.0.0.1:"); p != std::string::npos && port_.empty())
                port_ = std::to_string(std::stoi(l.substr(p + 10)));
            if (l.rfind("ready.", 0) == 0)
                return !port_.empty();
        }
        return false;
    }
    bool alive() const { return pid_ > 0 && ::kill(pid_, 0) == 0 && !exited(); }
    bool exited() const {
        int st = 0;
        return ::waitpid(pid_, &st, WNOHANG) == pid_;
    }
    /// SIGTERM, then the exit status (or -1 after 30 s).
    int stop() {
        if (pid_ <= 0)
            return -1;
        ::kill(pid_, SIGTERM);
        for (int i = 0; i < 300; ++i) {
            int st = 0;
            if (::waitpid(pid_, &st, WNOHANG) == pid_) {
                pid_ = -1;
                return WIFEXITED(st) ? WEXITSTATUS(st) : 128 + WTERMSIG(st);
            }
            std::this_thread::sleep_for(100ms);
        }
        ::kill(pid_, SIGKILL);
        ::waitpid(pid_, nullptr, 0);
        pid_ = -1;
        return -1;
    }
    ~ServerProcess() {
        if (pid_ > 0)
            stop();
        if (out_)
            std::fclose(out_);
    }
    pid_t pid() const { return pid_; }
    const std::string& port() const { return port_; }

  private:
    pid_t pid_ = -1;
    FILE* out_ = nullptr;
    std::string port_;
};

enum Action { stream_features, renders, invalid, session, stall, vanish, kActions };
constexpr const char* kActionNames[] = {"stream",  "render", "invalid",
                                        "session", "stall",  "vanish"};

struct Shared {
    std::string port;
    Clock::time_point until;
    std::atomic<long> connections{0};
    std::atomic<long> actions[kActions]{};
    std::atomic<long> frames{0};
    std::atomic<long> refused{0};  // connects that failed
    std::mutex session_mutex;
    std::string open_session;  // a session another worker may join
};

json random_scene(std::mt19937& rng) {
    std::uniform_int_distribution<int> side(48, 160), filters(0, 3), planes(0, 2), measure(0, 5);
    static constexpr const char* kMeasures[] = {"fa", "ra", "cl", "cp", "cs", "md"};
    json f = json::array();
    for (int i = 0, n = filters(rng); i < n; ++i)
        f.push_back({{"direction", {i == 0 ? 1 : 0, i == 1 ? 1 : 0, i == 2 ? 1 : 0}},
                     {"cutoff_deg", 30},
                     {"hide", i % 2 == 1}});
    json p = json::array();
    for (int i = 0, n = planes(rng); i < n; ++i)
        p.push_back({{"normal", {0, i == 0 ? 1 : 0, i == 1 ? 1 : 0}}, {"offset_mm", 5 * i}});
    const int m = measure(rng);
    json dti{{"filters", f}, {"measure", kMeasures[m]}};
    if (m == 5)  // md is in mm^2/s: a transfer function over its range
        dti["transfer"] = {{"opacity", {{0.0004, 0.0}, {0.0012, 0.4}}}};
    else
        dti["transfer"] = {{"opacity", {{0.25, 0.0}, {0.7, 0.5}}}};
    return {{"viewport", {{"width", side(rng)}, {"height", side(rng)}}},
            {"dti", dti},
            {"clip_planes", p}};
}

/// Reads until a frame or `timeout`; acks each frame read. Returns the frames read.
int read_frames(tc::client::WsClient& c, int want, std::chrono::milliseconds timeout,
                bool ack = true) {
    int frames = 0;
    const auto deadline = Clock::now() + timeout;
    while (frames < want && Clock::now() < deadline) {
        auto m = c.poll(50ms);
        if (!m)
            return frames;  // closed
        if (!*m)
            continue;
        if ((*m)->binary) {
            ++frames;
            if (ack) {
                if (auto f = tc::protocol::decode_frame((*m)->data))
                    (void)c.send_json({{"type", "ack"}, {"frame", f->header.frame_number}}, 2s);
            }
        }
    }
    return frames;
}

void worker(Shared& sh, unsigned seed) {
    std::mt19937 rng(seed);
    std::uniform_int_distribution<int> pick(0, kActions - 1);
    std::uint64_t seq = 1;
    while (Clock::now() < sh.until) {
        tc::client::WsClient c;
        if (!c.connect({"127.0.0.1", sh.port, "/v1"}, 5s)) {
            ++sh.refused;
            std::this_thread::sleep_for(100ms);
            continue;
        }
        ++sh.connections;
        if (!c.send_json({{"type", "hello"}, {"protocol", 1}, {"client", "soak"}}, 5s))
            continue;
        (void)c.read_json(10s);
        (void)c.send_json({{"type", "load"}, {"dataset", "phantom"}}, 5s);
        (void)c.read_json(60s);
        (void)c.send_json({{"type", "update"}, {"seq", ++seq}, {"scene", random_scene(rng)}}, 5s);
        const int a = pick(rng);
        ++sh.actions[a];
        switch (a) {
            case stream_features: {
                (void)c.send_json({{"type", "stream"}, {"enabled", true}}, 5s);
                for (int i = 0; i < 3; ++i) {
                    sh.frames += read_frames(c, 2, 5s);
                    (void)c.send_json({{"type", "update"},
                                       {"seq", ++seq},
                                       {"scene", {{"camera", {{"fov_deg", 25 + 5 * i}}}}}},
                                      5s);
                }
                break;
            }
            case renders:
                for (int i = 0; i < 3; ++i)
                    (void)c.send_json({{"type", "render"}, {"level", "full"}}, 5s);
                sh.frames += read_frames(c, 3, 20s, false);
                break;
            case invalid: {
                const std::string big(60000, 'x');
                for (const std::string& m :
                     {std::string("{not json"), std::string(R"({"type":"nope"})"),
                      std::string(R"({"type":"update","seq":"x","scene":{}})"),
                      std::string(R"({"type":"render","level":"ultra"})"),
                      std::string(R"({"type":"render",")") + big + R"(":1})",
                      std::string(R"({"type":"update","seq":1,"scene":{"viewport":{"width":-4}}})"),
                      std::string(R"({"type":"ack","frame":99999999})")})
                    (void)c.send_text(m, 5s);
                (void)c.send_binary({1, 2, 3}, 5s);
                for (int i = 0; i < 8; ++i)
                    (void)c.poll(50ms);
                break;
            }
            case session: {
                std::string join;
                {
                    std::lock_guard lock(sh.session_mutex);
                    join.swap(sh.open_session);
                }
                if (join.empty()) {
                    (void)c.send_json({{"type", "session_create"}, {"dataset", "phantom"}}, 5s);
                } else {
                    (void)c.send_json({{"type", "session_join"}, {"id", join}, {"tier", "small"}},
                                      5s);
                }
                const auto deadline = Clock::now() + 3s;
                while (Clock::now() < deadline) {
                    auto m = c.poll(50ms);
                    if (!m)
                        break;
                    if (*m && !(*m)->binary) {
                        const json j = json::parse((*m)->text(), nullptr, false);
                        if (j.value("type", "") == "session" && join.empty()) {
                            std::lock_guard lock(sh.session_mutex);
                            sh.open_session = j.value("id", "");
                        }
                    }
                }
                (void)c.send_json({{"type", "pointer"}, {"screen", {0.5, 0.5}}}, 2s);
                (void)c.send_json(
                    {{"type", "annotate"}, {"screen", {0.25, 0.75}}, {"label", "soak"}}, 2s);
                sh.frames += read_frames(c, 2, 2s);
                (void)c.send_json({{"type", "session_leave"}}, 2s);
                break;
            }
            case stall:
                // Streams, never reads: the server closes it (not_reading) after its stall
                // timeout, or cuts it when the replies pile up.
                (void)c.send_json({{"type", "stream"}, {"enabled", true}}, 5s);
                for (int i = 0; i < 30 && Clock::now() < sh.until; ++i) {
                    if (!c.send_json({{"type", "update"},
                                      {"seq", ++seq},
                                      {"scene", {{"camera", {{"fov_deg", 20 + i}}}}}},
                                     2s))
                        break;
                    std::this_thread::sleep_for(100ms);
                }
                break;
            case vanish:
                (void)c.send_json({{"type", "render"}, {"level", "lossless"}}, 5s);
                std::this_thread::sleep_for(std::chrono::milliseconds(rng() % 80));
                break;  // destroyed below without a close handshake? see close()
        }
        if (a != vanish)
            c.close();
        // A vanished client's socket is simply destroyed with the WsClient (no close frame).
    }
}

std::string row(const char* what, const Sample& s) {
    return fmt::format("{:<22} {:>8.1f} {:>9.1f} {:>6} {:>8}\n", what, s.t_s, s.rss_mb, s.fds,
                       s.threads);
}

}  // namespace

int main(int argc, char** argv) {
    Options o;
    for (int i = 1; i < argc; ++i) {
        const std::string a = argv[i];
        if (a == "--smoke") {
            o.seconds = 25;
            o.clients = 6;
        } else if (a == "--seconds" && i + 1 < argc) {
            o.seconds = std::atof(argv[++i]);
        } else if (a == "--clients" && i + 1 < argc) {
            o.clients = std::max(1, std::atoi(argv[++i]));
        } else if (a == "--seed" && i + 1 < argc) {
            o.seed = static_cast<unsigned>(std::atoi(argv[++i]));
        } else if (a == "--out" && i + 1 < argc) {
            o.out = argv[++i];
        } else {
            std::fprintf(stderr,
                         "usage: soak_bench [--smoke] [--seconds S] [--clients N] "
                         "[--seed N] [--out DIR]\n");
            return a == "--help" || a == "-h" ? 0 : 2;
        }
    }
    ServerProcess server;
    if (!server.start()) {
        std::fprintf(stderr, "soak_bench: the server did not start (%s)\n", TENSORCAST_SERVER_BIN);
        return 3;
    }
    Shared sh;
    sh.port = server.port();
    const auto t0 = Clock::now();
    auto since = [&] { return std::chrono::duration<double>(Clock::now() - t0).count(); };
    {
        // One warm-up connection: the phantom's first frame, so "start" is the steady state.
        tc::client::WsClient c;
        if (c.connect({"127.0.0.1", sh.port, "/v1"}, 5s)) {
            (void)c.send_json({{"type", "hello"}, {"protocol", 1}}, 5s);
            (void)c.read_json(10s);
            (void)c.send_json({{"type", "load"}, {"dataset", "phantom"}}, 5s);
            (void)c.read_json(60s);
            (void)c.send_json({{"type", "render"}}, 5s);
            (void)c.read(60s);
        }
    }
    std::vector<Sample> samples;
    Sample first = sample(server.pid());
    first.t_s = since();
    samples.push_back(first);
    sh.until = Clock::now() + std::chrono::milliseconds(static_cast<long>(o.seconds * 1000));
    std::vector<std::thread> workers;
    for (int i = 0; i < o.clients; ++i)
        workers.emplace_back(
            [&sh, seed = o.seed * 1000 + static_cast<unsigned>(i)] { worker(sh, seed); });
    bool died = false;
    while (Clock::now() < sh.until) {
        std::this_thread::sleep_for(1s);
        if (!server.alive()) {
            died = true;
            break;
        }
        Sample s = sample(server.pid());
        s.t_s = since();
        s.connections = sh.connections.load();
        samples.push_back(s);
    }
    for (auto& w : workers)
        w.join();
    Sample end = samples.back();
    std::this_thread::sleep_for(5s);  // the server lets go of the last connections
    Sample idle = died ? Sample{} : sample(server.pid());
    idle.t_s = since();
    // Still answering: a fresh client renders.
    bool answers = false;
    if (!died) {
        tc::client::WsClient c;
        if (c.connect({"127.0.0.1", sh.port, "/v1"}, 5s) &&
            c.send_json({{"type", "hello"}, {"protocol", 1}}, 5s)) {
            auto w = c.read_json(10s);
            answers = w && (*w)["type"] == "welcome";
        }
    }
    Sample peak = first;
    for (const auto& s : samples) {
        if (s.rss_mb > peak.rss_mb)
            peak = s;
    }
    const long conns = sh.connections.load();
    // Growth is measured from the end of the first third of the run (caches such as the shader
    // program cache fill first, up to their bounds) to the end, per 1000 connections made then.
    Sample third = samples.front();
    for (const auto& s : samples) {
        if (s.t_s - first.t_s <= (end.t_s - first.t_s) / 3.0)
            third = s;
    }
    const long window = conns - third.connections;
    const auto per_k = [&](double d) { return window > 0 ? d / window * 1000.0 : 0.0; };
    std::string actions;
    for (int a = 0; a < kActions; ++a)
        actions += fmt::format("{}{} {}", a ? ", " : "", kActionNames[a], sh.actions[a].load());
    std::string text = fmt::format(
        "# soak_bench: {} clients for {} s against tensorcast-server (--open, stall timeout 2 s), "
        "seed {}\n"
        "# connections {}, refused connects {}, frames read {}; actions: {}\n"
        "{:<22} {:>8} {:>9} {:>6} {:>8}\n",
        o.clients, o.seconds, o.seed, conns, sh.refused.load(), sh.frames.load(), actions, "sample",
        "t s", "RSS MB", "fds", "threads");
    text += row("start (after warm-up)", first);
    text += row("a third into the load", third);
    text += row("peak RSS", peak);
    text += row("end of load", end);
    text += row("idle 5 s later", idle);
    text += fmt::format(
        "# growth per 1000 connections over the last two thirds ({} connections), end of load "
        "- a third in: RSS {:+.1f} MB, fds {:+.1f}, threads {:+.1f}; idle - a third in: RSS "
        "{:+.1f} MB, fds {:+.1f}, threads {:+.1f}\n"
        "# server {}\n",
        window, per_k(end.rss_mb - third.rss_mb), per_k(end.fds - third.fds),
        per_k(end.threads - third.threads), per_k(idle.rss_mb - third.rss_mb),
        per_k(idle.fds - third.fds), per_k(idle.threads - third.threads),
        died      ? "DIED during the run"
        : answers ? "still answering"
                  : "NOT ANSWERING");
    std::fputs(text.c_str(), stdout);
    if (o.out) {
        fs::create_directories(*o.out);
        std::ofstream(*o.out / "soak.txt") << text;
        std::ofstream csv(*o.out / "soak.csv");
        csv << "t_s,rss_mb,fds,threads,connections\n";
        for (const auto& s : samples)
            csv << fmt::format("{:.1f},{:.1f},{},{},{}\n", s.t_s, s.rss_mb, s.fds, s.threads,
                               s.connections);
    }
    const int status = died ? -1 : server.stop();
    if (died || !answers) {
        std::fprintf(stderr, "soak_bench: the server %s\n", died ? "died" : "stopped answering");
        return 1;
    }
    if (status != 0) {
        std::fprintf(stderr, "soak_bench: the server exited %d on SIGTERM\n", status);
        return 1;
    }
    return 0;
}
