// session_bench: review sessions over loopback, one driver and N followers.
//
// Starts the real server in-process (DatasetStore, RenderService with the GL backend, the
// phantom loaded once, WsServer with no tokens so every client is admin, io_context threads: as
// latency_bench does) on a free loopback port. Every client is an asynchronous Beast WebSocket
// client on one io_context, run by the main thread. Per run: the driver loads the phantom, sets
// the viewport and opens a session (session_create); N followers join it (session_join); the
// driver sends camera updates along an orbit at 60 Hz; everyone (driver included) decodes the
// 64-byte header of every frame (not the JPEG) and acknowledges it at once.
//
// Per run: frames rendered (distinct state seq and level over all clients: the server renders
// each once), the headers' server_ms, render_ms and encode_ms (per rendered frame), the server's
// own CPU time per rendered frame (process CPU time over the run minus the client thread's, from
// CLOCK_PROCESS_CPUTIME_ID and CLOCK_THREAD_CPUTIME_ID), frames delivered per follower,
// motion-to-photon per follower (for each update seq S: the follower reads its first frame with
// state seq >= S, minus the time the driver sent S; p95 per follower, then the median and the
// worst over followers), and the server's bytes out per second (ServerMetrics bytes_out_total).
//
// Each N runs twice: as is, and with one extra follower that joins, then stops reading its
// socket entirely (no reads, no acks). The server must close it with not_reading (4009) after
// ServerConfig::stall_timeout; after the run it reads what the server left in its socket to
// check that. The others' p95 is reported with and without it, and for the updates sent while
// it was still connected.
//
// The machine this runs on is shared and busy: every run is repeated (--rounds, interleaved) and
// the table shows the median of each figure over the rounds; the rounds' own tables follow.
//
// Usage: session_bench [--smoke] [--out DIR] [--moving-s S] [--followers N,N,...] [--rounds R]
//                      [--trace]
#include <pthread.h>
#include <time.h>

#include <utility>  // before Boost 1.74 asio/awaitable.hpp, which uses std::exchange

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <ctime>
#include <deque>
#include <exception>
#include <filesystem>
#include <fstream>
#include <future>
#include <map>
#include <memory>
#include <optional>
#include <set>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include <fmt/format.h>
#include <fmt/ranges.h>

#include <boost/asio/co_spawn.hpp>
#include <boost/asio/detached.hpp>
#include <boost/asio/executor_work_guard.hpp>
#include <boost/asio/io_context.hpp>
#include <boost/asio/ip/tcp.hpp>
#include <boost/asio/steady_timer.hpp>
#include <boost/asio/use_awaitable.hpp>
#include <boost/beast/core.hpp>
#include <boost/beast/websocket.hpp>
#include <nlohmann/json.hpp>

#include "data/datasets.hpp"
#include "gl/gl_backend.hpp"
#include "net/metrics.hpp"
#include "net/server.hpp"
#include "render/render_service.hpp"
#include "tensorcast/protocol/frame.hpp"
#include "tensorcast/protocol/messages.hpp"

#include "bench_support.hpp"

namespace {

namespace asio = boost::asio;
namespace beast = boost::beast;
namespace fs = std::filesystem;
using json = nlohmann::json;
using Clock = std::chrono::steady_clock;
using asio::use_awaitable;
using tc::protocol::Level;
using namespace tc::bench;

double cpu_seconds(clockid_t id) {
    timespec ts{};
    clock_gettime(id, &ts);
    return static_cast<double>(ts.tv_sec) + static_cast<double>(ts.tv_nsec) * 1e-9;
}
/// CPU time of the whole process and of the calling thread, seconds.
double process_cpu_s() {
    return cpu_seconds(CLOCK_PROCESS_CPUTIME_ID);
}
double thread_cpu_s() {
    clockid_t id{};
    if (pthread_getcpuclockid(pthread_self(), &id) != 0)
        id = CLOCK_THREAD_CPUTIME_ID;
    return cpu_seconds(id);
}

struct Options {
    bool smoke = false;
    std::optional<fs::path> out;
    double moving_s = 8.0;
    double update_hz = 60.0;
    double orbit_rad_s = 0.5;
    int width = 512, height = 384;
    std::vector<int> followers{1, 5, 20, 50};
    double stall_timeout_s = 2.0;
    int rounds = 3;      // every run this many times, interleaved; the table shows medians
    bool trace = false;  // a line per run phase on stderr
};

// ---- the clients ----

enum class Role { driver, follower, stalled };

const char* role_name(Role r) {
    switch (r) {
        case Role::driver:
            return "driver";
        case Role::follower:
            return "follower";
        case Role::stalled:
            return "stalled";
    }
    return "?";
}

/// A frame as a client read it: its header's figures and when the read completed.
struct FrameSeen {
    std::uint64_t state_seq = 0;
    Level level = Level::full;
    Clock::time_point at;
    float server_ms = 0, render_ms = 0, encode_ms = 0;
};

/// One WebSocket connection of the benchmark; everything runs on the client io_context.
class Peer {
  public:
    Peer(asio::io_context& io, std::uint16_t port, Role role, int index)
        : ws_(io), port_(port), role_(role), index_(index) {}

    Role role() const { return role_; }
    std::string name() const { return fmt::format("{} {}", role_name(role_), index_); }

    /// Connects, starts reading and says hello.
    asio::awaitable<void> connect() {
        const asio::ip::tcp::endpoint ep(asio::ip::make_address("127.0.0.1"), port_);
        co_await beast::get_lowest_layer(ws_).async_connect(ep, use_awaitable);
        // Small messages (updates, acks) must not wait for Nagle behind unacknowledged data.
        beast::get_lowest_layer(ws_).socket().set_option(asio::ip::tcp::no_delay(true));
        beast::get_lowest_layer(ws_).expires_never();
        ws_.set_option(beast::websocket::stream_base::timeout::suggested(beast::role_type::client));
        co_await ws_.async_handshake(fmt::format("127.0.0.1:{}", port_),
                                     std::string(tc::protocol::kWebSocketPath), use_awaitable);
        asio::co_spawn(ws_.get_executor(), read_loop(), asio::detached);
        send(json{{"type", "hello"}, {"protocol", 1}, {"client", "session_bench"}});
    }

