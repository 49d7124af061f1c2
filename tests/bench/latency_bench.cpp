// latency_bench: motion-to-photon latency of protocol v1 over loopback.
//
// Starts the real server in-process (DatasetStore, RenderService with the GL backend, the
// phantom loaded once, WsServer, io_context threads: as server/main.cpp does) on a free
// loopback port, and drives it with its own asynchronous Beast WebSocket client on one
// io_context thread: a read loop that decodes and acknowledges every stream frame, and a timer
// that sends `update`s at 60 Hz along a camera orbit (the moving phase), then a few updates far
// apart that each settle into a full and a lossless frame (the still phase).
//
// For each frame: its header (level, state seq, bytes, render/readback/encode/server ms) and,
// client side, motion-to-photon = (time the frame is decoded) - (time the update with its state
// seq was sent). Reported per level and size: fps, m2p percentiles, the server's stages, the
// wait before rendering, network+decode, bytes, and end-to-end over the stages. Then, on the
// received JPEG frames' pixels, the project's encode_image against a bare tjCompress2 call with
// the same quality and subsampling (interleaved in one thread, medians).
//
// Why end-to-end exceeds render + readback + encode even on an idle link: the stream renders
// only the newest state and one frame at a time, so while the camera moves the render thread is
// (nearly) always busy with the previous frame when an update arrives. Updates arrive at times
// independent of the render cycle, so an update lands uniformly within a render in progress
// and waits for the rest of it: on average half a render (plus readback), before its own frame
// starts. With renders back to back, m2p ~ 1.5 x render + readback + encode + network, i.e. a
// ratio near 1.3-1.5 when rendering dominates; the ratio reaches ~1 only when the renderer is
// idle when the update arrives (render time well under the update interval).
//
// Usage: latency_bench [--smoke] [--out DIR] [--data DIR] [--moving-s S] [--still N]
#include <turbojpeg.h>

#include <utility>  // before Boost 1.74 asio/awaitable.hpp, which uses std::exchange

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <deque>
#include <exception>
#include <filesystem>
#include <fstream>
#include <future>
#include <map>
#include <optional>
#include <string>
#include <thread>
#include <vector>

#include <fmt/format.h>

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

#include "codec/encoder.hpp"
#include "data/datasets.hpp"
#include "gl/gl_backend.hpp"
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

struct Options {
    bool smoke = false;
    std::optional<fs::path> out;
    fs::path data = TENSORCAST_SHARED_DATA_DIR;
    double moving_s = 10.0;
    int still_updates = 8;
    double still_gap_s = 0.8;
    double orbit_rad_s = 0.5;
    double update_hz = 60.0;
    bool trace = false;  // a line per frame on stderr
};

enum class Phase { warmup, moving, still };

struct FrameRecord {
    Phase phase = Phase::warmup;
    tc::protocol::FrameHeader header;
    std::size_t bytes = 0;  // the whole message
    double m2p_ms = NAN;    // NaN: the update was not sent by the timed phases
    double decode_ms = 0.0;
    double received_ms = NAN;  // the whole message read, since the update was sent
};

/// Decoded pixels of a received JPEG frame, kept for the encoder comparison.
struct EncodeSample {
    Level level = Level::full;
    tc::Image image;
    tc::EncodeOptions options;
    float header_encode_ms = 0.0f;
};

struct SessionResult {
    std::vector<FrameRecord> frames;
    std::vector<EncodeSample> samples;
    double moving_s = 0.0;
    int updates_sent = 0;
    int errors = 0;
    std::string renderer;  // welcome.renderer
};

/// The client of one run: one connection, everything on one io_context thread.
class Client {
  public:
    Client(asio::io_context& io, std::uint16_t port, std::string dataset, int width, int height,
           const Options& o)
        : ws_(io),
          timer_(io),
          port_(port),
          dataset_(std::move(dataset)),
          width_(width),
          height_(height),
          o_(o) {}

