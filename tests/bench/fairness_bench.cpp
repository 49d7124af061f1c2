// fairness_bench: one client must not take the others' share (issue 15).
//
// The real server in-process (DatasetStore with the phantom, RenderService with the GL backend,
// WsServer open: every client is admin), on a free loopback port. A well-behaved "probe" client
// renders 256x256 frames of the phantom at the balanced preset, one at a time, and its time per
// frame (render request sent -> frame read) is measured unloaded and then under each load:
//
//   heavy      another client's one costly frame (4096x4096 at the reference preset; 1024x1024
//              with --smoke) in flight the whole time: the frame is rendered in tiles of
//              --tile-msamples between the probe's frames. Also run with --tile-msamples 0 (every
//              frame whole, as before) for the comparison.
//   crowd      8 connections keeping 4 renders each in flight (256x256): the render thread takes
//              turns between connections.
//   lockout    255 connections that never authenticate (a third send nothing, a third drip an
//              HTTP request, a third upgrade and never say hello), from 85 loopback addresses:
//              the probe connects afresh for every frame (connect, hello, load, render).
//
// Per load: the probe's median, p95 and worst time against its unloaded median (ratio), and how
// long the heavy frame itself took. The aim: the probe within 2x of its unloaded time. The
// machine is shared and busy, so ratios measured in one run are what counts.
//
// Usage: fairness_bench [--smoke] [--out DIR] [--frames N] [--tile-msamples M]
//                       [--loads heavy,whole,crowd,lockout]   (which loads; default all)
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <future>
#include <memory>
#include <optional>
#include <string>
#include <string_view>
#include <thread>
#include <vector>

#include <fmt/format.h>

#include <boost/asio/executor_work_guard.hpp>
#include <boost/asio/io_context.hpp>
#include <boost/asio/ip/tcp.hpp>
#include <boost/asio/write.hpp>
#include <nlohmann/json.hpp>

#include "data/datasets.hpp"
#include "gl/gl_backend.hpp"
#include "net/server.hpp"
#include "render/render_service.hpp"
#include "tensorcast/protocol/frame.hpp"
#include "ws_client.hpp"

#include "bench_support.hpp"