    /// Queues a text message; one write in flight at a time (all on this thread).
    void send_text(std::string s) {
        if (closing_)
            return;
        out_.push_back(std::move(s));
        if (!writing_) {
            writing_ = true;
            asio::co_spawn(ws_.get_executor(), write_loop(), asio::detached);
        }
    }
    void send(const json& j) { send_text(j.dump()); }

    /// The stalled follower reads again: whatever the server left in its socket, until the
    /// server closes it or `timeout_s` passes.
    asio::awaitable<void> drain(double timeout_s) {
        asio::steady_timer guard(ws_.get_executor());
        guard.expires_after(
            std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(timeout_s)));
        guard.async_wait([this](beast::error_code ec) {
            if (!ec)
                abort();
        });
        stop_after_session_ = false;
        read_before_drain = frames.size();
        co_await read_loop();
        guard.cancel();
    }

    /// A normal close (after the writes queued so far).
    asio::awaitable<void> close() {
        if (read_done_ || closing_)
            co_return;
        asio::steady_timer t(ws_.get_executor());
        for (int i = 0; i < 1000 && writing_; ++i) {
            t.expires_after(std::chrono::milliseconds(1));
            co_await t.async_wait(use_awaitable);
        }
        closing_ = true;
        try {
            co_await ws_.async_close(beast::websocket::close_code::normal, use_awaitable);
        } catch (const std::exception&) {
            // The read loop ends either way.
        }
    }

    /// Cuts the connection (a failed run).
    void abort() {
        closing_ = true;
        beast::error_code ec;
        beast::get_lowest_layer(ws_).socket().close(ec);
    }

    // What it saw (read after the run).
    bool welcomed = false;
    std::optional<json> loaded, session;
    std::size_t read_before_drain = 0;  // the stalled follower: frames read before it stalled
    std::uint64_t participant = 0;      // session.you
    Clock::time_point joined_at{};      // session received
    std::vector<FrameSeen> frames;
    std::uint64_t scene_messages = 0;  // the driver's patches (`scene`)
    int errors = 0;
    std::vector<std::string> error_codes;  // `error` messages, by code
    bool read_failed = false;
    std::optional<std::uint16_t> close_code;  // the server's close frame
    std::string close_reason;
    /// Participants seen leaving (event "left"), and when.
    std::map<std::uint64_t, Clock::time_point> left;

    bool read_done() const { return read_done_; }

  private:
    asio::awaitable<void> write_loop() {
        try {
            while (!out_.empty()) {
                ws_.text(true);
                co_await ws_.async_write(asio::buffer(out_.front()), use_awaitable);
                out_.pop_front();
            }
        } catch (const std::exception& e) {
            if (!closing_) {
                ++errors;
                std::fprintf(stderr, "session_bench: %s: write: %s\n", name().c_str(), e.what());
            }
            out_.clear();
        }
        writing_ = false;
    }

    asio::awaitable<void> read_loop() {
        beast::flat_buffer buf;
        try {
            for (;;) {
                buf.clear();
                co_await ws_.async_read(buf, use_awaitable);
                const auto at = Clock::now();
                const auto data = buf.cdata();
                const std::span<const std::uint8_t> bytes(
                    static_cast<const std::uint8_t*>(data.data()), data.size());
                if (ws_.got_binary())
                    on_frame(bytes, at);
                else
                    on_text(
                        std::string_view(reinterpret_cast<const char*>(bytes.data()), bytes.size()),
                        at);
                if (stop_after_session_ && role_ == Role::stalled && session)
                    co_return;  // stalled: it reads nothing more (drain() reads again)
            }
        } catch (const std::exception& e) {
            // A close frame read (the teardown after it may fail: the stalled follower's peer
            // has cut the connection by then).
            if (ws_.reason().code != beast::websocket::close_code::none) {
                close_code = static_cast<std::uint16_t>(ws_.reason().code);
                close_reason = std::string(ws_.reason().reason.data(), ws_.reason().reason.size());
            } else if (!closing_) {
                std::fprintf(stderr, "session_bench: %s: read: %s\n", name().c_str(), e.what());
                // The stalled follower's outcome is judged by what it read (Row::stalled_closed).
                read_failed = role_ != Role::stalled;
            }
        }
        read_done_ = true;
    }

    void on_text(std::string_view text, Clock::time_point at) {
        // The driver's patches reach every follower at 60 Hz: counted, not parsed (the keys are
        // in order, so "type" comes last and cannot occur inside the patch before it).
        if (text.find(R"("type":"scene")") != std::string_view::npos) {
            ++scene_messages;
            return;
        }
        const json j = json::parse(text, nullptr, false);
        const std::string type = j.is_object() ? j.value("type", "") : "";
        if (type == "welcome") {
            welcomed = true;
        } else if (type == "loaded") {
            loaded = j;
        } else if (type == "session") {
            session = j;
            participant = j.value("you", std::uint64_t{0});
            joined_at = at;
        } else if (type == "participant") {
            if (j.value("event", "") == "left")
                left[j["participant"].value("id", std::uint64_t{0})] = at;
        } else if (type == "error") {
            const std::string code = j.value("code", "");
            error_codes.push_back(code);
            if (!(role_ == Role::stalled && code == "not_reading")) {
                ++errors;
                std::fprintf(stderr, "session_bench: %s: server says: %.*s\n", name().c_str(),
                             static_cast<int>(text.size()), text.data());
            }
        } else if (type.empty()) {
            ++errors;
            std::fprintf(stderr, "session_bench: %s: not a message: %.*s\n", name().c_str(),
                         static_cast<int>(text.size()), text.data());
        }
        // floor_state and the rest: not needed here.
    }

    void on_frame(std::span<const std::uint8_t> bytes, Clock::time_point at) {
        auto f = tc::protocol::decode_frame(bytes);
        if (!f) {
            ++errors;
            std::fprintf(stderr, "session_bench: %s: bad frame: %s\n", name().c_str(),
                         f.error().c_str());
            return;
        }
        const auto& h = f->header;
        if (!h.shared || !h.streamed || h.tier != tc::protocol::Tier::full) {
            ++errors;
            std::fprintf(stderr,
                         "session_bench: %s: frame %llu is not a shared stream frame of tier full "
                         "(shared %d, streamed %d, tier %s)\n",
                         name().c_str(), static_cast<unsigned long long>(h.frame_number), h.shared,
                         h.streamed, std::string(tc::protocol::to_string(h.tier)).c_str());
        }
        frames.push_back({h.state_seq, h.level, at, h.server_ms, h.render_ms, h.encode_ms});
        if (role_ != Role::stalled && h.streamed)
            send_text(fmt::format(R"({{"type":"ack","frame":{}}})", h.frame_number));
    }