    asio::awaitable<void> run() {
        const asio::ip::tcp::endpoint ep(asio::ip::make_address("127.0.0.1"), port_);
        co_await beast::get_lowest_layer(ws_).async_connect(ep, use_awaitable);
        // Small messages (updates, acks) must not wait for Nagle behind unacknowledged data.
        beast::get_lowest_layer(ws_).socket().set_option(asio::ip::tcp::no_delay(true));
        beast::get_lowest_layer(ws_).expires_never();
        ws_.set_option(beast::websocket::stream_base::timeout::suggested(beast::role_type::client));
        co_await ws_.async_handshake(fmt::format("127.0.0.1:{}", port_),
                                     std::string(tc::protocol::kWebSocketPath), use_awaitable);
        asio::co_spawn(ws_.get_executor(), read_loop(), asio::detached);

        send(json{{"type", "hello"}, {"protocol", 1}, {"client", "latency_bench"}});
        co_await wait_for([&] { return welcomed_; }, 10.0, "welcome");
        send(json{{"type", "load"}, {"dataset", dataset_}});
        co_await wait_for([&] { return loaded_.has_value(); }, 300.0, "loaded");

        const json& cam = loaded_->at("default_camera");
        target_ = vec3(cam.at("target"));
        const Vec3 eye = vec3(cam.at("eye"));
        offset_ = {eye.x - target_.x, eye.y - target_.y, eye.z - target_.z};
        up_ = vec3(cam.at("up"));
        fov_ = cam.value("fov_deg", 35.0);

        // The viewport and the first camera, then the stream: its first frame is a full one,
        // then the lossless one; they are the warm-up, not counted.
        send_update(0.0, true);
        send(json{{"type", "stream"}, {"enabled", true}, {"lossless", true}});
        co_await wait_for([&] { return warm_lossless_; }, 30.0, "the first lossless frame");
        co_await sleep(0.2);

        // Moving phase: updates at a fixed rate along the orbit.
        phase_ = Phase::moving;
        const auto period = std::chrono::duration<double>(1.0 / o_.update_hz);
        const auto start = Clock::now();
        const int n = static_cast<int>(std::lround(o_.moving_s * o_.update_hz));
        for (int k = 0; k < n; ++k) {
            timer_.expires_at(start + std::chrono::duration_cast<Clock::duration>(period * k));
            co_await timer_.async_wait(use_awaitable);
            send_update(o_.orbit_rad_s * ms_between(start, Clock::now()) / 1000.0, false);
        }
        const double angle_end = o_.orbit_rad_s * o_.moving_s;
        co_await sleep(1.0 / o_.update_hz);
        result_.moving_s = ms_between(start, Clock::now()) / 1000.0;

        // Still phase: single updates far apart; each gives an interactive, a full and a
        // lossless frame.
        co_await sleep(o_.still_gap_s);
        phase_ = Phase::still;
        for (int k = 0; k < o_.still_updates; ++k) {
            const auto sent = Clock::now();
            send_update(angle_end + 0.3 * (k + 1), false);
            // Far apart: at least the gap, and until its lossless frame is in (a full render
            // at 1024x768 on llvmpipe takes longer than the gap; an update before the lossless
            // frame would make it stale and the server drops it).
            const std::uint64_t seq = seq_;
            co_await wait_for([&] { return lossless_seq_ >= seq; }, 30.0, "a lossless frame");
            const double left = o_.still_gap_s - ms_between(sent, Clock::now()) / 1000.0;
            co_await sleep(std::max(left, 0.1));
        }
        send(json{{"type", "stream"}, {"enabled", false}});
        co_await sleep(0.1);
        closing_ = true;
        co_await ws_.async_close(beast::websocket::close_code::normal, use_awaitable);
    }

    SessionResult& result() { return result_; }