namespace {

namespace asio = boost::asio;
namespace fs = std::filesystem;
using json = nlohmann::json;
using Clock = std::chrono::steady_clock;
using namespace std::chrono_literals;
using tc::bench::fmt_num;
using tc::bench::max_of;
using tc::bench::median;
using tc::bench::quantile;

struct Options {
    bool smoke = false;
    std::optional<fs::path> out;
    int frames = 20;
    double tile_msamples = 32;
    std::string loads = "heavy,whole,crowd,lockout";  // which loads to run
    bool runs(std::string_view load) const {
        return ("," + loads + ",").find("," + std::string(load) + ",") != std::string::npos;
    }
};

json view(int w, int h, const char* preset) {
    return {{"viewport", {{"width", w}, {"height", h}}}, {"quality", {{"preset", preset}}}};
}

/// A connected client that has said hello and loaded the phantom at `scene`.
std::unique_ptr<tc::client::WsClient> ready_client(std::uint16_t port, const json& scene) {
    auto c = std::make_unique<tc::client::WsClient>();
    if (!c->connect({"127.0.0.1", std::to_string(port), "/v1"}, 10s))
        return nullptr;
    auto roundtrip = [&](const json& m) -> json {
        if (!c->send_json(m, 10s))
            return json();
        auto r = c->read_json(60s);
        return r ? *r : json();
    };
    if (roundtrip({{"type", "hello"}, {"protocol", 1}})["type"] != "welcome")
        return nullptr;
    if (roundtrip({{"type", "load"}, {"dataset", "phantom"}})["type"] != "loaded")
        return nullptr;
    if (!c->send_json({{"type", "update"}, {"seq", 1}, {"scene", scene}}, 10s))
        return nullptr;
    return c;
}

/// One render on `c`: ms from the request to its frame; nullopt on an error reply or failure.
/// The server's side of the probe's frames, from their headers: where the time went.
struct ServerSide {
    std::vector<double> server_ms, render_ms, encode_ms;
    void clear() { server_ms.clear(), render_ms.clear(), encode_ms.clear(); }
};

std::optional<double> render_once(tc::client::WsClient& c, ServerSide* side = nullptr) {
    const auto t0 = Clock::now();
    if (!c.send_json({{"type", "render"}, {"level", "full"}}, 10s))
        return std::nullopt;
    for (;;) {
        auto m = c.read(300s);
        if (!m)
            return std::nullopt;
        if (m->binary) {
            const double ms = tc::bench::ms_between(t0, Clock::now());
            auto f = tc::protocol::decode_frame(m->data);
            if (side && f) {
                side->server_ms.push_back(f->header.server_ms);
                side->render_ms.push_back(f->header.render_ms + f->header.readback_ms);
                side->encode_ms.push_back(f->header.encode_ms);
            }
            return ms;
        }
        const json j = json::parse(m->text(), nullptr, false);
        if (j.value("type", "") == "error")
            return std::nullopt;
    }
}

struct Row {
    std::string load;
    double unloaded_ms = 0;
    std::vector<double> loaded_ms;
    std::string note;
    ServerSide alone, loaded;  // the probe's frame headers
};

/// "server 41/80 (p95 95), render 30/33, encode 5/6": the probe's medians alone/loaded.
std::string server_side(const Row& r) {
    return fmt::format(
        "; probe's server_ms {}/{} (loaded p95 {}), render {}/{}, encode {}/{} "
        "(alone/loaded)",
        fmt_num(median(r.alone.server_ms)), fmt_num(median(r.loaded.server_ms)),
        fmt_num(quantile(r.loaded.server_ms, 0.95)), fmt_num(median(r.alone.render_ms)),
        fmt_num(median(r.loaded.render_ms)), fmt_num(median(r.alone.encode_ms)),
        fmt_num(median(r.loaded.encode_ms)));
}

std::string table(const std::vector<Row>& rows) {
    std::string t = fmt::format("{:<34} {:>9} {:>9} {:>9} {:>9} {:>7} {:>7}  {}\n", "load",
                                "alone ms", "med ms", "p95 ms", "max ms", "med x", "p95 x", "note");
    for (const auto& r : rows) {
        const double med = median(r.loaded_ms), p95 = quantile(r.loaded_ms, 0.95);
        t += fmt::format("{:<34} {:>9} {:>9} {:>9} {:>9} {:>7} {:>7}  {}\n", r.load,
                         fmt_num(r.unloaded_ms), fmt_num(med), fmt_num(p95),
                         fmt_num(max_of(r.loaded_ms)), fmt_num(med / r.unloaded_ms, 2),
                         fmt_num(p95 / r.unloaded_ms, 2), r.note);
    }
    return t;
}

}  // namespace