    beast::websocket::stream<beast::tcp_stream> ws_;
    std::uint16_t port_;
    Role role_;
    int index_;
    std::deque<std::string> out_;
    bool writing_ = false, closing_ = false, read_done_ = false;
    bool stop_after_session_ = true;
};

// ---- one run ----

/// The raw results of one run.
struct RunData {
    int followers = 0;
    bool stalled = false;
    std::vector<std::unique_ptr<Peer>> peers;  // [0] the driver, then the followers, the stalled
    std::map<std::uint64_t, Clock::time_point> sent;  // moving phase: update seq -> sent
    std::uint64_t first_seq = 0, last_seq = 0;
    Clock::time_point t0{}, t1{};  // the measured window: first update .. last frame in
    double moving_s = 0;
    double process_cpu_s = 0, client_cpu_s = 0;  // over the window
    std::uint64_t bytes_out = 0;                 // server, over the window
};

class Run {
  public:
    Run(asio::io_context& io, std::uint16_t port, const tc::ServerMetrics& metrics, int followers,
        bool stalled, const Options& o)
        : io_(io), port_(port), metrics_(metrics), o_(o), timer_(io) {
        data_.followers = followers;
        data_.stalled = stalled;
    }

    asio::awaitable<void> run() {
        auto& peers = data_.peers;
        peers.push_back(std::make_unique<Peer>(io_, port_, Role::driver, 0));
        Peer& driver = *peers.front();
        co_await driver.connect();
        co_await wait_for([&] { return driver.welcomed; }, 10.0, "welcome");
        driver.send(json{{"type", "load"}, {"dataset", "phantom"}});
        co_await wait_for([&] { return driver.loaded.has_value(); }, 300.0, "loaded");
        const json& cam = driver.loaded->at("default_camera");
        target_ = vec3(cam.at("target"));
        const Vec3 eye = vec3(cam.at("eye"));
        offset_ = {eye.x - target_.x, eye.y - target_.y, eye.z - target_.z};
        up_ = vec3(cam.at("up"));
        fov_ = cam.value("fov_deg", 35.0);
        // Its own view first (viewport and camera): the session starts from it.
        send_update(0.0, true);
        driver.send(json{{"type", "session_create"},
                         {"dataset", "phantom"},
                         {"name", "session_bench"},
                         {"seq", ++seq_}});
        co_await wait_for([&] { return driver.session.has_value(); }, 30.0, "session");
        const std::string id = driver.session->at("id");
        co_await wait_for([&] { return !driver.frames.empty(); }, 30.0, "the first frame");
        trace("session {} open", id);

        for (int i = 0; i < data_.followers; ++i) {
            peers.push_back(std::make_unique<Peer>(io_, port_, Role::follower, i + 1));
            asio::co_spawn(io_, join(*peers.back(), id), asio::detached);
        }
        co_await wait_for(
            [&] {
                return std::all_of(peers.begin(), peers.end(), [](const auto& p) {
                    return p->session.has_value() && !p->frames.empty();
                });
            },
            60.0, "every follower's session and first frame");
        if (data_.stalled) {
            peers.push_back(std::make_unique<Peer>(io_, port_, Role::stalled, data_.followers + 1));
            Peer& s = *peers.back();
            asio::co_spawn(io_, join(s, id), asio::detached);
            co_await wait_for([&] { return s.session.has_value(); }, 30.0, "the stalled session");
        }
        trace("{} followers in{}", data_.followers, data_.stalled ? ", one stalled" : "");
        co_await sleep(0.3);

        // The moving phase, measured: updates at a fixed rate along the orbit.
        const std::uint64_t bytes0 = metrics_.bytes_out_total.value();
        const double cpu0 = process_cpu_s(), client0 = thread_cpu_s();
        const auto period = std::chrono::duration<double>(1.0 / o_.update_hz);
        const auto start = Clock::now();
        data_.t0 = start;
        const int n = static_cast<int>(std::lround(o_.moving_s * o_.update_hz));
        for (int k = 0; k < n; ++k) {
            timer_.expires_at(start + std::chrono::duration_cast<Clock::duration>(period * k));
            co_await timer_.async_wait(use_awaitable);
            const std::uint64_t seq =
                send_update(o_.orbit_rad_s * ms_between(start, Clock::now()) / 1000.0, false);
            data_.sent[seq] = Clock::now();
            if (data_.first_seq == 0)
                data_.first_seq = seq;
            data_.last_seq = seq;
        }
        data_.moving_s = ms_between(start, Clock::now()) / 1000.0;
        // Until every reader has the settled (full) frame of the last state.
        const std::uint64_t last = data_.last_seq;
        co_await wait_for(
            [&] {
                return std::all_of(peers.begin(), peers.end(), [&](const auto& p) {
                    return p->role() == Role::stalled || p->read_done() ||
                           std::any_of(p->frames.rbegin(), p->frames.rend(), [&](const auto& f) {
                               return f.state_seq >= last && f.level != Level::interactive;
                           });
                });
            },
            30.0, "the settled frame of the last update");
        data_.t1 = Clock::now();
        data_.process_cpu_s = process_cpu_s() - cpu0;
        data_.client_cpu_s = thread_cpu_s() - client0;
        data_.bytes_out = metrics_.bytes_out_total.value() - bytes0;
        trace("moving phase done: {} updates in {:.2f} s", n, data_.moving_s);

        if (data_.stalled) {
            // Its close reaches the others as "left" (no rejoin grace here), then it reads.
            Peer& s = *peers.back();
            const double limit = o_.stall_timeout_s + 10.0;
            while (!driver.left.contains(s.participant) &&
                   ms_between(s.joined_at, Clock::now()) < limit * 1000.0)
                co_await sleep(0.005);
            co_await s.drain(3.0);
            trace("stalled follower: close code {}, errors [{}]", s.close_code.value_or(0),
                  fmt::join(s.error_codes, ","));
        }
        for (auto& p : peers)
            co_await p->close();
        co_await wait_for(
            [&] {
                return std::all_of(peers.begin(), peers.end(),
                                   [](const auto& p) { return p->read_done(); });
            },
            10.0, "every connection to close");
    }