  private:
    asio::awaitable<void> sleep(double s) {
        asio::steady_timer t(ws_.get_executor());
        t.expires_after(
            std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(s)));
        co_await t.async_wait(use_awaitable);
    }

    template <class Pred>
    asio::awaitable<void> wait_for(Pred pred, double timeout_s, const char* what) {
        const auto until = Clock::now() + std::chrono::duration_cast<Clock::duration>(
                                              std::chrono::duration<double>(timeout_s));
        while (!pred()) {
            if (Clock::now() > until || read_failed_)
                throw std::runtime_error(fmt::format("no {} within {} s", what, timeout_s));
            co_await sleep(0.001);
        }
    }

    void send_update(double angle, bool with_viewport) {
        const Vec3 off = rotate(offset_, up_, angle);
        json scene{{"camera",
                    {{"eye", to_json({target_.x + off.x, target_.y + off.y, target_.z + off.z})},
                     {"target", to_json(target_)},
                     {"up", to_json(up_)},
                     {"fov_deg", fov_}}}};
        if (with_viewport)
            scene["viewport"] = {{"width", width_}, {"height", height_}};
        const std::uint64_t seq = ++seq_;
        sent_[seq] = {Clock::now(), phase_};
        if (phase_ != Phase::warmup)
            ++result_.updates_sent;
        send(json{{"type", "update"}, {"seq", seq}, {"scene", std::move(scene)}});
    }

    /// Queues a text message; one write in flight at a time (all on this thread).
    void send(const json& j) {
        out_.push_back(j.dump());
        if (!writing_) {
            writing_ = true;
            asio::co_spawn(ws_.get_executor(), write_loop(), asio::detached);
        }
    }

    asio::awaitable<void> write_loop() {
        try {
            while (!out_.empty()) {
                ws_.text(true);
                co_await ws_.async_write(asio::buffer(out_.front()), use_awaitable);
                out_.pop_front();
            }
        } catch (const std::exception& e) {
            if (!closing_)
                std::fprintf(stderr, "latency_bench: write: %s\n", e.what());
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
                const auto data = buf.cdata();
                const std::span<const std::uint8_t> bytes(
                    static_cast<const std::uint8_t*>(data.data()), data.size());
                if (ws_.got_binary())
                    on_frame(bytes);
                else
                    on_text(std::string(reinterpret_cast<const char*>(bytes.data()), bytes.size()));
            }
        } catch (const std::exception& e) {
            if (!closing_) {
                std::fprintf(stderr, "latency_bench: read: %s\n", e.what());
                read_failed_ = true;
            }
        }
    }

    void on_text(const std::string& text) {
        const json j = json::parse(text, nullptr, false);
        const std::string type = j.is_object() ? j.value("type", "") : "";
        if (type == "welcome") {
            welcomed_ = true;
            result_.renderer = j.value("renderer", "");
        } else if (type == "loaded") {
            loaded_ = j;
        } else {
            ++result_.errors;
            std::fprintf(stderr, "latency_bench: server says: %s\n", text.c_str());
        }
    }

    void on_frame(std::span<const std::uint8_t> bytes) {
        auto f = tc::protocol::decode_frame(bytes);
        if (!f) {
            ++result_.errors;
            std::fprintf(stderr, "latency_bench: bad frame: %s\n", f.error().c_str());
            return;
        }
        const auto t0 = Clock::now();
        auto image = tc::decode_image(f->payload);
        const auto t1 = Clock::now();
        if (!image) {
            ++result_.errors;
            std::fprintf(stderr, "latency_bench: undecodable frame: %s\n", image.error().c_str());
            return;
        }
        const auto& h = f->header;
        FrameRecord r;
        r.header = h;
        r.bytes = bytes.size();
        r.decode_ms = ms_between(t0, t1);
        const auto s = sent_.find(h.state_seq);
        r.phase = s != sent_.end() ? s->second.phase : Phase::warmup;
        if (s != sent_.end() && r.phase != Phase::warmup) {
            r.m2p_ms = ms_between(s->second.at, t1);
            r.received_ms = ms_between(s->second.at, t0);
        }
        if (o_.trace)
            std::fprintf(stderr,
                         "frame %llu seq %llu %s %ux%u %zu B: recv %.1f m2p %.1f | server %.1f "
                         "render %.1f readback %.2f encode %.2f\n",
                         static_cast<unsigned long long>(h.frame_number),
                         static_cast<unsigned long long>(h.state_seq),
                         std::string(tc::protocol::to_string(h.level)).c_str(), h.width, h.height,
                         bytes.size(), r.received_ms, r.m2p_ms, h.server_ms, h.render_ms,
                         h.readback_ms, h.encode_ms);
        if (h.streamed)
            send(json{{"type", "ack"}, {"frame", h.frame_number}});
        if (r.phase == Phase::warmup && h.level == Level::lossless)
            warm_lossless_ = true;
        if (h.level == Level::lossless)
            lossless_seq_ = std::max(lossless_seq_, h.state_seq);
        // Keep some JPEG frames' pixels for the encoder comparison (after the run).
        if (r.phase != Phase::warmup && h.encoding == tc::protocol::Encoding::jpeg) {
            const bool interactive = h.level == Level::interactive;
            int& count = interactive ? kept_interactive_ : kept_full_;
            int& seen = interactive ? seen_interactive_ : seen_full_;
            if (count < 24 && (!interactive || seen % 8 == 0)) {
                EncodeSample e;
                e.level = h.level;
                e.image = std::move(*image);
                e.options.encoding = tc::protocol::Encoding::jpeg;
                e.options.jpeg_quality = interactive ? 80 : 95;  // the ServerConfig defaults
                e.options.subsampling =
                    h.subsampled ? tc::Subsampling::s420 : tc::Subsampling::s444;
                e.header_encode_ms = h.encode_ms;
                result_.samples.push_back(std::move(e));
                ++count;
            }
            ++seen;
        }
        result_.frames.push_back(r);
    }

    struct Sent {
        Clock::time_point at;
        Phase phase;
    };

    beast::websocket::stream<beast::tcp_stream> ws_;
    asio::steady_timer timer_;
    std::uint16_t port_;
    std::string dataset_;
    int width_, height_;
    const Options& o_;
    std::deque<std::string> out_;
    bool writing_ = false, closing_ = false, read_failed_ = false;
    bool welcomed_ = false, warm_lossless_ = false;
    std::optional<json> loaded_;
    Vec3 target_, offset_, up_{0, 0, 1};
    double fov_ = 35.0;
    std::uint64_t seq_ = 0;
    std::uint64_t lossless_seq_ = 0;  // the newest state seq shown by a lossless frame
    Phase phase_ = Phase::warmup;
    std::map<std::uint64_t, Sent> sent_;
    int kept_interactive_ = 0, kept_full_ = 0, seen_interactive_ = 0, seen_full_ = 0;
    SessionResult result_;
};

