// tensorcast bench: a fixed camera path (an orbit about the view's target) sent at a fixed rate
// over the stream; reports fps and motion-to-photon latency percentiles from the frames' echoed
// state seq, the server's share (header server time) and the bytes.

#include <fmt/format.h>

#include <chrono>
#include <cmath>
#include <iostream>
#include <map>
#include <thread>

#include "cli_common.hpp"
#include "commands.hpp"
#include "drive_control.hpp"
#include "scene_flags.hpp"
#include "stats.hpp"

namespace tc::cli {

namespace po = boost::program_options;
using nlohmann::json;
using Clock = std::chrono::steady_clock;

namespace {

constexpr std::string_view kCmd = "bench";

struct FrameRecord {
    Clock::time_point at;
    protocol::FrameHeader header;
};

/// Reads and acknowledges every message that is there within `wait`; frames go to `on_frame`.
template <class F>
std::expected<void, Failure> pump(Connection& c, std::chrono::milliseconds wait, F&& on_frame) {
    auto deadline = Clock::now() + wait;
    for (;;) {
        const auto now = Clock::now();
        const auto left =
            deadline > now ? std::chrono::duration_cast<std::chrono::milliseconds>(deadline - now)
                           : std::chrono::milliseconds(0);
        auto m = c.ws().poll(left);
        if (!m)
            return std::unexpected(Failure{kExitProtocol, m.error()});
        if (!*m)
            return {};
        const auto at = Clock::now();
        if ((*m)->binary) {
            auto f = decode(**m);
            if (!f)
                return std::unexpected(f.error());
            if (f->header.streamed) {
                if (auto ok = c.send(protocol::Ack{f->header.frame_number}); !ok)
                    return std::unexpected(ok.error());
            }
            on_frame(FrameRecord{at, f->header});
            deadline = at;  // drain what is already there, then return
            continue;
        }
        auto message = decode_control(**m);
        if (!message)
            return std::unexpected(message.error());
        if (const auto* e = std::get_if<protocol::ProtocolError>(&*message))
            return std::unexpected(server_failure(*e));
        deadline = at;
    }
}

std::string row(std::string_view name, const Summary& s) {
    return fmt::format("{:<12} {:>6} {:>8.1f} {:>8.1f} {:>8.1f} {:>8.1f} {:>8.1f} {:>8.1f}\n", name,
                       s.count, s.min, s.mean, s.p50, s.p95, s.p99, s.max);
}

}  // namespace

int bench_main(int argc, char** argv) {
    ConnectOptions conn;
    SceneFlags scene_flags;
    int steps = 120;
    double rate = 30.0, turns = 1.0, pitch = 0.0, max_p95 = 0.0;
    bool as_json = false;
    po::options_description opts("bench options");
    opts.add_options()("help,h", "show this help")("steps", po::value(&steps)->default_value(steps),
                                                   "camera updates on the path")(
        "rate", po::value(&rate)->default_value(rate), "updates per second")(
        "turns", po::value(&turns)->default_value(turns),
        "turns of the orbit over the path (1 = 360 degrees)")(
        "pitch", po::value(&pitch)->default_value(pitch),
        "degrees the path's circle is tilted above the starting view")(
        "json", po::bool_switch(&as_json), "print the results as one JSON object")(
        "max-p95-ms", po::value(&max_p95),
        "fail (exit 1) when the p95 latency is above this many ms");
    add_scene_options(opts, scene_flags);
    add_connect_options(opts, conn);
    po::variables_map vm;
    if (auto done = parse_command_line(
            kCmd, argc, argv, opts, vm,
            {std::string(
                 "Usage: tensorcast bench [options]\n\n"
                 "Loads a dataset, turns the stream on and sends a fixed camera path: --steps\n"
                 "updates at --rate per second orbiting the view's target (--turns, --pitch),\n"
                 "from the server's default view or --eye. Every stream frame is acknowledged.\n"
                 "Latency (motion to photon) of update S is the time from sending it to the\n"
                 "first frame whose state seq is S or later; fps counts the frames from the\n"
                 "first update to the frame showing the last. Also reported: the frames'\n"
                 "server time (header server_ms: from the update's arrival to the end of\n"
                 "encoding), render and encode times, the rest (net+client: each frame's newest\n"
                 "update's latency less the frame's server time), levels and bytes.\n\n"
                 "Example:\n"
                 "  tensorcast bench --size 512x512 --steps 120 --rate 30 --json\n\n"),
             "bench exits 1 when no frame came, when the last update was never shown, or\n"
             "when --max-p95-ms is exceeded.\n"}))
        return *done;
    if (steps < 1 || steps > 1000000)
        return usage_error(kCmd, "--steps must be in 1..1000000");
    if (!(rate > 0.0 && rate <= 1000.0))
        return usage_error(kCmd, "--rate must be in (0, 1000]");
    auto scene = scene_patch(scene_flags, vm);
    if (!scene)
        return usage_error(kCmd, scene.error());

    auto loaded = connect_and_load(kCmd, conn, scene_flags.dataset);
    if (!loaded)
        return loaded.error();
    Connection& cn = *loaded->connection;
    // Each update and each frame's ack is a message; the server drops those over its limit.
    if (const double limit = cn.welcome().capabilities.rate_per_s; limit > 0 && 2 * rate > limit) {
        std::cerr << fmt::format(
            "tensorcast bench: warning: {} updates a second and their frames' acks approach the "
            "server's limit of {} messages a second; messages over it are dropped\n",
            rate, limit);
    }
    const int width = scene->scene.viewport.width, height = scene->scene.viewport.height;
    protocol::Camera home =
        fit_aspect(loaded->loaded.default_camera, static_cast<double>(width) / height);
    if (scene->scene.camera)
        home = *scene->scene.camera;
    home = orbit(home, 0.0, pitch);
    json first = scene->patch;
    first["camera"] = protocol::camera_to_json(home);
    std::uint64_t seq = 2;
    if (auto ok = cn.send(protocol::Update{seq, first}); !ok)
        return report(kCmd, ok.error());
    if (auto ok = cn.send(protocol::Stream{.enabled = true}); !ok)
        return report(kCmd, ok.error());
    // Warm up: the first frame of the starting view (shaders compiled, textures resident).
    {
        bool warm = false;
        const auto deadline = Clock::now() + cn.timeout();
        while (!warm) {
            if (Clock::now() > deadline)
                return report(kCmd, {kExitProtocol, "no frame of the starting view came in time"});
            auto ok = pump(cn, std::chrono::milliseconds(50), [&](const FrameRecord& f) {
                warm = warm || (f.header.state_seq >= seq &&
                                f.header.level != protocol::Level::interactive);
            });
            if (!ok)
                return report(kCmd, ok.error());
        }
    }

    LatencyTracker tracker;
    std::vector<FrameRecord> frames;
    std::optional<Clock::time_point> last_shown;
    std::uint64_t last_seq = seq + static_cast<std::uint64_t>(steps);
    // Per frame that showed a new update: its newest update's latency less the frame's server
    // time (which counts from that update's arrival) is the network's and the client's share.
    std::vector<double> outside, newest;
    auto on_frame = [&](const FrameRecord& f) {
        if (!last_shown)
            frames.push_back(f);
        const auto done = tracker.frame(f.header.state_seq, f.at);
        if (!done.empty()) {
            newest.push_back(done.back());
            outside.push_back(done.back() - f.header.server_ms);
        }
        if (!last_shown && f.header.state_seq >= last_seq)
            last_shown = f.at;
    };
    const auto period = std::chrono::duration<double>(1.0 / rate);
    const auto t0 = Clock::now();
    for (int i = 1; i <= steps; ++i) {
        const auto when = t0 + std::chrono::duration_cast<Clock::duration>(period * (i - 1));
        for (;;) {
            const auto now = Clock::now();
            if (now >= when)
                break;
            auto ok = pump(cn,
                           std::chrono::duration_cast<std::chrono::milliseconds>(when - now) +
                               std::chrono::milliseconds(1),
                           on_frame);
            if (!ok)
                return report(kCmd, ok.error());
        }
        const double angle = 360.0 * turns * i / steps;
        ++seq;
        tracker.sent(seq, Clock::now());  // before the send: the server may read it at once
        const json step{{"camera", protocol::camera_to_json(orbit(home, angle, 0))}};
        if (auto ok = cn.send(protocol::Update{seq, step}); !ok)
            return report(kCmd, ok.error());
    }
    const auto deadline = Clock::now() + cn.timeout();
    while (!last_shown && Clock::now() < deadline) {
        if (auto ok = pump(cn, std::chrono::milliseconds(20), on_frame); !ok)
            return report(kCmd, ok.error());
    }
    (void)cn.send(protocol::Stream{.enabled = false});
    cn.ws().close();

    const double duration =
        std::chrono::duration<double>((last_shown ? *last_shown : Clock::now()) - t0).count();
    std::vector<double> server, render, encode;
    std::map<std::string, int> levels{{"interactive", 0}, {"full", 0}, {"lossless", 0}};
    std::uint64_t bytes = 0;
    for (const auto& f : frames) {
        server.push_back(f.header.server_ms);
        render.push_back(f.header.render_ms);
        encode.push_back(f.header.encode_ms);
        ++levels[std::string(protocol::to_string(f.header.level))];
        bytes += f.header.payload_size;
    }
    const Summary lat = summarize(tracker.latencies()), srv = summarize(server),
                  ren = summarize(render), enc = summarize(encode), net = summarize(outside),
                  fresh = summarize(newest);
    const double fps = duration > 0.0 ? static_cast<double>(frames.size()) / duration : 0.0;
    const std::size_t shown = tracker.latencies().size();
    std::vector<std::string> problems;
    if (frames.empty())
        problems.push_back("no frame came during the path");
    if (!last_shown) {
        problems.push_back(
            fmt::format("the last update (seq {}) was not shown within --timeout "
                        "({} s)",
                        last_seq, conn.timeout_s));
    }
    if (vm.count("max-p95-ms") && lat.p95 > max_p95)
        problems.push_back(
            fmt::format("p95 latency {:.1f} ms is above --max-p95-ms {}", lat.p95, max_p95));

    if (as_json) {
        json out{{"dataset", scene_flags.dataset},
                 {"size", {width, height}},
                 {"steps", steps},
                 {"rate_hz", rate},
                 {"turns", turns},
                 {"server", cn.welcome().server},
                 {"renderer", cn.welcome().renderer},
                 {"duration_s", duration},
                 {"frames", frames.size()},
                 {"fps", fps},
                 {"levels", levels},
                 {"updates", {{"sent", steps}, {"shown", shown}}},
                 {"latency_ms", to_json(lat)},
                 {"server_ms", to_json(srv)},
                 {"render_ms", to_json(ren)},
                 {"encode_ms", to_json(enc)},
                 {"newest_latency_ms", to_json(fresh)},
                 {"network_client_ms", to_json(net)},
                 {"bytes",
                  {{"total", bytes},
                   {"per_frame", frames.empty() ? 0.0 : double(bytes) / frames.size()}}},
                 {"ok", problems.empty()},
                 {"problems", problems}};
        std::cout << out.dump(2) << "\n";
    } else {
        std::cout << fmt::format(
            "tensorcast bench: {} at {}x{}, {} updates at {} Hz ({} turn(s) of the orbit), stream "
            "with acks\nserver {}, renderer {}\n\n",
            scene_flags.dataset, width, height, steps, rate, turns, cn.welcome().server,
            cn.welcome().renderer);
        std::cout << fmt::format("{:<12} {:>6} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8}\n", "", "count",
                                 "min", "mean", "p50", "p95", "p99", "max");
        std::cout << row("latency ms", lat) << row("server ms", srv) << row("render ms", ren)
                  << row("encode ms", enc) << row("net+client", net) << "\n";
        std::cout << fmt::format(
            "frames   {} in {:.2f} s: {:.1f} fps (interactive {}, full {}, lossless {})\n",
            frames.size(), duration, fps, levels["interactive"], levels["full"],
            levels["lossless"]);
        std::cout << fmt::format("updates  {} sent, {} shown", steps, shown);
        if (fresh.count && fresh.mean > 0.0) {
            std::cout << fmt::format(
                "; the server's share of the latency: {:.0f} % (mean server {:.1f} ms of {:.1f} "
                "ms for each frame's newest update)",
                100.0 * srv.mean / fresh.mean, srv.mean, fresh.mean);
        }
        std::cout << "\n";
        std::cout << fmt::format("bytes    {:.2f} MiB, {:.1f} KiB per frame ({:.1f} Mbit/s)\n",
                                 bytes / 1048576.0,
                                 frames.empty() ? 0.0 : bytes / 1024.0 / frames.size(),
                                 duration > 0 ? bytes * 8.0 / duration / 1e6 : 0.0);
        for (const auto& p : problems)
            std::cout << "PROBLEM: " << p << "\n";
    }
    return problems.empty() ? kExitOk : kExitFailed;
}

}  // namespace tc::cli