int main(int argc, char** argv) {
    Options o;
    for (int i = 1; i < argc; ++i) {
        const std::string a = argv[i];
        if (a == "--smoke") {
            o.smoke = true;
            o.frames = 4;
        } else if (a == "--out" && i + 1 < argc) {
            o.out = argv[++i];
        } else if (a == "--frames" && i + 1 < argc) {
            o.frames = std::max(2, std::atoi(argv[++i]));
        } else if (a == "--tile-msamples" && i + 1 < argc) {
            o.tile_msamples = std::atof(argv[++i]);
        } else if (a == "--loads" && i + 1 < argc) {
            o.loads = argv[++i];
        } else {
            std::fprintf(stderr,
                         "usage: fairness_bench [--smoke] [--out DIR] [--frames N] "
                         "[--tile-msamples M] [--loads heavy,whole,crowd,lockout]\n");
            return a == "--help" || a == "-h" ? 0 : 2;
        }
    }

    tc::DatasetStore store;
    const auto egl = tc::gl::EglPlatform::options_from_environment();
    const tc::gl::GpuOptions gpu;
    auto service =
        tc::RenderService::start([egl, gpu] { return tc::gl::make_gl_backend(egl, gpu); }, store);
    if (!service) {
        std::fprintf(stderr, "fairness_bench: cannot render: %s\n", service.error().c_str());
        return 3;
    }
    tc::ServerConfig cfg;
    cfg.tile_samples = o.tile_msamples * 1e6;
    cfg.max_renders_in_flight = 4;
    cfg.rate_per_s = 10000;
    cfg.rate_burst = 10000;
    cfg.http_timeout = 60s;  // the lockout load holds its connections for the whole run
    cfg.hello_timeout = 60s;
    asio::io_context io;
    auto work = asio::make_work_guard(io);
    tc::WsServer server(io, cfg);
    const auto port = server.listen("127.0.0.1", 0);
    if (!port) {
        std::fprintf(stderr, "fairness_bench: %s\n", port.error().c_str());
        return 4;
    }
    server.start(**service, store);
    std::vector<std::thread> io_threads;
    for (int i = 0; i < 2; ++i)
        io_threads.emplace_back([&io] { io.run(); });

    const json probe_view = view(256, 256, "balanced");
    const int heavy_side = o.smoke ? 1024 : 4096;
    auto probe = ready_client(*port, probe_view);
    if (!probe) {
        std::fprintf(stderr, "fairness_bench: the probe client could not start\n");
        return 5;
    }
    (void)render_once(*probe);  // the program for this scene is compiled once, unmeasured
    auto unloaded = [&](ServerSide* side) {
        std::vector<double> v;
        for (int i = 0; i < o.frames; ++i) {
            if (auto ms = render_once(*probe, side))
                v.push_back(*ms);
        }
        return median(v);
    };
    std::vector<Row> rows;
    int failures = 0;

    // ---- heavy: one costly frame in flight, tiled and whole ----
    for (const double tile : {o.tile_msamples * 1e6, 0.0}) {
        if (!o.runs(tile > 0 ? "heavy" : "whole"))
            continue;
        (*service)->set_tile_samples(tile);
        Row r;
        r.load =
            fmt::format("heavy {0}x{0} reference, {1}", heavy_side,
                        tile > 0 ? fmt::format("tiles {:g} M", tile / 1e6) : std::string("whole"));
        r.unloaded_ms = unloaded(&r.alone);
        auto heavy = ready_client(*port, view(heavy_side, heavy_side, "reference"));
        if (!heavy) {
            ++failures;
            continue;
        }
        (void)render_once(*heavy);  // compile its program first: the figure is about rendering
        std::promise<std::optional<double>> heavy_done;
        auto heavy_future = heavy_done.get_future();
        std::thread ht([&] { heavy_done.set_value(render_once(*heavy)); });
        std::this_thread::sleep_for(100ms);
        while (heavy_future.wait_for(0s) != std::future_status::ready && r.loaded_ms.size() < 200) {
            if (auto ms = render_once(*probe, &r.loaded))
                r.loaded_ms.push_back(*ms);
            else
                ++failures;
        }
        ht.join();
        const auto heavy_ms = heavy_future.get();
        if (!heavy_ms)
            ++failures;
        r.note = fmt::format("the heavy frame took {} ms; {} probe frames meanwhile",
                             fmt_num(heavy_ms.value_or(NAN), 0), r.loaded_ms.size()) +
                 server_side(r);
        rows.push_back(std::move(r));
    }
    (*service)->set_tile_samples(cfg.tile_samples);

    // ---- crowd: 8 connections with 4 renders each in flight ----
    if (o.runs("crowd")) {
        Row r;
        r.load = "crowd 8 x 4 renders in flight";
        r.unloaded_ms = unloaded(&r.alone);
        std::atomic<bool> stop{false};
        std::atomic<int> crowd_frames{0};
        std::vector<std::thread> crowd;
        for (int i = 0; i < 8; ++i) {
            crowd.emplace_back([&] {
                auto c = ready_client(*port, probe_view);
                if (!c)
                    return;
                for (int k = 0; k < 4; ++k)
                    (void)c->send_json({{"type", "render"}, {"level", "full"}}, 10s);
                while (!stop) {
                    auto m = c->read(60s);
                    if (!m)
                        return;
                    if (m->binary) {
                        ++crowd_frames;
                        (void)c->send_json({{"type", "render"}, {"level", "full"}}, 10s);
                    }
                }
            });
        }
        std::this_thread::sleep_for(1500ms);
        // As many probe frames as under the heavy frame (200), so that the p95 is not one
        // outlier of 20.
        for (int i = 0; i < (o.smoke ? o.frames : 200); ++i) {
            if (auto ms = render_once(*probe, &r.loaded))
                r.loaded_ms.push_back(*ms);
            else
                ++failures;
        }
        stop = true;
        for (auto& t : crowd)
            t.join();
        r.note = fmt::format("{} crowd frames meanwhile", crowd_frames.load()) + server_side(r);
        rows.push_back(std::move(r));
    }

    // ---- lockout: 255 connections that never authenticate ----
    if (o.runs("lockout")) {
        Row r;
        r.load = "lockout 255 unauthenticated";
        auto fresh = [&]() -> std::optional<double> {
            const auto t0 = Clock::now();
            auto c = ready_client(*port, probe_view);
            if (!c)
                return std::nullopt;
            if (!render_once(*c))
                return std::nullopt;
            return tc::bench::ms_between(t0, Clock::now());
        };
        std::vector<double> alone;
        for (int i = 0; i < o.frames; ++i) {
            if (auto ms = fresh())
                alone.push_back(*ms);
        }
        r.unloaded_ms = median(alone);
        asio::io_context cio;
        std::vector<std::unique_ptr<asio::ip::tcp::socket>> attack;
        for (int i = 0; i < 255; ++i) {
            auto s = std::make_unique<asio::ip::tcp::socket>(cio);
            boost::system::error_code ec;
            s->open(asio::ip::tcp::v4(), ec);
            s->bind({asio::ip::make_address(fmt::format("127.0.2.{}", 2 + i % 85)), 0}, ec);
            s->connect({asio::ip::make_address("127.0.0.1"), *port}, ec);
            if (i % 3 == 1) {
                asio::write(*s, asio::buffer(std::string("GET /v1 HTTP/1.1\r\nHost: x\r\n")), ec);
            } else if (i % 3 == 2) {
                asio::write(*s,
                            asio::buffer(std::string(
                                "GET /v1 HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\n"
                                "Connection: Upgrade\r\nSec-WebSocket-Key: "
                                "dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n")),
                            ec);
            }
            attack.push_back(std::move(s));
        }
        std::this_thread::sleep_for(500ms);
        int locked_out = 0;
        for (int i = 0; i < o.frames; ++i) {
            if (auto ms = fresh())
                r.loaded_ms.push_back(*ms);
            else
                ++locked_out;
        }
        r.note = fmt::format("connect+hello+load+render each time; {} of {} refused", locked_out,
                             o.frames);
        failures += locked_out;
        rows.push_back(std::move(r));
    }

    const auto& info = (*service)->info();
    const std::string text = fmt::format(
        "# fairness_bench: the probe client's 256x256 balanced frame (render -> frame read), "
        "alone and under each load; in-process server, {} ({})\n"
        "# tile budget {:g} M samples; 'x': the loaded figure over the unloaded median; aim: "
        "within 2x\n{}",
        info.renderer, info.gl_version, o.tile_msamples, table(rows));
    std::fputs(text.c_str(), stdout);
    if (o.out) {
        fs::create_directories(*o.out);
        std::ofstream(*o.out / "fairness.txt") << text;
        std::ofstream csv(*o.out / "fairness.csv");
        csv << "load,unloaded_ms,median_ms,p95_ms,max_ms,frames\n";
        for (const auto& r : rows)
            csv << fmt::format("\"{}\",{:.2f},{:.2f},{:.2f},{:.2f},{}\n", r.load, r.unloaded_ms,
                               median(r.loaded_ms), quantile(r.loaded_ms, 0.95),
                               max_of(r.loaded_ms), r.loaded_ms.size());
    }
    probe.reset();
    server.stop();
    work.reset();
    io.stop();
    for (auto& t : io_threads)
        t.join();
    (*service)->stop();
    store.stop();
    if (failures > 0) {
        std::fprintf(stderr, "fairness_bench: %d requests failed\n", failures);
        return 1;
    }
    return 0;
}