    /// Ends a failed run: every connection is cut, so that the io_context runs out of work.
    void abort() {
        for (auto& p : data_.peers)
            p->abort();
        timer_.cancel();
    }

    RunData& data() { return data_; }

  private:
    asio::awaitable<void> join(Peer& p, std::string id) {
        try {
            co_await p.connect();
            p.send(json{{"type", "session_join"}, {"id", id}, {"tier", "full"}, {"seq", 1}});
        } catch (const std::exception& e) {
            ++p.errors;
            std::fprintf(stderr, "session_bench: %s: %s\n", p.name().c_str(), e.what());
        }
    }

    asio::awaitable<void> sleep(double s) {
        asio::steady_timer t(io_);
        t.expires_after(
            std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(s)));
        co_await t.async_wait(use_awaitable);
    }

    template <class Pred>
    asio::awaitable<void> wait_for(Pred pred, double timeout_s, const char* what) {
        const auto until = Clock::now() + std::chrono::duration_cast<Clock::duration>(
                                              std::chrono::duration<double>(timeout_s));
        while (!pred()) {
            const bool dead = std::any_of(data_.peers.begin(), data_.peers.end(),
                                          [](auto& p) { return p->read_failed || p->errors > 0; });
            if (Clock::now() > until || dead)
                throw std::runtime_error(fmt::format("timed out after {} s waiting for {}{}",
                                                     timeout_s, what,
                                                     dead ? " (a connection failed)" : ""));
            co_await sleep(0.002);
        }
    }

    std::uint64_t send_update(double angle, bool with_viewport) {
        const Vec3 off = rotate(offset_, up_, angle);
        json scene{{"camera",
                    {{"eye", to_json({target_.x + off.x, target_.y + off.y, target_.z + off.z})},
                     {"target", to_json(target_)},
                     {"up", to_json(up_)},
                     {"fov_deg", fov_}}}};
        if (with_viewport)
            scene["viewport"] = {{"width", o_.width}, {"height", o_.height}};
        const std::uint64_t seq = ++seq_;
        data_.peers.front()->send(json{{"type", "update"}, {"seq", seq}, {"scene", scene}});
        return seq;
    }

    template <class... Args>
    void trace(fmt::format_string<Args...> f, Args&&... args) {
        if (o_.trace)
            std::fprintf(stderr, "session_bench: N=%d%s: %s\n", data_.followers,
                         data_.stalled ? "+stalled" : "",
                         fmt::format(f, std::forward<Args>(args)...).c_str());
    }

    asio::io_context& io_;
    std::uint16_t port_;
    const tc::ServerMetrics& metrics_;
    const Options& o_;
    asio::steady_timer timer_;
    RunData data_;
    Vec3 target_, offset_, up_{0, 0, 1};
    double fov_ = 35.0;
    std::uint64_t seq_ = 0;
};

// ---- summaries ----

struct Row {
    int round = 0;  // 1, 2, ...; 0: the median over the rounds
    int followers = 0;
    bool stalled = false;
    bool ok = false;  // the run completed
    double moving_s = NAN, window_s = NAN;
    int updates = 0;
    int frames = 0;         // rendered: distinct (state seq, level) over every client
    int driver_frames = 0;  // of those, read by the driver
    double fps = NAN;
    double server_mean = NAN, server_p95 = NAN, render_mean = NAN, render_p95 = NAN;
    double encode_mean = NAN, encode_p95 = NAN;
    double cpu_ms_per_frame = NAN;  // the server's CPU time per rendered frame
    double server_cores = NAN;      // the server's CPU time / wall time
    double client_cores = NAN;      // the client thread's CPU time / wall time
    double delivered_min = NAN, delivered_median = NAN, delivered_max = NAN;
    double p95_median = NAN, p95_worst = NAN;  // over followers (the stalled one excluded)
    double p95_connected_median = NAN, p95_connected_worst = NAN;  // updates sent before it left
    double p95_after_median = NAN;  // the same run, the updates sent after it left
    double driver_p95 = NAN;
    double mb_per_s = NAN;  // server bytes out, 10^6 bytes per second
    int errors = 0;
    // The stalled follower.
    bool stalled_closed = false;  // closed by the server with not_reading (4009)
    std::string stalled_outcome;
    double stalled_left_after_s = NAN;  // "left" seen by the driver, since it joined
    int stalled_frames = 0;             // read before it stalled
    int stalled_waiting_frames = 0;     // found in its socket afterwards
};

/// p95 of motion-to-photon of one reader over the updates `sent` (seq -> time) sent in
/// [from, until).
double m2p_p95(const Peer& p, const std::map<std::uint64_t, Clock::time_point>& sent,
               std::optional<Clock::time_point> from = std::nullopt,
               std::optional<Clock::time_point> until = std::nullopt) {
    std::vector<double> m2p;
    std::size_t j = 0;
    for (const auto& [seq, at] : sent) {
        if (until && at >= *until)
            break;
        if (from && at < *from)
            continue;
        while (j < p.frames.size() && p.frames[j].state_seq < seq)
            ++j;
        if (j == p.frames.size())
            break;  // never shown (the reader left)
        m2p.push_back(ms_between(at, p.frames[j].at));
    }
    return quantile(std::move(m2p), 0.95);
}

