// tensorcast drive: interactive driving of the view. Keys (a raw terminal, or piped in), a
// window's keys and mouse, and any InputDevice move the camera and toggle the scene's filters,
// lens, MRI and presets; the stream brings frames back (acknowledged), shown in a window where
// a display exists, saved (numbered) otherwise; a status line tells fps, latency, level and
// whether the frame is lossy.

#include <fmt/format.h>
#include <unistd.h>

#include <chrono>
#include <deque>
#include <filesystem>
#include <iostream>
#include <variant>
#include <vector>

#include "cli_common.hpp"
#include "codec/encoder.hpp"
#include "commands.hpp"
#include "drive_control.hpp"
#include "frame_output.hpp"
#include "frame_window.hpp"
#include "keyboard_input.hpp"
#include "scene_flags.hpp"
#include "session_events.hpp"
#include "spacemouse.hpp"
#include "spacemouse_usb.hpp"
#include "stats.hpp"
#include "stream_view.hpp"
#include "terminal.hpp"

namespace tc::cli {

namespace po = boost::program_options;
namespace fs = std::filesystem;
using nlohmann::json;
using Clock = std::chrono::steady_clock;

namespace {

constexpr std::string_view kCmd = "drive";

struct DriveOptions {
    std::string out_dir;
    std::string pattern = "frame_%05d.png";
    std::string save = "all";
    bool no_window = false;
    bool lossless = false;
    double max_rate = 60.0;
    DriveSteps steps;
    // Review sessions.
    bool share = false;
    std::string session_name;
    // The SpaceMouse.
    bool spacemouse = false;
    std::vector<std::string> spacemouse_buttons;
};

bool same_camera(const protocol::Camera& a, const protocol::Camera& b) {
    return a.eye == b.eye && a.target == b.target && a.up == b.up && a.fov_deg == b.fov_deg;
}

class Driver final : public DriveControl {
  public:
    Driver(Connection& c, DriveScene scene, const DriveOptions& o, std::uint64_t first_seq,
           bool log_lines)
        : view_(c, first_seq, o.max_rate, log_lines), scene_(std::move(scene)), opt_(o) {}

    // ---- DriveControl ----
    const protocol::Camera& camera() const override { return scene_.camera(); }
    void apply_camera(const protocol::Camera& camera) override {
        if (!may_drive())
            return;
        view_.change(scene_.set_camera(camera));
    }
    void apply(Action a) override {
        if (session_action(a))
            return;
        if (a != Action::quit && a != Action::help && a != Action::toggle_lossless && !may_drive())
            return;
        switch (a) {
            case Action::quit:
                quit_ = true;
                break;
            case Action::help:
                std::cerr << "\n" << key_help();
                break;
            case Action::toggle_lossless:
                scene_.set_lossless(!scene_.lossless());
                stream_changed_ = true;
                break;
            default: {
                if (is_camera_action(a)) {
                    apply_camera(scene_.moved(a));
                    break;
                }
                auto patch = scene_.apply(a);
                if (!patch.is_null())
                    view_.change(patch);
            }
        }
        if (view_.log_lines()) {
            const auto& e = scene_.camera().eye;
            log(fmt::format("action {}: {}; eye [{:.1f}, {:.1f}, {:.1f}] | {}", to_string(a),
                            describe(a), e.x, e.y, e.z, scene_.describe()));
        }
    }
    bool caught_up() const override { return view_.caught_up(); }

    // ---- review sessions (--share) ----
    /// The session is created: from now on the frames are its shared frames. The first update
    /// is part of the session's scene, whose frames show state seq 0 until the next one.
    void start_session(const protocol::SessionDescription& session) {
        session_.emplace(session);
        view_.reset_latency();
        if (scene_.lossless())
            stream_changed_ = true;  // as view {lossless}
    }
    const std::optional<SessionState>& session() const { return session_; }
    /// A session message: told (one line), and the camera followed while others drive.
    Next session_message(const protocol::ServerMessage& m) {
        if (!session_)
            return Next::go_on;
        const std::string line = session_->apply(m);
        if (!line.empty())
            log(line, true);
        if (session_->camera_changed) {
            session_->camera_changed = false;
            if (!session_->driving() && session_->camera())
                (void)scene_.set_camera(*session_->camera());
        }
        if (session_->driving())
            refused_ = false;
        return Next::go_on;
    }
    /// A SpaceMouse button asked for a snapshot: a lossless render of the view, saved.
    void request_snapshot() {
        snapshot_seq_ = ++ctl_seq_;
        view_.queue(protocol::Render{.seq = snapshot_seq_, .level = protocol::Level::lossless});
    }