SessionResult run_session(std::uint16_t port, const std::string& dataset, int w, int h,
                          const Options& o) {
    asio::io_context io;
    Client client(io, port, dataset, w, h, o);
    std::exception_ptr failure;
    asio::co_spawn(io, client.run(), [&](std::exception_ptr e) { failure = e; });
    io.run();
    if (failure)
        std::rethrow_exception(failure);
    return std::move(client.result());
}

struct EncodeCompare {
    int samples = 0;
    double encode_image_ms = NAN, tj_ms = NAN, header_encode_ms = NAN;
    double ratio() const { return encode_image_ms / tj_ms; }
};

/// encode_image against tjCompress2 (handle and buffer made once, as a bare caller would) on
/// the same pixels, back to back in this thread, the order alternating; medians.
EncodeCompare compare_encoders(const std::vector<EncodeSample>& samples, Level level, int rounds) {
    EncodeCompare c;
    std::vector<double> mine, tj, hdr;
    tjhandle handle = tjInitCompress();
    if (handle == nullptr)
        throw std::runtime_error("tjInitCompress failed");
    std::vector<unsigned char> buffer;
    for (const auto& s : samples) {
        if (s.level != level)
            continue;
        ++c.samples;
        hdr.push_back(s.header_encode_ms);
        const int samp = s.options.subsampling == tc::Subsampling::s420 ? TJSAMP_420 : TJSAMP_444;
        buffer.resize(tjBufSize(s.image.width, s.image.height, samp));
        const auto run_tj = [&] {
            unsigned char* out = buffer.data();
            unsigned long size = buffer.size();
            const auto t0 = Clock::now();
            if (tjCompress2(handle, s.image.rgba.data(), s.image.width, s.image.width * 4,
                            s.image.height, TJPF_RGBX, &out, &size, samp, s.options.jpeg_quality,
                            TJFLAG_NOREALLOC) != 0)
                throw std::runtime_error(tjGetErrorStr2(handle));
            tj.push_back(ms_between(t0, Clock::now()));
        };
        const auto run_mine = [&] {
            const auto t0 = Clock::now();
            auto r = tc::encode_image(s.image, s.options);
            mine.push_back(ms_between(t0, Clock::now()));
            if (!r)
                throw std::runtime_error(r.error());
        };
        run_tj();  // warm both (caches, the encoder's thread-local handle)
        run_mine();
        tj.pop_back();
        mine.pop_back();
        for (int r = 0; r < rounds; ++r) {
            if (r % 2 == 0) {
                run_mine();
                run_tj();
            } else {
                run_tj();
                run_mine();
            }
        }
    }
    tjDestroy(handle);
    c.encode_image_ms = median(mine);
    c.tj_ms = median(tj);
    c.header_encode_ms = median(hdr);
    return c;
}