Row summarise(const RunData& d) {
    Row r;
    r.followers = d.followers;
    r.stalled = d.stalled;
    r.ok = true;
    r.moving_s = d.moving_s;
    r.window_s = ms_between(d.t0, d.t1) / 1000.0;
    r.updates = static_cast<int>(d.sent.size());
    std::map<std::pair<std::uint64_t, Level>, FrameSeen> rendered;
    const Peer* stalled = nullptr;
    std::vector<double> delivered, p95, p95_connected, p95_after;
    for (const auto& p : d.peers) {
        r.errors += p->errors + (p->read_failed ? 1 : 0);
        if (p->role() == Role::stalled) {
            stalled = p.get();
            continue;
        }
        int n = 0;
        for (const auto& f : p->frames) {
            if (f.state_seq < d.first_seq)
                continue;
            ++n;
            rendered.try_emplace({f.state_seq, f.level}, f);
        }
        if (p->role() == Role::driver) {
            r.driver_frames = n;
            r.driver_p95 = m2p_p95(*p, d.sent);
        } else {
            delivered.push_back(n);
            p95.push_back(m2p_p95(*p, d.sent));
            // Every update of the driver reaches every follower as a `scene` patch.
            if (p->scene_messages != d.sent.size()) {
                ++r.errors;
                std::fprintf(stderr, "session_bench: %s read %llu scene patches of %zu updates\n",
                             p->name().c_str(), static_cast<unsigned long long>(p->scene_messages),
                             d.sent.size());
            }
        }
    }
    r.frames = static_cast<int>(rendered.size());
    r.fps = r.frames / r.window_s;
    std::vector<double> server, render, encode;
    for (const auto& [key, f] : rendered) {
        server.push_back(f.server_ms);
        render.push_back(f.render_ms);
        encode.push_back(f.encode_ms);
    }
    r.server_mean = mean(server);
    r.server_p95 = quantile(server, 0.95);
    r.render_mean = mean(render);
    r.render_p95 = quantile(render, 0.95);
    r.encode_mean = mean(encode);
    r.encode_p95 = quantile(encode, 0.95);
    const double server_cpu = d.process_cpu_s - d.client_cpu_s;
    r.cpu_ms_per_frame = r.frames > 0 ? server_cpu * 1000.0 / r.frames : NAN;
    r.server_cores = server_cpu / r.window_s;
    r.client_cores = d.client_cpu_s / r.window_s;
    r.delivered_min =
        delivered.empty() ? NAN : *std::min_element(delivered.begin(), delivered.end());
    r.delivered_median = median(delivered);
    r.delivered_max = max_of(delivered);
    r.p95_median = median(p95);
    r.p95_worst = max_of(p95);
    r.mb_per_s = static_cast<double>(d.bytes_out) / 1e6 / r.window_s;
    if (stalled) {
        r.stalled_frames = static_cast<int>(stalled->read_before_drain);
        r.stalled_waiting_frames =
            static_cast<int>(stalled->frames.size() - stalled->read_before_drain);
        const auto& driver = *d.peers.front();
        std::optional<Clock::time_point> left;
        if (auto it = driver.left.find(stalled->participant); it != driver.left.end()) {
            left = it->second;
            r.stalled_left_after_s = ms_between(stalled->joined_at, it->second) / 1000.0;
        }
        const bool not_reading = std::find(stalled->error_codes.begin(), stalled->error_codes.end(),
                                           "not_reading") != stalled->error_codes.end();
        r.stalled_closed =
            not_reading && stalled->close_code == tc::protocol::close_code::not_reading;
        r.stalled_outcome = fmt::format(
            "{}: it read {} frames before it stalled, {} more waited in its socket; then error {}, "
            "close {}{}; the others saw it leave {}",
            r.stalled_closed ? "closed with not_reading" : "NOT closed with not_reading",
            r.stalled_frames, r.stalled_waiting_frames,
            stalled->error_codes.empty() ? "none"
                                         : fmt::format("{}", fmt::join(stalled->error_codes, ",")),
            stalled->close_code ? std::to_string(*stalled->close_code) : std::string("none"),
            stalled->close_reason.empty() ? "" : " " + stalled->close_reason,
            left ? fmt::format("{:.1f} s after it joined", r.stalled_left_after_s)
                 : std::string("not seen"));
        for (const auto& p : d.peers) {
            if (p->role() != Role::follower)
                continue;
            p95_connected.push_back(m2p_p95(*p, d.sent, std::nullopt, left.value_or(d.t1)));
            if (left)
                p95_after.push_back(m2p_p95(*p, d.sent, *left));
        }
        r.p95_connected_median = median(p95_connected);
        r.p95_connected_worst = max_of(p95_connected);
        r.p95_after_median = median(p95_after);
    }
    return r;
}

std::string table(const std::vector<Row>& rows) {
    std::string t;
    const auto line = [&](auto&&... a) {
        t += fmt::format(
            "{:>3} {:>5} | {:>6} {:>5} | {:>6} {:>6} | {:>6} {:>6} | {:>6} {:>6} | {:>7} {:>5} | "
            "{:>14} | {:>7} {:>7} {:>7} | {:>6} | {:>6}\n",
            a...);
    };
    line("N", "stall", "frames", "fps", "server", "p95", "render", "p95", "encode", "p95", "CPU ms",
         "cores", "deliv min/med/max", "m2p p95", "worst", "while", "driver", "MB/s");
    line("", "", "", "", "ms", "", "ms", "", "ms", "", "/frame", "", "", "med", "", "stalled",
         "p95", "");
    for (const auto& r : rows) {
        if (!r.ok) {
            t += fmt::format("{:>3} {:>5} | failed\n", r.followers, r.stalled ? "+1" : "-");
            continue;
        }
        line(r.followers, r.stalled ? "+1" : "-", r.frames, fmt_num(r.fps), fmt_num(r.server_mean),
             fmt_num(r.server_p95), fmt_num(r.render_mean), fmt_num(r.render_p95),
             fmt_num(r.encode_mean, 2), fmt_num(r.encode_p95, 2), fmt_num(r.cpu_ms_per_frame),
             fmt_num(r.server_cores, 2),
             fmt::format("{}/{}/{}", fmt_num(r.delivered_min, 0), fmt_num(r.delivered_median, 0),
                         fmt_num(r.delivered_max, 0)),
             fmt_num(r.p95_median), fmt_num(r.p95_worst),
             r.stalled ? fmt_num(r.p95_connected_median) : std::string("-"), fmt_num(r.driver_p95),
             fmt_num(r.mb_per_s, 2));
    }
    return t;
}

const Row* find_row(const std::vector<Row>& rows, int n, bool stalled) {
    for (const auto& r : rows) {
        if (r.ok && r.followers == n && r.stalled == stalled)
            return &r;
    }
    return nullptr;
}