    // ---- the loop's side ----
    bool quit_requested() const { return quit_; }
    /// An update sent by the caller (the first one).
    void sent(std::uint64_t seq, Clock::time_point t) { view_.sent(seq, t); }
    void set_viewport(int w, int h) {
        view_.change({{"viewport",
                       {{"width", std::clamp(w, 1, 4096)}, {"height", std::clamp(h, 1, 4096)}}}});
    }
    /// The last frame shows the newest state at its final quality.
    bool settled() const {
        const auto& last = view_.last();
        if (!caught_up() || !last)
            return false;
        const auto want = scene_.lossless() ? protocol::Level::lossless : protocol::Level::full;
        return last->level == want && last->state_seq >= view_.tracker().last_sent();
    }
    /// Sends what changed (at most one update per 1/max_rate s).
    std::expected<void, Failure> flush(Clock::time_point now) {
        if (stream_changed_) {
            stream_changed_ = false;
            // In a session the stream is the session's: lossless is a view setting.
            if (session_)
                view_.queue(protocol::View{.lossless = scene_.lossless()});
            else
                view_.queue(protocol::Stream{.enabled = true, .lossless = scene_.lossless()});
        }
        // Above every seq the session has shown, so that frames of another driver's updates
        // (before the floor came back) never count as showing ours.
        return view_.flush(now, session_ ? session_->state_seq() : 0);
    }
    /// One frame: acknowledge, measure, show or save, status.
    std::expected<Next, Failure> frame(const client::Message& m, FrameWindow* window) {
        const auto now = Clock::now();
        auto f = decode(m);
        if (!f)
            return std::unexpected(f.error());
        const auto& h = f->header;
        if (!h.streamed && snapshot_seq_ != 0 && h.request_seq == snapshot_seq_) {
            snapshot_seq_ = 0;
            const std::string dir = opt_.out_dir.empty() ? "." : opt_.out_dir;
            const std::string path =
                (fs::path(dir) / fmt::format("snapshot_{:03d}.png", ++snapshots_)).string();
            if (auto ok = save_frame(f->payload, h.encoding, path); !ok)
                return std::unexpected(Failure{kExitOutput, ok.error()});
            log(fmt::format("snapshot: {} ({}x{}, {})", path, h.width, h.height,
                            describe_quality(h)),
                true);
            return Next::go_on;
        }
        const bool settled_frame = h.level != protocol::Level::interactive;
        auto shown = view_.frame(*f, now, window, opt_.out_dir, opt_.pattern,
                                 opt_.save == "all" || settled_frame);
        if (!shown)
            return std::unexpected(shown.error());
        if (view_.log_lines()) {
            log(
                fmt::format("frame {}: {} {}x{}, state seq {}, latency {}, fps {:.1f}, server "
                            "{:.1f} ms{}",
                            h.frame_number, describe_quality(h), h.width, h.height, h.state_seq,
                            shown->latency ? fmt::format("{:.1f} ms", *shown->latency) : "-",
                            view_.fps(now), h.server_ms,
                            (h.shared ? fmt::format(", shared tier {}", protocol::to_string(h.tier))
                                      : std::string()) +
                                shown->saved));
        }
        if (window)
            window->set_title("tensorcast drive - " + status(now, true));
        return Next::go_on;
    }
    /// The status line: fps, latency, level, lossy or lossless, and the scene's toggles.
    std::string status(Clock::time_point now, bool brief = false) {
        std::string s =
            fmt::format("fps {:4.1f} | latency {}", view_.fps(now),
                        view_.last_latency() ? fmt::format("{:4.0f} ms", *view_.last_latency())
                                             : std::string("   - ms"));
        if (const auto& last = view_.last())
            s += fmt::format(" | {} | {}x{}", describe_quality(*last), last->width, last->height);
        if (!brief)
            s += " | " + scene_.describe();
        if (session_ && !brief)
            s += fmt::format(" | session {}, {} present, {}", session_->id(), session_->present(),
                             session_->driving() ? "driving" : "floor elsewhere (t takes it)");
        return s;
    }
    /// One line on standard output when it is not a terminal; `always`: on a terminal too
    /// (on standard error, over the status line).
    void log(const std::string& line, bool always = false) const { view_.log(line, always); }

