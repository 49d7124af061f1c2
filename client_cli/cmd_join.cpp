// tensorcast join / watch: a participant of a review session (PROTOCOL.md, "Review sessions").
// It joins by id, receives the session's shared frames (each acknowledged), shows them in a
// window where a display exists or saves them (numbered), and tells what happens in the
// session: one line per participant, floor change, pointer, annotation and bookmark when
// standard output is not a terminal, a status line when it is. `join` also takes keys: with
// --request-floor, once the floor is granted, drive's keys drive the shared scene; with
// --detach, drive's camera keys move its own view. `watch` only watches.

#include <fmt/format.h>
#include <unistd.h>

#include <chrono>
#include <cmath>
#include <filesystem>
#include <iostream>

#include "cli_common.hpp"
#include "codec/encoder.hpp"
#include "commands.hpp"
#include "drive_control.hpp"
#include "frame_output.hpp"
#include "frame_window.hpp"
#include "keyboard_input.hpp"
#include "session_events.hpp"
#include "stats.hpp"
#include "stream_view.hpp"
#include "terminal.hpp"

namespace tc::cli {

namespace po = boost::program_options;
namespace fs = std::filesystem;
using nlohmann::json;
using Clock = std::chrono::steady_clock;

namespace {

struct JoinOptions {
    bool watch = false;  // no input at all
    std::string session;
    std::string tier = "full";
    bool lossless = false;
    bool detach = false;
    bool request_floor = false;
    std::string bookmark;
    std::uint64_t frames = 0;  // 0: no limit
    double duration_s = 0.0;   // 0: no limit
    std::string out_dir;
    std::string pattern = "frame_%05d.png";
    bool no_window = false;
    double max_rate = 60.0;
    DriveSteps steps;
};

class Joiner final : public DriveControl {
  public:
    Joiner(Connection& c, const JoinOptions& o, const protocol::SessionDescription& session,
           bool log_lines)
        : view_(c, 0, o.max_rate, log_lines), opt_(o), session_(session), detached_(o.detach) {
        if (session_.camera())
            scene_.emplace(*session_.camera(), opt_.steps);
    }

    // ---- DriveControl ----
    const protocol::Camera& camera() const override {
        static const protocol::Camera none;
        return scene_ ? scene_->camera() : none;
    }
    void apply_camera(const protocol::Camera& camera) override {
        if (!may_change(true))
            return;
        view_.change(scene_->set_camera(camera));
    }
    void apply(Action a) override {
        switch (a) {
            case Action::quit:
                quit_ = true;
                return;
            case Action::help:
                std::cerr << "\n" << key_help();
                return;
            case Action::toggle_lossless:
                lossless_ = !lossless_;
                view_.queue(protocol::View{.lossless = lossless_});
                log(fmt::format("action toggle_lossless: lossless {}", lossless_ ? "on" : "off"),
                    true);
                return;
            case Action::save_bookmark:
                save_bookmark(
                    fmt::format("{} {}", view_.connection().welcome().user, ++bookmarks_));
                return;
            case Action::grant_floor:
                if (auto to = session_.oldest_requester(); to && session_.driving()) {
                    view_.queue(protocol::FloorRequest{.action = protocol::FloorAction::grant,
                                                       .participant = *to});
                    log(fmt::format("action grant_floor: to {}", session_.who(*to)), true);
                } else {
                    log("action grant_floor: you do not hold the floor, or nobody asked for it",
                        true);
                }
                return;
            case Action::take_floor:
                view_.queue(protocol::FloorRequest{.action = protocol::FloorAction::take});
                log("action take_floor (presenters only)", true);
                return;
            default:
                break;
        }
        if (is_camera_action(a)) {
            if (!may_change(true))
                return;
            view_.change(scene_->set_camera(scene_->moved(a)));
        } else if (may_change(false)) {
            auto patch = scene_->apply(a);
            if (!patch.is_null())
                view_.change(patch);
        } else {
            return;
        }
        if (view_.log_lines() && scene_) {
            const auto& e = scene_->camera().eye;
            log(fmt::format("action {}: {}; eye [{:.1f}, {:.1f}, {:.1f}]", to_string(a),
                            describe(a), e.x, e.y, e.z));
        }
    }
    /// Scripted keys wait for the floor (with --request-floor, until it is first granted), then
    /// for each key's frame.
    bool caught_up() const override {
        if (opt_.request_floor && !had_floor_)
            return false;
        return view_.caught_up();
    }