struct Row {
    std::string dataset;
    int width = 0, height = 0;
    Level level = Level::full;
    int frames = 0;
    double fps = NAN;
    double p50 = NAN, p95 = NAN, p99 = NAN, p50_minus_settle = NAN;
    double render = NAN, readback = NAN, encode = NAN, server = NAN, wait = NAN;
    double net_decode = NAN, decode = NAN, bytes = NAN;
    double ratio_median = NAN, ratio_of_medians = NAN;
    EncodeCompare enc;
};

Row summarise(const SessionResult& s, const std::string& dataset, int w, int h, Level level,
              double settle_ms, int rounds) {
    Row row;
    row.dataset = dataset;
    row.width = w;
    row.height = h;
    row.level = level;
    // Interactive frames from the moving phase; full and lossless frames from either phase
    // (the moving phase ends in one of each).
    std::vector<double> m2p, m2p_adj, render, readback, encode, server, wait, net, decode, bytes,
        ratio, stages;
    // A lossless frame re-encodes the full frame's pixels (its header has no render or
    // readback): its stages are the full frame's render and readback plus its own encode.
    std::map<std::uint64_t, double> full_render;  // state seq -> render + readback
    for (const auto& f : s.frames) {
        if (f.header.level == Level::full)
            full_render[f.header.state_seq] = f.header.render_ms + f.header.readback_ms;
    }
    for (const auto& f : s.frames) {
        if (f.header.level != level || std::isnan(f.m2p_ms))
            continue;
        if (level == Level::interactive && f.phase != Phase::moving)
            continue;
        const auto& hd = f.header;
        double st = hd.render_ms + hd.readback_ms + hd.encode_ms;
        if (level == Level::lossless) {
            const auto it = full_render.find(hd.state_seq);
            if (it == full_render.end())
                continue;
            st += it->second;
        }
        // The full and lossless frames wait for the settle on purpose: compare without it.
        const double adj = f.m2p_ms - (level == Level::interactive ? 0.0 : settle_ms);
        m2p.push_back(f.m2p_ms);
        m2p_adj.push_back(adj);
        render.push_back(hd.render_ms);
        readback.push_back(hd.readback_ms);
        encode.push_back(hd.encode_ms);
        server.push_back(hd.server_ms);
        wait.push_back(hd.server_ms - st);
        net.push_back(f.m2p_ms - hd.server_ms);
        decode.push_back(f.decode_ms);
        bytes.push_back(static_cast<double>(f.bytes));
        stages.push_back(st);
        ratio.push_back(adj / st);
    }
    row.frames = static_cast<int>(m2p.size());
    if (level == Level::interactive && s.moving_s > 0)
        row.fps = row.frames / s.moving_s;
    row.p50 = quantile(m2p, 0.5);
    row.p95 = quantile(m2p, 0.95);
    row.p99 = quantile(m2p, 0.99);
    row.p50_minus_settle = quantile(m2p_adj, 0.5);
    row.render = mean(render);
    row.readback = mean(readback);
    row.encode = mean(encode);
    row.server = mean(server);
    row.wait = mean(wait);
    row.net_decode = mean(net);
    row.decode = mean(decode);
    row.bytes = mean(bytes);
    row.ratio_median = median(ratio);
    row.ratio_of_medians = median(m2p_adj) / median(stages);
    if (level != Level::lossless)
        row.enc = compare_encoders(s.samples, level, rounds);
    return row;
}