    void summary(std::ostream& os) {
        const Summary lat = summarize(view_.tracker().latencies());
        os << fmt::format(
            "tensorcast drive: {} frames (interactive {}, full {}, lossless {}), {} updates; "
            "latency p50 {:.1f} ms, p95 {:.1f} ms, p99 {:.1f} ms\n",
            view_.frames(), view_.level_count(0), view_.level_count(1), view_.level_count(2),
            view_.updates(), lat.p50, lat.p95, lat.p99);
        if (!opt_.out_dir.empty())
            os << fmt::format("tensorcast drive: saved {} frame(s) in {}\n", view_.saved(),
                              opt_.out_dir);
        if (session_)
            os << "tensorcast drive: " << session_->describe() << "\n";
    }

  private:
    /// Whether changes of the scene may be sent: always outside a session; in one, while this
    /// participant holds the floor (else one note says so).
    bool may_drive() {
        if (!session_ || session_->driving())
            return true;
        if (!refused_) {
            refused_ = true;
            log("not holding the floor: the view is not changed (t takes the floor back)", true);
        }
        return false;
    }
    /// The review-session keys (b, g, t); true when `a` is one of them.
    bool session_action(Action a) {
        if (a != Action::save_bookmark && a != Action::grant_floor && a != Action::take_floor)
            return false;
        if (!session_) {
            log(fmt::format("{}: only in a review session (drive --share)", to_string(a)), true);
            return true;
        }
        if (a == Action::save_bookmark) {
            const std::string base = session_->name().empty() ? "bookmark" : session_->name();
            const std::string name = fmt::format("{} {}", base, ++bookmarks_);
            view_.queue(protocol::BookmarkSave{++ctl_seq_, name});
            log(fmt::format("action save_bookmark: \"{}\"", name), true);
        } else if (a == Action::grant_floor) {
            auto to = session_->oldest_requester();
            if (!to) {
                log("action grant_floor: nobody has asked for the floor", true);
                return true;
            }
            view_.queue(protocol::FloorRequest{++ctl_seq_, protocol::FloorAction::grant, *to});
            log(fmt::format("action grant_floor: to {}", session_->who(*to)), true);
        } else {
            if (session_->driving()) {
                log("action take_floor: you hold the floor already", true);
                return true;
            }
            view_.queue(protocol::FloorRequest{++ctl_seq_, protocol::FloorAction::take, {}});
            log("action take_floor", true);
        }
        return true;
    }