    // ---- the loop's side ----
    bool quit_requested() const { return quit_; }
    std::uint64_t frames() const { return view_.frames(); }
    SessionState& session() { return session_; }

    void save_bookmark(const std::string& name) {
        view_.queue(protocol::BookmarkSave{++ctl_seq_, name});
        log(fmt::format("action save_bookmark: \"{}\"", name), true);
    }
    void queue(protocol::ClientMessage message) { view_.queue(std::move(message)); }

    /// A session message: told, and the shared camera followed (when not detached and not
    /// driving: then the camera is this participant's).
    Next session_message(const protocol::ServerMessage& m) {
        const std::string line = session_.apply(m);
        if (!line.empty())
            log(line, true);
        if (session_.camera_changed) {
            session_.camera_changed = false;
            if (!scene_ && session_.camera())
                scene_.emplace(*session_.camera(), opt_.steps);
            else if (scene_ && !detached_ && !session_.driving() && session_.camera())
                (void)scene_->set_camera(*session_.camera());
        }
        if (session_.driving()) {
            refused_ = false;
            had_floor_ = true;
        }
        return session_.left ? Next::end : Next::go_on;
    }

    std::expected<void, Failure> flush(Clock::time_point now) {
        // Above every seq the session has shown: frames of others' updates never count as ours.
        return view_.flush(now, session_.state_seq());
    }

    /// Pauses the drain once --frames frames have come (the loop then ends).
    std::expected<Next, Failure> frame(const client::Message& m, FrameWindow* window) {
        const auto now = Clock::now();
        auto f = decode(m);
        if (!f)
            return std::unexpected(f.error());
        const auto& h = f->header;
        // Every stream frame is acked, shared or the detached view's own.
        auto shown = view_.frame(*f, now, window, opt_.out_dir, opt_.pattern, true);
        if (!shown)
            return std::unexpected(shown.error());
        if (h.shared) {
            ++shared_;
            tiers_[static_cast<int>(h.tier) % 3]++;
        }
        server_ms_.push_back(h.server_ms);
        log(fmt::format(
            "frame {}: {} {}x{}, {}, state seq {}, latency {}, fps {:.1f}, server "
            "{:.1f} ms{}",
            h.frame_number, describe_quality(h), h.width, h.height,
            h.shared ? fmt::format("shared tier {}", protocol::to_string(h.tier))
                     : std::string("own view"),
            h.state_seq, shown->latency ? fmt::format("{:.1f} ms", *shown->latency) : "-",
            view_.fps(now), h.server_ms, shown->saved));
        if (window)
            window->set_title(fmt::format("tensorcast {} {} - {}", opt_.watch ? "watch" : "join",
                                          session_.id(), status(now)));
        return opt_.frames > 0 && view_.frames() >= opt_.frames ? Next::pause : Next::go_on;
    }