/// Per N and stall: the median over the rounds of each figure (of the runs that completed).
std::vector<Row> median_rows(const std::vector<Row>& all, const Options& o) {
    static constexpr double Row::*kReals[] = {&Row::moving_s,
                                              &Row::window_s,
                                              &Row::fps,
                                              &Row::server_mean,
                                              &Row::server_p95,
                                              &Row::render_mean,
                                              &Row::render_p95,
                                              &Row::encode_mean,
                                              &Row::encode_p95,
                                              &Row::cpu_ms_per_frame,
                                              &Row::server_cores,
                                              &Row::client_cores,
                                              &Row::delivered_min,
                                              &Row::delivered_median,
                                              &Row::delivered_max,
                                              &Row::p95_median,
                                              &Row::p95_worst,
                                              &Row::p95_connected_median,
                                              &Row::p95_connected_worst,
                                              &Row::driver_p95,
                                              &Row::mb_per_s,
                                              &Row::stalled_left_after_s,
                                              &Row::p95_after_median};
    static constexpr int Row::*kCounts[] = {&Row::updates, &Row::frames, &Row::driver_frames,
                                            &Row::stalled_frames, &Row::stalled_waiting_frames};
    std::vector<Row> out;
    for (int n : o.followers) {
        for (bool stalled : {false, true}) {
            std::vector<const Row*> rs;
            for (const auto& r : all) {
                if (r.ok && r.followers == n && r.stalled == stalled)
                    rs.push_back(&r);
            }
            Row m;
            m.followers = n;
            m.stalled = stalled;
            m.ok = !rs.empty();
            if (rs.empty()) {
                out.push_back(m);
                continue;
            }
            for (auto f : kReals) {
                std::vector<double> v;
                for (const Row* r : rs)
                    v.push_back(r->*f);
                m.*f = median(v);
            }
            for (auto f : kCounts) {
                std::vector<double> v;
                for (const Row* r : rs)
                    v.push_back(r->*f);
                m.*f = static_cast<int>(std::lround(median(v)));
            }
            int closed = 0;
            for (const Row* r : rs) {
                m.errors += r->errors;
                closed += r->stalled_closed ? 1 : 0;
            }
            m.stalled_closed = closed == static_cast<int>(rs.size());
            if (stalled) {
                m.stalled_outcome = fmt::format(
                    "closed with not_reading in {} of {} rounds; the others saw it leave {:.1f} s "
                    "after it joined (median); it read {} frames, {} waited in its socket",
                    closed, rs.size(), m.stalled_left_after_s, m.stalled_frames,
                    m.stalled_waiting_frames);
            }
            out.push_back(m);
        }
    }
    return out;
}

/// The two ratios of the aims, in one line (for each round).
std::string ratio_line(const std::vector<Row>& rows, const Options& o) {
    std::string t;
    const Row* one = find_row(rows, 1, false);
    const Row* twenty = find_row(rows, 20, false);
    if (one && twenty)
        t += fmt::format("CPU/frame 20 vs 1: {:.2f}",
                         twenty->cpu_ms_per_frame / one->cpu_ms_per_frame);
    for (int n : o.followers) {
        const Row* a = find_row(rows, n, false);
        const Row* b = find_row(rows, n, true);
        if (a && b)
            t += fmt::format("{}N={} p95 stalled/plain {}, while/after {}", t.empty() ? "" : "; ",
                             n, fmt_num(b->p95_median / a->p95_median, 2),
                             fmt_num(b->p95_connected_median / b->p95_after_median, 2));
    }
    return t;
}

std::string ratios(const std::vector<Row>& rows, const Options& o) {
    std::string t;
    const Row* one = find_row(rows, 1, false);
    const int big = std::find(o.followers.begin(), o.followers.end(), 20) != o.followers.end()
                        ? 20
                        : o.followers.back();
    const Row* many = find_row(rows, big, false);
    if (one && many && one != many) {
        const double cpu = many->cpu_ms_per_frame / one->cpu_ms_per_frame;
        t += fmt::format(
            "server CPU time per frame, {} followers vs 1: {:.1f} / {:.1f} ms = {:.2f} (aim <= "
            "1.3: "
            "{})\n",
            big, many->cpu_ms_per_frame, one->cpu_ms_per_frame, cpu,
            cpu <= 1.3 ? "met" : "NOT met");
        t += fmt::format(
            "  (header server_ms, {} vs 1: {:.2f}; render_ms {:.2f}; encode_ms {:.2f})\n", big,
            many->server_mean / one->server_mean, many->render_mean / one->render_mean,
            many->encode_mean / one->encode_mean);
    }
    for (int n : o.followers) {
        const Row* a = find_row(rows, n, false);
        const Row* b = find_row(rows, n, true);
        if (!a || !b)
            continue;
        t += fmt::format(
            "N={:<2} others' m2p p95 (median over followers) with / without a stalled follower: "
            "{} / {} ms = {}; while it was connected {}; worst follower {}\n"
            "       the same run, p95 of the updates sent while it was connected / after it left: "
            "{} / {} ms = {}\n",
            n, fmt_num(b->p95_median), fmt_num(a->p95_median),
            fmt_num(b->p95_median / a->p95_median, 2),
            fmt_num(b->p95_connected_median / a->p95_median, 2),
            fmt_num(b->p95_worst / a->p95_worst, 2), fmt_num(b->p95_connected_median),
            fmt_num(b->p95_after_median),
            fmt_num(b->p95_connected_median / b->p95_after_median, 2));
    }
    for (const auto& r : rows) {
        if (r.ok && r.stalled)
            t += fmt::format("N={:<2} stalled follower: {}\n", r.followers, r.stalled_outcome);
    }
    return t;
}