std::string level_name(Level l) {
    return std::string(tc::protocol::to_string(l));
}

std::string table(const std::vector<Row>& rows) {
    std::string t;
    t += fmt::format(
        "{:<12} {:>9} {:<11} {:>5} {:>6} | {:>7} {:>7} {:>7} {:>8} | {:>7} {:>8} "
        "{:>7} {:>7} {:>7} | {:>8} {:>6} {:>7} | {:>6} {:>6}\n",
        "dataset", "size", "level", "n", "fps", "m2p p50", "p95", "p99", "-settle", "render",
        "readback", "encode", "server", "wait", "net+dec", "decode", "KB", "r(med)", "med/med");
    for (const auto& r : rows) {
        t += fmt::format(
            "{:<12} {:>9} {:<11} {:>5} {:>6} | {:>7} {:>7} {:>7} {:>8} | {:>7} {:>8} "
            "{:>7} {:>7} {:>7} | {:>8} {:>6} {:>7} | {:>6} {:>6}\n",
            r.dataset, fmt::format("{}x{}", r.width, r.height), level_name(r.level), r.frames,
            fmt_num(r.fps), fmt_num(r.p50), fmt_num(r.p95), fmt_num(r.p99),
            r.level == Level::interactive ? "-" : fmt_num(r.p50_minus_settle), fmt_num(r.render, 2),
            fmt_num(r.readback, 2), fmt_num(r.encode, 2), fmt_num(r.server), fmt_num(r.wait),
            fmt_num(r.net_decode, 2), fmt_num(r.decode, 2), fmt_num(r.bytes / 1024.0),
            fmt_num(r.ratio_median, 2), fmt_num(r.ratio_of_medians, 2));
    }
    t += "\nencode_image against a bare tjCompress2 on the received JPEG frames' pixels "
         "(interleaved, medians; aim <= 1.15):\n";
    t += fmt::format("{:<12} {:>9} {:<11} {:>7} {:>16} {:>14} {:>6} {:>18}\n", "dataset", "size",
                     "level", "frames", "encode_image ms", "tjCompress2 ms", "ratio",
                     "header encode ms");
    for (const auto& r : rows) {
        if (r.level == Level::lossless)
            continue;
        t += fmt::format("{:<12} {:>9} {:<11} {:>7} {:>16} {:>14} {:>6} {:>18}\n", r.dataset,
                         fmt::format("{}x{}", r.width, r.height), level_name(r.level),
                         r.enc.samples, fmt_num(r.enc.encode_image_ms, 3), fmt_num(r.enc.tj_ms, 3),
                         fmt_num(r.enc.ratio(), 3), fmt_num(r.enc.header_encode_ms, 3));
    }
    return t;
}

std::string csv(const std::vector<Row>& rows) {
    std::string c =
        "dataset,width,height,level,frames,fps,m2p_p50_ms,m2p_p95_ms,m2p_p99_ms,"
        "m2p_minus_settle_p50_ms,render_ms,readback_ms,encode_ms,server_ms,wait_ms,"
        "net_decode_ms,decode_ms,bytes_per_frame,e2e_over_stages_median,e2e_over_stages_of_"
        "medians,enc_frames,encode_image_ms,tjcompress2_ms,encode_ratio,header_encode_ms\n";
    const auto n = [](double v) {
        return std::isnan(v) ? std::string() : fmt::format("{:.4f}", v);
    };
    for (const auto& r : rows) {
        c += fmt::format(
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}\n",
            r.dataset, r.width, r.height, level_name(r.level), r.frames, n(r.fps), n(r.p50),
            n(r.p95), n(r.p99), r.level == Level::interactive ? "" : n(r.p50_minus_settle),
            n(r.render), n(r.readback), n(r.encode), n(r.server), n(r.wait), n(r.net_decode),
            n(r.decode), n(r.bytes), n(r.ratio_median), n(r.ratio_of_medians), r.enc.samples,
            n(r.enc.encode_image_ms), n(r.enc.tj_ms), n(r.enc.ratio()), n(r.enc.header_encode_ms));
    }
    return c;
}