    std::string status(Clock::time_point now) {
        std::string s = fmt::format("frames {} | fps {:4.1f}", view_.frames(), view_.fps(now));
        if (const auto& last = view_.last()) {
            s += fmt::format(" | {} {}x{} | tier {}", describe_quality(*last), last->width,
                             last->height, protocol::to_string(last->tier));
        }
        if (view_.last_latency())
            s += fmt::format(" | latency {:.0f} ms", *view_.last_latency());
        s += fmt::format(" | {} present | floor {}", session_.present(),
                         session_.driving()  ? "yours"
                         : session_.holder() ? session_.who(*session_.holder())
                                             : "free");
        if (detached_)
            s += " | detached";
        return s;
    }
    void log(const std::string& line, bool always = false) const { view_.log(line, always); }
    void summary(std::ostream& os, const std::string& cmd) {
        os << fmt::format(
            "tensorcast {}: {} frames (interactive {}, full {}, lossless {}; shared {}: tier "
            "full {}, low {}, small {})",
            cmd, view_.frames(), view_.level_count(0), view_.level_count(1), view_.level_count(2),
            shared_, tiers_[0], tiers_[1], tiers_[2]);
        if (!server_ms_.empty())
            os << fmt::format("; server time p50 {:.1f} ms", summarize(server_ms_).p50);
        os << "\n";
        if (view_.updates() > 0) {
            const Summary lat = summarize(view_.tracker().latencies());
            os << fmt::format(
                "tensorcast {}: {} updates; latency p50 {:.1f} ms, p95 {:.1f} ms, p99 {:.1f} ms\n",
                cmd, view_.updates(), lat.p50, lat.p95, lat.p99);
        }
        if (!opt_.out_dir.empty())
            os << fmt::format("tensorcast {}: saved {} frame(s) in {}\n", cmd, view_.saved(),
                              opt_.out_dir);
        os << "tensorcast " << cmd << ": " << session_.describe() << "\n";
    }

  private:
    /// Whether this participant may change its view (camera) or the shared scene now; one note
    /// when not.
    bool may_change(bool camera_only) {
        std::string why;
        if (!scene_)
            why = "the session's scene has no camera yet";
        else if (detached_ && !camera_only)
            why = "detached: only the camera is yours (the scene is the driver's)";
        else if (!detached_ && !session_.driving())
            why = opt_.request_floor && !had_floor_
                      ? "waiting for the floor"
                      : "not holding the floor (join with --request-floor to ask for it)";
        if (why.empty())
            return true;
        if (!refused_) {
            refused_ = true;
            log("keys: " + why, true);
        }
        return false;
    }