std::string csv(const std::vector<Row>& rows) {
    std::string c =
        "round,followers,stalled,ok,moving_s,window_s,updates,frames,driver_frames,fps,server_ms_"
        "mean,"
        "server_ms_p95,render_ms_mean,render_ms_p95,encode_ms_mean,encode_ms_p95,"
        "server_cpu_ms_per_frame,server_cores,client_cores,delivered_min,delivered_median,"
        "delivered_max,m2p_p95_median_ms,m2p_p95_worst_ms,m2p_p95_while_stalled_median_ms,"
        "m2p_p95_while_stalled_worst_ms,m2p_p95_after_stalled_left_median_ms,driver_m2p_p95_ms,mb_"
        "out_per_s,errors,"
        "stalled_closed_not_reading,stalled_left_after_s,stalled_frames_read,"
        "stalled_frames_waiting\n";
    const auto n = [](double v) {
        return std::isnan(v) ? std::string() : fmt::format("{:.4f}", v);
    };
    for (const auto& r : rows) {
        const std::vector<std::string> fields{
            r.round == 0 ? std::string("median") : std::to_string(r.round),
            std::to_string(r.followers),
            r.stalled ? "1" : "0",
            r.ok ? "1" : "0",
            n(r.moving_s),
            n(r.window_s),
            std::to_string(r.updates),
            std::to_string(r.frames),
            std::to_string(r.driver_frames),
            n(r.fps),
            n(r.server_mean),
            n(r.server_p95),
            n(r.render_mean),
            n(r.render_p95),
            n(r.encode_mean),
            n(r.encode_p95),
            n(r.cpu_ms_per_frame),
            n(r.server_cores),
            n(r.client_cores),
            n(r.delivered_min),
            n(r.delivered_median),
            n(r.delivered_max),
            n(r.p95_median),
            n(r.p95_worst),
            r.stalled ? n(r.p95_connected_median) : "",
            r.stalled ? n(r.p95_connected_worst) : "",
            r.stalled ? n(r.p95_after_median) : "",
            n(r.driver_p95),
            n(r.mb_per_s),
            std::to_string(r.errors),
            r.stalled ? (r.stalled_closed ? "1" : "0") : "",
            n(r.stalled_left_after_s),
            r.stalled ? std::to_string(r.stalled_frames) : "",
            r.stalled ? std::to_string(r.stalled_waiting_frames) : ""};
        c += fmt::format("{}\n", fmt::join(fields, ","));
    }
    return c;
}

/// One run, summarised (its connections belong to its io_context: they go before it does).
Row run_once(std::uint16_t port, const tc::ServerMetrics& metrics, int followers, bool stalled,
             const Options& o) {
    asio::io_context io;
    Run run(io, port, metrics, followers, stalled, o);
    std::exception_ptr failure;
    asio::co_spawn(io, run.run(), [&](std::exception_ptr e) {
        failure = e;
        if (e)
            run.abort();
    });
    io.run();
    if (failure)
        std::rethrow_exception(failure);
    return summarise(run.data());
}

std::string first_line_of(const fs::path& file, const std::string& key) {
    std::ifstream in(file);
    for (std::string line; std::getline(in, line);) {
        if (line.rfind(key, 0) == 0) {
            const auto colon = line.find(':');
            if (colon != std::string::npos) {
                auto v = line.substr(colon + 1);
                v.erase(0, v.find_first_not_of(' '));
                return v;
            }
        }
    }
    return "?";
}

std::string loadavg() {
    std::ifstream in("/proc/loadavg");
    std::string a, b, c;
    in >> a >> b >> c;
    return fmt::format("{} {} {}", a, b, c);
}

std::string utc_now() {
    const std::time_t t = std::time(nullptr);
    std::tm tm{};
    gmtime_r(&t, &tm);
    char buf[32];
    std::strftime(buf, sizeof buf, "%Y-%m-%d %H:%M UTC", &tm);
    return buf;
}

int usage(int rc) {
    std::printf(
        "Usage: session_bench [--smoke] [--out DIR] [--moving-s S] [--followers N,N,...] "
        "[--rounds R] [--trace]\n"
        "  --smoke         a few seconds: N in {1, 5}, each also with a stalled follower\n"
        "  --out DIR       write DIR/session.txt and DIR/session.csv\n"
        "  --moving-s S    length of each run's moving phase (default 8)\n"
        "  --followers L   the follower counts (default 1,5,20,50)\n"
        "  --rounds R      run everything R times, interleaved; the table shows medians "
        "(default 3)\n"
        "  --trace         a line per run phase on stderr\n");
    return rc;
}

}  // namespace