    StreamView view_;  // updates, frames, acks, latency, saving, the log
    DriveScene scene_;
    DriveOptions opt_;
    bool stream_changed_ = false;
    bool quit_ = false;
    std::optional<SessionState> session_;
    std::uint64_t ctl_seq_ = 1000;  // seqs of control messages (bookmarks, floor, snapshots)
    std::uint64_t snapshot_seq_ = 0;
    int bookmarks_ = 0, snapshots_ = 0;
    bool refused_ = false;
};

namespace sm = client::spacemouse;

/// The drive action of a SpaceMouse button (snapshot is the caller's).
std::optional<Action> drive_action(sm::Action a) {
    switch (a) {
        case sm::Action::next_preset:
            return Action::next_preset;
        case sm::Action::previous_preset:
            return Action::previous_preset;
        case sm::Action::reset_view:
            return Action::reset_view;
        case sm::Action::toggle_lens:
            return Action::toggle_lens;
        case sm::Action::none:
        case sm::Action::snapshot:
            break;
    }
    return std::nullopt;
}

/// A 3Dconnexion SpaceMouse (libusb): its motion moves the camera, its buttons do drive's
/// actions. Polled without blocking (each read waits at most about a millisecond).
class SpaceMouseInput final : public InputDevice {
  public:
    SpaceMouseInput(sm::SpaceMouse mouse, Driver& driver)
        : mouse_(std::move(mouse)),
          driver_(driver),
          known_(mouse_.camera()),
          opened_as_(mouse_.description()),
          clear_(::isatty(STDERR_FILENO) ? "\r\x1b[K" : "") {}
    std::string_view name() const override { return "SpaceMouse"; }
    void poll(DriveControl& control) override {
        // Keys, the window or a presenter moved the camera: motion goes on from there.
        if (!same_camera(control.camera(), known_)) {
            mouse_.set_camera(control.camera());
            known_ = control.camera();
        }
        for (int i = 0; i < 16; ++i) {
            const sm::Event ev = mouse_.poll(std::chrono::milliseconds(0));
            if (std::holds_alternative<sm::events::Nothing>(ev))
                break;
            if (const auto* p = std::get_if<sm::events::CameraPatch>(&ev)) {
                control.apply_camera(p->camera);
                known_ = p->camera;  // the device's own camera: no resync (it keeps its motion)
            } else if (const auto* b = std::get_if<sm::events::Button>(&ev)) {
                if (b->action == sm::Action::snapshot)
                    driver_.request_snapshot();
                else if (auto a = drive_action(b->action))
                    control.apply(*a);
            } else if (const auto* lost = std::get_if<sm::events::DeviceLost>(&ev)) {
                // Not when it was never there (drive said so when it opened).
                if (arrived_ || lost->reason != opened_as_)
                    std::cerr << clear_ << "tensorcast drive: SpaceMouse lost (" << lost->reason
                              << "); plug it in again, drive goes on\n";
            } else if (const auto* arrived = std::get_if<sm::events::DeviceArrived>(&ev)) {
                arrived_ = true;
                std::cerr << clear_ << "tensorcast drive: SpaceMouse: " << arrived->description
                          << "\n";
            }
            if (!same_camera(control.camera(), known_)) {
                mouse_.set_camera(control.camera());
                known_ = control.camera();
            }
        }
    }