std::optional<tc::DatasetEntry> real_scan(const Options& o) {
    const fs::path d = o.data / "philips_dwi";
    if (!fs::exists(d / "dwi.nii.gz") || !fs::exists(d / "dwi.bval") ||
        !fs::exists(d / "dwi.bvec")) {
        std::printf(
            "# philips_dwi: skipped, the shared test data is absent (%s has no dwi.nii.gz, "
            "dwi.bval and dwi.bvec; see --data)\n",
            d.string().c_str());
        return std::nullopt;
    }
    tc::DatasetEntry e;
    e.id = "philips_dwi";
    e.title = "Philips DWI 112x112x32x17 (WLS fit on load)";
    e.kind = tc::DatasetEntry::Kind::files;
    e.tensors.dwi = (d / "dwi.nii.gz").string();
    e.tensors.bval = (d / "dwi.bval").string();
    e.tensors.bvec = (d / "dwi.bvec").string();
    e.data_root = fs::canonical(d).string();
    return e;
}

int usage(int rc) {
    std::printf(
        "Usage: latency_bench [--smoke] [--out DIR] [--data DIR] [--moving-s S] [--still N] "
        "[--trace]\n"
        "  --smoke       ~3 s: phantom at 512x512, a short orbit, two still updates\n"
        "  --out DIR     write DIR/latency.txt and DIR/latency.csv\n"
        "  --data DIR    the shared data folder holding philips_dwi/ (run too when present)\n"
        "  --moving-s S  length of the moving phase (default 10)\n"
        "  --still N     updates of the still phase, 800 ms apart (default 8)\n"
        "  --trace       a line per frame on stderr\n");
    return rc;
}

}  // namespace