int main(int argc, char** argv) {
    Options o;
    std::optional<double> moving;
    for (int i = 1; i < argc; ++i) {
        const std::string a = argv[i];
        const bool has_value = i + 1 < argc;
        if (a == "--smoke") {
            o.smoke = true;
        } else if (a == "--out" && has_value) {
            o.out = argv[++i];
        } else if (a == "--moving-s" && has_value) {
            moving = std::stod(argv[++i]);
        } else if (a == "--followers" && has_value) {
            o.followers.clear();
            std::stringstream ss(argv[++i]);
            for (std::string n; std::getline(ss, n, ',');)
                o.followers.push_back(std::stoi(n));
        } else if (a == "--rounds" && has_value) {
            o.rounds = std::max(1, std::stoi(argv[++i]));
        } else if (a == "--trace") {
            o.trace = true;
        } else if (a == "--help" || a == "-h") {
            return usage(0);
        } else {
            std::fprintf(stderr, "session_bench: unknown argument %s\n", a.c_str());
            return usage(2);
        }
    }
    if (o.smoke) {
        o.moving_s = 2.0;
        o.followers = {1, 5};
        o.stall_timeout_s = 1.0;
        o.rounds = 1;
    }
    if (moving)
        o.moving_s = *moving;
    if (o.followers.empty() || std::any_of(o.followers.begin(), o.followers.end(),
                                           [](int n) { return n < 1 || n > 60; })) {
        std::fprintf(stderr, "session_bench: follower counts must be 1 to 60\n");
        return 2;
    }

    tc::DatasetStore store;
    const auto egl = tc::gl::EglPlatform::options_from_environment();
    const tc::gl::GpuOptions gpu;
    auto service =
        tc::RenderService::start([egl, gpu] { return tc::gl::make_gl_backend(egl, gpu); }, store);
    if (!service) {
        std::fprintf(stderr, "session_bench: cannot render: %s\n", service.error().c_str());
        return 3;
    }
    std::promise<std::expected<tc::RenderService::LoadResult, tc::protocol::ProtocolError>> warm;
    (*service)->load("phantom", {}, [&warm](auto r) { warm.set_value(std::move(r)); });
    const auto phantom = warm.get_future().get();
    if (!phantom) {
        std::fprintf(stderr, "session_bench: %s\n", phantom.error().message.c_str());
        return 5;
    }

    // Open (no tokens: everyone is admin), no bookmarks; the default ladder (settle 150 ms).
    tc::ServerConfig cfg;
    cfg.stall_timeout = std::chrono::milliseconds(std::lround(o.stall_timeout_s * 1000));
    cfg.rejoin_grace = std::chrono::milliseconds(0);  // a closed connection has left at once
    cfg.metrics = std::make_shared<tc::ServerMetrics>();
    const tc::ServerMetrics& metrics = *cfg.metrics;
    asio::io_context server_io;
    auto work = asio::make_work_guard(server_io);
    auto server = std::make_unique<tc::WsServer>(server_io, cfg);
    const auto port = server->listen("127.0.0.1", 0);
    if (!port) {
        std::fprintf(stderr, "session_bench: %s\n", port.error().c_str());
        return 4;
    }
    server->start(**service, store);
    std::vector<std::thread> io_threads;
    for (int i = 0; i < 2; ++i)
        io_threads.emplace_back([&server_io] { server_io.run(); });

    const auto& info = (*service)->info();
    const std::string load_before = loadavg();
    std::string header = fmt::format(
        "# session_bench: review sessions over loopback, in-process server, one driver and N "
        "followers ({})\n"
        "# machine: {}, {} cores; load average {} at the start (a shared, busy machine)\n"
        "# GL_RENDERER: {} ({}; {})\n"
        "# phantom at {}x{}; per run {} s of driver updates at {} Hz, orbit {} rad/s; every "
        "client reads each frame's header (no JPEG decode) and acks it; max 2 frames in flight; "
        "settle {} ms; stall timeout {} s\n"
        "# frames: rendered (distinct state seq and level over all clients); server/render/encode "
        "ms: frame headers, mean and p95 over rendered frames\n"
        "# CPU ms/frame: (process CPU - the client thread's CPU) / frames rendered, over the "
        "run; cores: that CPU time / wall time\n"
        "# deliv: frames read per follower; m2p p95: per follower, update seq S sent by the "
        "driver -> that follower reads a frame with state seq >= S; med and worst over followers\n"
        "# while stalled: the others' p95 over the updates sent before the stalled one left; MB/s: "
        "server bytes out (10^6 B/s)\n",
        utc_now(), first_line_of("/proc/cpuinfo", "model name"),
        std::thread::hardware_concurrency(), load_before, info.renderer, info.gl_version,
        info.platform, o.width, o.height, o.moving_s, o.update_hz, o.orbit_rad_s,
        cfg.settle.count(), o.stall_timeout_s);
    std::printf("%s", header.c_str());
    std::fflush(stdout);

    int rc = 0;
    // A warm-up run (not reported): the renderer compiles its programs for this viewport.
    {
        Options w = o;
        w.moving_s = 1.0;
        try {
            (void)run_once(*port, metrics, 1, false, w);
        } catch (const std::exception& e) {
            std::fprintf(stderr, "session_bench: the warm-up run failed: %s\n", e.what());
            rc = 1;
        }
    }

    std::vector<Row> rows;  // every run
    for (int round = 1; round <= o.rounds; ++round) {
        for (int n : o.followers) {
            for (bool stalled : {false, true}) {
                std::fprintf(stderr, "session_bench: round %d: %d followers%s...\n", round, n,
                             stalled ? " and a stalled one" : "");
                Row row;
                row.followers = n;
                row.stalled = stalled;
                try {
                    row = run_once(*port, metrics, n, stalled, o);
                    row.round = round;
                } catch (const std::exception& e) {
                    std::fprintf(stderr, "session_bench: %d followers%s failed: %s\n", n,
                                 stalled ? " + stalled" : "", e.what());
                    rc = 1;
                }
                if (row.ok) {
                    std::printf(
                        "# round %d, N=%d%s: %d updates, %d frames rendered, %d read by the "
                        "driver, %d "
                        "errors; client thread %.2f cores\n",
                        round, n, stalled ? "+stalled" : "", row.updates, row.frames,
                        row.driver_frames, row.errors, row.client_cores);
                    std::fflush(stdout);
                    if (row.errors > 0 || row.frames == 0 || !(row.delivered_min > 0)) {
                        std::fprintf(stderr, "session_bench: N=%d%s: errors or no frames\n", n,
                                     stalled ? "+stalled" : "");
                        rc = 1;
                    }
                    if (stalled && !row.stalled_closed) {
                        std::fprintf(
                            stderr,
                            "session_bench: N=%d: the stalled follower was not closed with "
                            "not_reading: %s\n",
                            n, row.stalled_outcome.c_str());
                        rc = 1;
                    }
                }
                rows.push_back(row);
                // The session closes once everyone has gone.
                for (int i = 0; i < 1000 && server->review_sessions() > 0; ++i)
                    std::this_thread::sleep_for(std::chrono::milliseconds(10));
                if (server->review_sessions() > 0) {
                    std::fprintf(stderr, "session_bench: a session is still open after its run\n");
                    rc = 1;
                }
            }
        }
    }
    header += fmt::format("# load average {} at the end\n", loadavg());

    const std::vector<Row> medians = median_rows(rows, o);
    std::string t =
        o.rounds > 1 ? fmt::format("Medians over {} rounds (each figure on its own):\n", o.rounds)
                     : std::string();
    t += table(medians) + "\n" + ratios(medians, o);
    std::string rounds;
    for (int round = 1; round <= o.rounds && o.rounds > 1; ++round) {
        std::vector<Row> these;
        std::copy_if(rows.begin(), rows.end(), std::back_inserter(these),
                     [&](const Row& r) { return r.round == round; });
        t += fmt::format("round {}: {}\n", round, ratio_line(these, o));
        rounds += fmt::format("\nRound {}:\n{}", round, table(these));
    }
    std::printf("# load average %s at the end\n\n%s%s", loadavg().c_str(), t.c_str(),
                rounds.c_str());
    if (o.out) {
        fs::create_directories(*o.out);
        std::ofstream(*o.out / "session.txt") << header << "\n" << t << rounds;
        std::vector<Row> all = rows;
        all.insert(all.end(), medians.begin(), medians.end());
        std::ofstream(*o.out / "session.csv") << csv(all);
    }

    server->stop();
    work.reset();
    server_io.stop();
    for (auto& th : io_threads)
        th.join();
    server.reset();
    (*service)->stop();
    store.stop();
    return rc;
}