  private:
    sm::SpaceMouse mouse_;
    Driver& driver_;
    protocol::Camera known_;
    std::string opened_as_;
    const char* clear_;
    bool arrived_ = false;
};

}  // namespace

int drive_main(int argc, char** argv) {
    ConnectOptions conn;
    SceneFlags scene_flags;
    DriveOptions opt;
    po::options_description opts("drive options");
    opts.add_options()("help,h", "show this help");
    add_frame_save_options(opts, opt.out_dir, opt.pattern, opt.no_window, "frames");
    opts.add_options()("save", po::value(&opt.save)->default_value(opt.save),
                       "which frames to save: all, or settled (full and lossless only)")(
        "lossless", po::bool_switch(&opt.lossless),
        "ask for a lossless PNG after each settled frame (key z toggles it)")(
        "max-rate", po::value(&opt.max_rate)->default_value(opt.max_rate),
        "at most this many updates a second (camera moves in between are merged)");
    add_step_options(opts, opt.steps);
    opts.add_options()(
        "share", po::bool_switch(&opt.share),
        "after loading, create a review session (needs a presenter or admin token), print its "
        "id as a line 'session ID' on standard output, and drive it: the frames are the "
        "session's shared frames")("session-name", po::value(&opt.session_name),
                                   "--share: the session's name (also names bookmarks)")(
        "spacemouse", po::bool_switch(&opt.spacemouse),
        "also drive with a 3Dconnexion SpaceMouse (USB): its cap moves the camera, its buttons "
        "change the preset (left) and reset the view (right); without the device or the "
        "permission drive says why and goes on with the keys")(
        "spacemouse-button", po::value(&opt.spacemouse_buttons)->composing(),
        "bind a SpaceMouse button: BUTTON=ACTION, BUTTON from 0 (left), ACTION one of "
        "next_preset, previous_preset, reset_view, toggle_lens, snapshot (a lossless PNG "
        "snapshot_NNN.png into --out), none; repeatable");
    add_scene_options(opts, scene_flags);
    add_connect_options(opts, conn);
    po::variables_map vm;
    if (auto done = parse_command_line(
            kCmd, argc, argv, opts, vm,
            {std::string(
                 "Usage: tensorcast drive [options]\n\n"
                 "Drives the view from the keyboard. Frames come over the stream (each one\n"
                 "acknowledged) and are shown in a window where a display exists (SDL2), else\n"
                 "saved, numbered, into --out. A status line tells fps, the latency of the\n"
                 "last update (from the frames' echoed state seq), the quality level and\n"
                 "whether the frame is lossy or lossless.\n"
                 "On a terminal the keys act at once (raw mode, restored on exit). When\n"
                 "standard input is not a terminal it is read as keys, one at a time, each\n"
                 "once the frame of the one before has come; after the last key (or q) drive\n"
                 "waits for the settled frame and quits (with a window open, only q quits):\n"
                 "  printf 'aaww+q' | tensorcast drive --out frames\n"
                 "Then one line per frame and per key goes to standard output.\n\n"
                 "With --share drive presents: it creates a review session of its view and\n"
                 "prints 'session ID'; others follow with 'tensorcast join --session ID' (or\n"
                 "watch). Keys b (bookmark), g (grant the floor to the oldest request) and t\n"
                 "(take it back) work then; participants, floor changes, pointers,\n"
                 "annotations and bookmarks are told one line each. While someone else holds\n"
                 "the floor drive follows their camera and changes nothing.\n\n") +
                 key_help() + "\n",
             "drive exits 0 when told to quit (q, Escape in the window, closing it,\n"
             "Ctrl-C).\n"}))
        return *done;
    if (opt.save != "all" && opt.save != "settled")
        return usage_error(kCmd, "--save must be all or settled");
    if (!(opt.max_rate > 0.0 && opt.max_rate <= 240.0))
        return usage_error(kCmd, "--max-rate must be in (0, 240]");
    if (!opt.session_name.empty() && !opt.share)
        return usage_error(kCmd, "--session-name needs --share");
    if (opt.session_name.size() > 200)
        return usage_error(kCmd, "--session-name: at most 200 bytes");
    sm::SpaceMouseSettings sm_settings;
    for (const auto& b : opt.spacemouse_buttons) {
        if (auto ok = sm::parse_button_binding(b, sm_settings.buttons); !ok)
            return usage_error(kCmd, "--spacemouse-button " + ok.error());
    }
    if (!opt.spacemouse_buttons.empty() && !opt.spacemouse)
        return usage_error(kCmd, "--spacemouse-button needs --spacemouse");
    if (auto p = numbered_path(opt.pattern, 1); !p)
        return usage_error(kCmd, "--pattern " + p.error());
    else if (auto fmt_ok = format_for_path(*p); !fmt_ok)
        return usage_error(kCmd, "--pattern " + fmt_ok.error());
    auto scene = scene_patch(scene_flags, vm);
    if (!scene)
        return usage_error(kCmd, scene.error());
    const int width = scene->scene.viewport.width, height = scene->scene.viewport.height;

    auto loaded = connect_and_load(kCmd, conn, scene_flags.dataset);
    if (!loaded)
        return loaded.error();
    Connection& cn = *loaded->connection;
    handle_quit_signals();  // from here on Ctrl-C ends the loop, which restores the terminal

    // The window, or where frames go instead.
    auto output =
        open_frame_output(kCmd, fmt::format("tensorcast drive - {}", scene_flags.dataset), width,
                          height, opt.no_window, opt.out_dir, opt.pattern, opt.save);
    if (!output)
        return report(kCmd, output.error());
    std::unique_ptr<FrameWindow> window = std::move(*output);

    // The starting view: the flags' camera, else the dataset's default view (fitted to the
    // viewport), which the server also shows while no camera has been sent.
    protocol::Camera home =
        fit_aspect(loaded->loaded.default_camera, static_cast<double>(width) / height);
    if (scene->scene.camera)
        home = *scene->scene.camera;
    DriveScene ds(home, opt.steps);
    if (!scene_flags.preset.empty())
        ds.set_preset(scene_flags.preset);
    ds.set_lossless(opt.lossless);

    const bool tty_in = ::isatty(STDIN_FILENO) != 0;
    const bool tty_out = ::isatty(STDOUT_FILENO) != 0;
    std::unique_ptr<RawTerminal> raw;
    if (tty_in) {
        auto r = RawTerminal::enter(STDIN_FILENO);
        if (!r)
            std::cerr << "tensorcast drive: the terminal stays as it is: " << r.error() << "\n";
        else
            raw = std::move(*r);
    }
    Driver driver(cn, ds, opt, 2, !tty_out);
    driver.sent(2, Clock::now());
    json first = scene->patch;
    if (opt.share && !first.contains("camera"))  // joiners see (and may orbit) the same camera
        first["camera"] = protocol::camera_to_json(home);
    if (auto ok = cn.send(protocol::Update{2, first}); !ok)
        return report(kCmd, ok.error());
    if (opt.share) {
        // The session starts from this connection's view; its frames replace the stream.
        protocol::SessionCreate create{.seq = 3,
                                       .dataset = scene_flags.dataset,
                                       .name = opt.session_name,
                                       .from_bookmark = std::nullopt};
        if (auto ok = cn.send(create); !ok)
            return report(kCmd, ok.error());
        for (;;) {
            auto m = cn.next_message("the session");
            if (!m)
                return report(kCmd, m.error());
            if (const auto* e = std::get_if<protocol::ProtocolError>(&*m)) {
                Failure f = server_failure(*e);
                if (e->code == protocol::ErrorCode::forbidden)
                    f.message += fmt::format(
                        "\n  Creating a review session needs a presenter or admin token (you "
                        "are {}, {}); without --share drive works with any token.",
                        cn.welcome().user, cn.welcome().role);
                return report(kCmd, f);
            }
            if (const auto* session = std::get_if<protocol::SessionDescription>(&*m)) {
                driver.start_session(*session);
                break;
            }
        }
        const std::string id = driver.session()->id();
        std::cout << "session " << id << "\n" << std::flush;
        std::cerr << fmt::format(
            "tensorcast drive: review session {} created; others follow with\n"
            "  tensorcast join --session {} --server {}\n",
            id, id, conn.server);
    } else if (auto ok = cn.send(protocol::Stream{.enabled = true, .lossless = opt.lossless});
               !ok) {
        return report(kCmd, ok.error());
    }
    if (tty_in)
        std::cerr << key_help() << "\n";

    KeyboardInput keyboard(STDIN_FILENO, !tty_in);
    // Further input devices are polled like the keyboard; each moves the camera through
    // DriveControl::apply_camera.
    std::vector<InputDevice*> devices{&keyboard};
    std::unique_ptr<SpaceMouseInput> spacemouse;
    if (opt.spacemouse) {
        sm::UsbOptions usb;
        usb.require_device = false;  // plugged in later is fine
        auto mouse = sm::open_spacemouse(usb, sm_settings, driver.camera());
        if (!mouse) {
            std::cerr << "tensorcast drive: no SpaceMouse: " << mouse.error()
                      << "\ntensorcast drive: going on with the keys\n";
        } else {
            std::cerr << "tensorcast drive: SpaceMouse: " << mouse->description() << "\n";
            spacemouse = std::make_unique<SpaceMouseInput>(std::move(*mouse), driver);
            devices.push_back(spacemouse.get());
        }
    }

    std::optional<Clock::time_point> quit_since;
    StreamLoop loop;
    loop.before = [&](Clock::time_point now) -> std::optional<int> {
        for (auto* d : devices)
            d->poll(driver);
        if (window) {
            const WindowEvents ev = apply_window_events(*window, driver, opt.steps.zoom, false);
            if (ev.resized)
                driver.set_viewport(ev.resized->first, ev.resized->second);
            if (ev.closed)
                return kExitOk;
        }
        // Scripted keys end with the settled frame of the last one.
        const bool scripted_done = keyboard.scripted() && (keyboard.ended() && !window);
        if (driver.quit_requested() || scripted_done) {
            if (!keyboard.scripted())
                return kExitOk;
            if (!quit_since)
                quit_since = now;
            if (driver.settled())
                return kExitOk;
            if (now - *quit_since > cn.timeout()) {
                std::cerr << "tensorcast drive: quitting without the settled frame (none came "
                             "within --timeout)\n";
                return kExitProtocol;
            }
        }
        return std::nullopt;
    };
    bind_stream_side(loop, driver, window.get());
    loop.tell = [](const std::string& line) {
        std::cerr << "\ntensorcast drive: " << line << "\n";
    };
    const int rc = run_stream_loop(cn.ws(), kCmd, tty_out, loop);
    raw.reset();  // the terminal back as it was
    window.reset();
    if (driver.session())
        (void)cn.send(protocol::SessionLeave{});
    else
        (void)cn.send(protocol::Stream{.enabled = false});
    cn.ws().close();
    driver.summary(std::cerr);
    return rc;
}

}  // namespace tc::cli