int main(int argc, char** argv) {
    Options o;
    for (int i = 1; i < argc; ++i) {
        const std::string a = argv[i];
        const bool has_value = i + 1 < argc;
        if (a == "--smoke") {
            o.smoke = true;
        } else if (a == "--out" && has_value) {
            o.out = argv[++i];
        } else if (a == "--data" && has_value) {
            o.data = argv[++i];
        } else if (a == "--moving-s" && has_value) {
            o.moving_s = std::stod(argv[++i]);
        } else if (a == "--still" && has_value) {
            o.still_updates = std::stoi(argv[++i]);
        } else if (a == "--trace") {
            o.trace = true;
        } else if (a == "--help" || a == "-h") {
            return usage(0);
        } else {
            std::fprintf(stderr, "latency_bench: unknown argument %s\n", a.c_str());
            return usage(2);
        }
    }
    if (o.smoke) {
        o.moving_s = 1.0;
        o.still_updates = 2;
        o.still_gap_s = 0.5;
    }

    std::vector<tc::DatasetEntry> extra;
    std::vector<std::string> datasets{"phantom"};
    if (!o.smoke) {
        if (auto e = real_scan(o)) {
            extra.push_back(*e);
            datasets.push_back(e->id);
        }
    }
    tc::DatasetStore store(std::move(extra));
    const auto egl = tc::gl::EglPlatform::options_from_environment();
    const tc::gl::GpuOptions gpu;
    auto service =
        tc::RenderService::start([egl, gpu] { return tc::gl::make_gl_backend(egl, gpu); }, store);
    if (!service) {
        std::fprintf(stderr, "latency_bench: cannot render: %s\n", service.error().c_str());
        return 3;
    }
    std::promise<std::expected<tc::RenderService::LoadResult, tc::protocol::ProtocolError>> warm;
    (*service)->load("phantom", {}, [&warm](auto r) { warm.set_value(std::move(r)); });
    const auto phantom = warm.get_future().get();
    if (!phantom) {
        std::fprintf(stderr, "latency_bench: %s\n", phantom.error().message.c_str());
        return 5;
    }

    const tc::ServerConfig cfg;  // open: no tokens; the default ladder (settle 150 ms)
    const double settle_ms = static_cast<double>(cfg.settle.count());
    asio::io_context server_io;
    auto work = asio::make_work_guard(server_io);
    auto server = std::make_unique<tc::WsServer>(server_io, cfg);
    const auto port = server->listen("127.0.0.1", 0);
    if (!port) {
        std::fprintf(stderr, "latency_bench: %s\n", port.error().c_str());
        return 4;
    }
    server->start(**service, store);
    std::vector<std::thread> io_threads;
    for (int i = 0; i < 2; ++i)
        io_threads.emplace_back([&server_io] { server_io.run(); });

    const auto& info = (*service)->info();
    std::string header = fmt::format(
        "# latency_bench: protocol v1 over loopback, in-process server, one client\n"
        "# GL_RENDERER: {} ({}; {}; readback {})\n"
        "# moving: {} s of updates at {} Hz, orbit {} rad/s about default_camera.up; still: {} "
        "updates >= {} ms apart (each until its lossless frame); every frame acked after decoding; "
        "settle {} ms; {} cores\n"
        "# m2p = frame decoded - its update sent (ms); -settle: m2p p50 minus the settle (full, "
        "lossless); stages = render + readback + encode (header);\n"
        "# lossless stages add the full frame's render + readback (it re-encodes those pixels); "
        "KB = the whole message\n"
        "# wait = server - stages; net+dec = m2p - server; r(med) = median of per-frame "
        "(m2p[-settle]) / stages; med/med = ratio of the medians (aim <= 1.2)\n",
        info.renderer, info.gl_version, info.platform, info.readback, o.moving_s, o.update_hz,
        o.orbit_rad_s, o.still_updates, o.still_gap_s * 1000, settle_ms,
        std::thread::hardware_concurrency());
    std::printf("%s", header.c_str());
    std::fflush(stdout);

    std::vector<std::pair<int, int>> sizes{{512, 512}};
    if (!o.smoke)
        sizes.emplace_back(1024, 768);
    std::vector<Row> rows;
    int rc = 0;
    for (const auto& ds : datasets) {
        for (const auto& [w, h] : sizes) {
            std::fprintf(stderr, "latency_bench: %s %dx%d...\n", ds.c_str(), w, h);
            SessionResult s;
            try {
                s = run_session(*port, ds, w, h, o);
            } catch (const std::exception& e) {
                std::fprintf(stderr, "latency_bench: %s %dx%d failed: %s\n", ds.c_str(), w, h,
                             e.what());
                rc = 1;
                continue;
            }
            if (s.errors > 0)
                rc = 1;
            std::printf("# %s %dx%d: %d updates sent, %zu frames received, %d errors\n", ds.c_str(),
                        w, h, s.updates_sent, s.frames.size(), s.errors);
            for (Level l : {Level::interactive, Level::full, Level::lossless})
                rows.push_back(summarise(s, ds, w, h, l, settle_ms, o.smoke ? 1 : 5));
        }
    }

    const std::string t = table(rows);
    std::printf("\n%s", t.c_str());
    if (o.out) {
        fs::create_directories(*o.out);
        std::ofstream(*o.out / "latency.txt") << header << "\n" << t;
        std::ofstream(*o.out / "latency.csv") << csv(rows);
    }

    server->stop();
    work.reset();
    server_io.stop();
    for (auto& th : io_threads)
        th.join();
    server.reset();
    (*service)->stop();
    store.stop();

    // The smoke run checks only that it works and frames arrive.
    const bool frames_arrived = std::any_of(rows.begin(), rows.end(), [](const Row& r) {
        return r.level == Level::interactive && r.frames > 0;
    });
    if (!frames_arrived) {
        std::fprintf(stderr, "latency_bench: no interactive frames arrived\n");
        rc = 1;
    }
    return rc;
}