    StreamView view_;  // updates, frames, acks, latency, saving, the log
    JoinOptions opt_;
    SessionState session_;
    bool detached_;
    bool lossless_ = false;
    std::optional<DriveScene> scene_;
    std::uint64_t ctl_seq_ = 1000;
    bool quit_ = false;
    bool refused_ = false;
    bool had_floor_ = false;
    int bookmarks_ = 0;
    std::uint64_t shared_ = 0;
    std::uint64_t tiers_[3] = {0, 0, 0};
    std::vector<double> server_ms_;
};

/// What a refused session_join means, and what to do.
Failure join_failure(const protocol::ProtocolError& error, const std::string& id,
                     const std::string& server, const protocol::Welcome& w) {
    Failure f = server_failure(error);
    const auto code = error.code;
    if (code == protocol::ErrorCode::unknown_session)
        f.message += fmt::format(
            "\n  No review session \"{}\" on {}. Check the id (the presenter's 'tensorcast drive "
            "--share' prints it as 'session ID'); a session closes when everyone has left.",
            id, server);
    else if (code == protocol::ErrorCode::forbidden)
        f.message += fmt::format("\n  Your token ({}, {}) does not allow it; ask for another.",
                                 w.user, w.role);
    else if (code == protocol::ErrorCode::limit_reached)
        f.message += "\n  The session (or the server) is full; try again later.";
    else if (code == protocol::ErrorCode::in_session)
        f.message += "\n  This connection is in a session already.";
    return f;
}

int join_or_watch(int argc, char** argv, bool watch) {
    const std::string cmd = watch ? "watch" : "join";
    ConnectOptions conn;
    JoinOptions opt;
    opt.watch = watch;
    po::options_description opts(cmd + " options");
    opts.add_options()("help,h", "show this help")("session", po::value(&opt.session),
                                                   "the review session's id (required)")(
        "tier", po::value(&opt.tier)->default_value(opt.tier),
        "the frames' tier: full (as rendered), low (the same pixels, JPEG q50 4:2:0, for slow "
        "links) or small (half the width and height)")(
        "lossless", po::bool_switch(&opt.lossless),
        "also a lossless PNG once the scene is still (needs a fast link)")(
        "frames", po::value(&opt.frames), "stop after this many frames")(
        "duration", po::value(&opt.duration_s), "stop after this many seconds");
    add_frame_save_options(opts, opt.out_dir, opt.pattern, opt.no_window, "every frame");
    if (!watch) {
        opts.add_options()("request-floor", po::bool_switch(&opt.request_floor),
                           "ask for the floor; once it is granted the keys drive the shared "
                           "scene, as in tensorcast drive")(
            "detach", po::bool_switch(&opt.detach),
            "an own camera on the shared scene: drive's camera keys move this view only")(
            "bookmark", po::value(&opt.bookmark),
            "save a bookmark of the session's view under this name once joined")(
            "max-rate", po::value(&opt.max_rate)->default_value(opt.max_rate),
            "at most this many updates a second");
        add_step_options(opts, opt.steps);
    }
    add_connect_options(opts, conn);
    po::variables_map vm;
    CommandHelp help;
    help.before = fmt::format("Usage: tensorcast {} --session ID [options]\n\n", cmd);
    if (watch) {
        help.before +=
            "Watches a review session: the presenter's frames (each acknowledged), in\n"
            "a window where a display exists, else saved, numbered, into --out. Reads\n"
            "no keys; Ctrl-C (or --frames, --duration) ends it.\n";
    } else {
        help.before +=
            "Joins a review session (any token may join) and follows the presenter's\n"
            "frames (each acknowledged), in a window where a display exists, else\n"
            "saved, numbered, into --out. With --request-floor, once the floor is\n"
            "granted, the keys drive the shared scene as in 'tensorcast drive'; with\n"
            "--detach, drive's camera keys move this participant's own view. q quits.\n"
            "Keys piped into standard input are used one at a time, each once the\n"
            "frame of the one before has come (with --request-floor, once the floor\n"
            "is granted); the end of the input does not end the session:\n"
            "  printf 'ddq' | tensorcast join --session ID --request-floor\n";
    }
    help.before +=
        "When standard output is not a terminal, one line goes there per frame and\n"
        "per event: participants joining and leaving, floor changes, pointers and\n"
        "annotations (as text), bookmarks; on a terminal a status line tells frames,\n"
        "fps, level, tier, the floor and (for your own updates) the latency. The\n"
        "summary at the end counts frames by level and tier.\n\n";
    if (!watch)
        help.before += key_help() + "\n";
    help.after = std::string(cmd) +
                 " exits 0 when told to quit, after --frames or --duration, or when the\n"
                 "server shuts down; 1 when --duration ends before --frames frames came;\n"
                 "4 for an unknown session id or a role that may not join.\n";
    if (auto done = parse_command_line(cmd, argc, argv, opts, vm, help))
        return *done;
    if (opt.session.empty())
        return usage_error(cmd, "give the session's id: --session ID (drive --share prints it)");
    if (opt.session.size() > 64)
        return usage_error(cmd, "--session: a session id is 1 to 64 bytes");
    const auto tier = protocol::tier_from_string(opt.tier);
    if (!tier)
        return usage_error(cmd, "--tier must be full, low or small");
    if (opt.detach && opt.request_floor)
        return usage_error(cmd,
                           "--detach and --request-floor exclude each other (a detached "
                           "participant cannot hold the floor)");
    if (vm.count("frames") && opt.frames == 0)
        return usage_error(cmd, "--frames must be at least 1");
    if (vm.count("duration") && !(opt.duration_s > 0.0))
        return usage_error(cmd, "--duration must be positive");
    if (!(opt.max_rate > 0.0 && opt.max_rate <= 240.0))
        return usage_error(cmd, "--max-rate must be in (0, 240]");
    if (opt.bookmark.size() > 200)
        return usage_error(cmd, "--bookmark: a name is at most 200 bytes");
    if (auto p = numbered_path(opt.pattern, 1); !p)
        return usage_error(cmd, "--pattern " + p.error());
    else if (auto fmt_ok = format_for_path(*p); !fmt_ok)
        return usage_error(cmd, "--pattern " + fmt_ok.error());

    auto c = Connection::open(conn, cmd);
    if (!c)
        return report(cmd, c.error());
    Connection& cn = **c;
    if (auto ok = cn.send(protocol::to_json(protocol::SessionJoin{1, opt.session, *tier})); !ok)
        return report(cmd, ok.error());
    protocol::SessionDescription session;
    for (;;) {
        auto m = cn.next_message("the session");  // frames come after the session message
        if (!m)
            return report(cmd, m.error());
        if (const auto* e = std::get_if<protocol::ProtocolError>(&*m))
            return report(cmd, join_failure(*e, opt.session, conn.server, cn.welcome()));
        if (auto* s = std::get_if<protocol::SessionDescription>(&*m)) {
            session = std::move(*s);
            break;
        }
    }
    handle_quit_signals();

    const bool tty_in = !watch && ::isatty(STDIN_FILENO) != 0;
    const bool tty_out = ::isatty(STDOUT_FILENO) != 0;
    int width = 512, height = 512;
    if (session.scene.is_object()) {
        const json& vp = session.scene.value("viewport", json::object());
        width = vp.value("width", width);
        height = vp.value("height", height);
    }
    auto output = open_frame_output(cmd, fmt::format("tensorcast {} {}", cmd, opt.session), width,
                                    height, opt.no_window, opt.out_dir, opt.pattern, "");
    if (!output)
        return report(cmd, output.error());
    std::unique_ptr<FrameWindow> window = std::move(*output);
    Joiner joiner(cn, opt, session, !tty_out);
    joiner.log(fmt::format("joined {}{}", joiner.session().describe(),
                           session.rejoined ? " (rejoined: your place was kept)" : ""),
               true);
    // The options' requests go out on the first turn of the loop.
    if (opt.detach)
        joiner.queue(protocol::View{.seq = 2, .follow = false});
    if (opt.lossless)
        joiner.queue(protocol::View{.seq = 3, .lossless = true});
    if (opt.request_floor)
        joiner.queue(protocol::FloorRequest{.seq = 4, .action = protocol::FloorAction::request});
    if (!opt.bookmark.empty())
        joiner.save_bookmark(opt.bookmark);

    std::unique_ptr<RawTerminal> raw;
    if (tty_in) {
        auto r = RawTerminal::enter(STDIN_FILENO);
        if (r)
            raw = std::move(*r);
        std::cerr << key_help() << "\n";
    }
    KeyboardInput keyboard(STDIN_FILENO, !tty_in);

    const auto start = Clock::now();
    StreamLoop loop;
    loop.before = [&](Clock::time_point now) -> std::optional<int> {
        if (!watch)
            keyboard.poll(joiner);
        if (window) {
            const WindowEvents ev = apply_window_events(*window, joiner, opt.steps.zoom, watch);
            if (ev.closed)
                return kExitOk;
        }
        if (joiner.quit_requested())
            return kExitOk;
        if (opt.frames > 0 && joiner.frames() >= opt.frames)
            return kExitOk;
        if (opt.duration_s > 0.0 && now - start >= std::chrono::duration<double>(opt.duration_s)) {
            if (opt.frames > 0 && joiner.frames() < opt.frames) {
                std::cerr << fmt::format(
                    "tensorcast {}: only {} of {} frame(s) came within --duration {}\n", cmd,
                    joiner.frames(), opt.frames, opt.duration_s);
                return kExitFailed;
            }
            return kExitOk;
        }
        return std::nullopt;
    };
    bind_stream_side(loop, joiner, window.get());
    loop.tell = [&](const std::string& line) { joiner.log(line, true); };
    const int rc = run_stream_loop(cn.ws(), cmd, tty_out, loop);
    raw.reset();
    window.reset();
    if (!joiner.session().left)
        (void)cn.send(protocol::SessionLeave{});
    cn.ws().close();
    joiner.summary(std::cerr, cmd);
    return rc;
}

}  // namespace

int join_main(int argc, char** argv) {
    return join_or_watch(argc, argv, false);
}

int watch_main(int argc, char** argv) {
    return join_or_watch(argc, argv, true);
}

}  // namespace tc::cli
