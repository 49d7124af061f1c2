#include "stream_view.hpp"

#include <fmt/format.h>

#include <cmath>
#include <filesystem>
#include <iostream>

#include "codec/encoder.hpp"
#include "drive_control.hpp"
#include "frame_window.hpp"
#include "terminal.hpp"

namespace tc::cli {

using nlohmann::json;

std::expected<void, Failure> StreamView::flush(Clock::time_point now, std::uint64_t above) {
    for (const auto& m : outbox_) {
        if (auto ok = conn_.send(m); !ok)
            return ok;
    }
    outbox_.clear();
    if (pending_.is_null())
        return {};
    const auto interval = std::chrono::duration<double>(1.0 / max_rate_);
    if (last_update_ && now - *last_update_ < interval)
        return {};
    seq_ = std::max(seq_, above) + 1;
    tracker_.sent(seq_, Clock::now());  // before the send: the server may read it at once
    if (auto ok = conn_.send(protocol::Update{seq_, pending_}); !ok)
        return ok;
    if (log_lines_) {
        std::string what;
        for (const auto& [k, v] : pending_.items())
            what += (what.empty() ? "" : ", ") + k;
        log(fmt::format("update seq {}: {}", seq_, what));
    }
    ++updates_;
    last_update_ = now;
    pending_ = nullptr;
    return {};
}

std::expected<StreamView::Shown, Failure> StreamView::frame(const protocol::DecodedFrame& f,
                                                            Clock::time_point now,
                                                            FrameWindow* window,
                                                            const std::string& out_dir,
                                                            const std::string& pattern, bool save) {
    const auto& h = f.header;
    if (h.streamed) {  // flow control: every stream frame
        if (auto ok = conn_.send(protocol::Ack{h.frame_number}); !ok)
            return std::unexpected(ok.error());
    }
    Shown shown;
    for (double ms : tracker_.frame(h.state_seq, now))
        shown.latency = last_latency_ = ms;
    rate_.tick(now);
    last_ = h;
    ++frames_;
    levels_[static_cast<int>(h.level) - 1]++;
    if (window) {
        if (auto img = decode_image(f.payload))
            window->show(*img);
    }
    if (!out_dir.empty() && save) {
        auto path = save_numbered_frame(out_dir, pattern, h.frame_number, f.payload, h.encoding);
        if (!path)
            return std::unexpected(path.error());
        ++saved_;
        shown.saved = ", saved " + *path;
    }
    return shown;
}

std::expected<std::unique_ptr<FrameWindow>, Failure> open_frame_output(
    std::string_view command, const std::string& title, int width, int height, bool no_window,
    std::string& out_dir, const std::string& pattern, std::string_view which) {
    std::unique_ptr<FrameWindow> window;
    if (!no_window) {
        auto w = FrameWindow::open(title, width, height);
        if (w) {
            window = std::move(*w);
            std::cerr << fmt::format("tensorcast {}: showing frames in a window ({}, {}x{})\n",
                                     command, window->driver(), width, height);
        } else {
            std::cerr << "tensorcast " << command << ": no window: " << w.error() << "\n";
        }
    }
    if (!window && out_dir.empty())
        out_dir = "tensorcast-frames";
    if (!out_dir.empty()) {
        std::error_code ec;
        std::filesystem::create_directories(out_dir, ec);
        if (ec)
            return std::unexpected(
                Failure{kExitOutput, fmt::format("cannot create {}: {}", out_dir, ec.message())});
        std::cerr << fmt::format("tensorcast {}: saving {}{}frames into {} as {}\n", command, which,
                                 which.empty() ? "" : " ",
                                 std::filesystem::absolute(out_dir).string(), pattern);
    }
    return window;
}

WindowEvents apply_window_events(FrameWindow& window, DriveControl& control, double zoom_step,
                                 bool view_only) {
    WindowEvents ev = window.poll();
    for (Action a : ev.actions) {
        if (!view_only || a == Action::quit)
            control.apply(a);
    }
    if (view_only)
        return ev;
    if (ev.orbit_dx != 0.0 || ev.orbit_dy != 0.0)
        control.apply_camera(orbit(control.camera(), ev.orbit_dx, ev.orbit_dy));
    if (ev.pan_dx != 0.0 || ev.pan_dy != 0.0)
        control.apply_camera(pan(control.camera(), ev.pan_dx, ev.pan_dy));
    if (ev.wheel != 0)
        control.apply_camera(zoom(control.camera(), std::pow(zoom_step, ev.wheel)));
    return ev;
}

std::expected<Next, DrainFailure> drain_messages(
    client::WsClient& ws, std::chrono::milliseconds wait,
    const std::function<std::expected<Next, Failure>(const client::Message&)>& on_frame,
    const std::function<Next(const protocol::ServerMessage&)>& on_message,
    const std::function<void(const std::string& why)>& on_unreadable) {
    for (;;) {
        auto m = ws.poll(wait);
        wait = std::chrono::milliseconds(0);
        if (!m)
            return std::unexpected(
                DrainFailure{{kExitProtocol, "the connection was lost: " + m.error()}, true});
        if (!*m)
            return Next::go_on;
        Next next = Next::go_on;
        if ((*m)->binary) {
            auto r = on_frame(**m);
            if (!r)
                return std::unexpected(DrainFailure{r.error(), false});
            next = *r;
        } else {
            auto decoded = decode_control(**m);
            if (!decoded) {
                on_unreadable(decoded.error().message + "; skipped");
                continue;
            }
            const auto* e = std::get_if<protocol::ProtocolError>(&*decoded);
            // The code says whether it is fatal; a newer server's code (read as internal) has
            // the "fatal" member to say so.
            if (e &&
                (e->fatal() || json::parse((*m)->data.begin(), (*m)->data.end(), nullptr, false)
                                   .value("fatal", false)))
                return std::unexpected(DrainFailure{server_failure(*e), false});
            next = on_message(*decoded);
        }
        if (next != Next::go_on)
            return next;
    }
}

int run_stream_loop(client::WsClient& ws, std::string_view command, bool tty_out,
                    const StreamLoop& loop) {
    using Clock = StreamLoop::Clock;
    int rc = kExitOk;
    auto last_status = Clock::now();
    bool shutting_down = false;
    const auto on_message = [&](const protocol::ServerMessage& m) {
        if (const auto* e = std::get_if<protocol::ProtocolError>(&m)) {
            loop.tell("the server answered: " + describe_error(*e));
            return Next::go_on;
        }
        if (std::holds_alternative<protocol::Shutdown>(m)) {
            loop.tell("the server is shutting down");
            shutting_down = true;
            return Next::go_on;
        }
        return loop.on_message ? loop.on_message(m) : Next::go_on;
    };
    while (g_quit_signal.load() == 0) {
        const auto now = Clock::now();
        if (auto stop = loop.before(now)) {
            rc = *stop;
            break;
        }
        if (auto ok = loop.flush(now); !ok) {
            rc = report(command, ok.error());
            break;
        }
        auto drained =
            drain_messages(ws, std::chrono::milliseconds(5), loop.on_frame, on_message, loop.tell);
        if (!drained) {
            // A connection the server closes while shutting down ends the loop normally.
            const DrainFailure& f = drained.error();
            rc = f.connection_lost && shutting_down ? kExitOk : report(command, f.failure);
            break;
        }
        if (*drained == Next::end)
            break;
        if (tty_out && now - last_status > std::chrono::milliseconds(200)) {
            last_status = now;
            std::cout << "\r\x1b[K" << loop.status(now) << std::flush;
        }
    }
    if (tty_out)
        std::cout << "\r\x1b[K" << loop.status(Clock::now()) << "\n";
    return rc;
}

void StreamView::log(const std::string& line, bool always) const {
    if (log_lines_)
        std::cout << line << "\n" << std::flush;
    else if (always)
        std::cerr << "\r\x1b[K" << line << "\n";
}

}  // namespace tc::cli
