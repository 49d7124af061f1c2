// tensorcast: the thin client.

#include <fmt/format.h>
#include <unistd.h>
#include <cerrno>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <optional>
#include <sstream>
#include <string>
#include <vector>

#include <boost/program_options.hpp>

#include "core/encoder.hpp"
#include "tensorcast/protocol/frame.hpp"
#include "tensorcast/protocol/messages.hpp"
#include "tensorcast/protocol/scene.hpp"
#include "ws_client.hpp"

namespace po = boost::program_options;
using nlohmann::json;

namespace {

constexpr int kExitOk = 0;
constexpr int kExitUsage = 2;
constexpr int kExitConnect = 3;
constexpr int kExitServerError = 4;
constexpr int kExitOutput = 5;
constexpr int kExitProtocol = 6;

std::optional<std::array<float, 3>> parse_vec3(const std::string& s) {
    std::array<float, 3> v{};
    std::stringstream in(s);
    char comma = 0;
    if (!(in >> v[0] >> comma) || comma != ',' || !(in >> v[1] >> comma) || comma != ',' ||
        !(in >> v[2])) {
        return std::nullopt;
    }
    in >> std::ws;
    if (!in.eof())
        return std::nullopt;
    return v;
}

struct Failure {
    int code;
    std::string message;
};

std::string describe_error(const json& j) {
    auto e = tc::protocol::error_from_json(j);
    if (!e)
        return j.dump();
    std::string s = fmt::format("{}: {}", tc::protocol::to_string(e->code), e->message);
    if (!e->field.empty())
        s += fmt::format(" (field {})", e->field);
    return s;
}

int render_command(int argc, char** argv) {
    std::string server = "ws://127.0.0.1:8700";
    std::string dataset = "phantom";
    std::string size = "512x512";
    std::string out;
    std::string encoding;
    std::string eye, target, up;
    std::string preset, scene_file;
    float fov = 35.0f;
    int quality = 95;
    double timeout_s = 30.0;
    std::string token_file;
    po::options_description opts("render options");
    opts.add_options()("help,h", "show this help")(
        "server", po::value(&server)->default_value(server), "server URL, ws://HOST:PORT[/v1]")(
        "dataset", po::value(&dataset)->default_value(dataset), "dataset id (see the welcome)")(
        "size", po::value(&size)->default_value(size), "image size WxH, each 1..4096")(
        "out,o", po::value(&out)->required(),
        "output file; .png and .jpg are written as sent, other extensions OpenImageIO writes")(
        "encoding", po::value(&encoding), "png or jpeg (default: from the --out extension)")(
        "quality", po::value(&quality)->default_value(quality), "JPEG quality 1..100")(
        "eye", po::value(&eye), "camera position X,Y,Z in world mm (RAS)")(
        "target", po::value(&target), "point looked at X,Y,Z (with --eye)")(
        "up", po::value(&up), "up vector X,Y,Z (with --eye; default 0,0,1)")(
        "fov", po::value(&fov)->default_value(fov), "vertical field of view, degrees")(
        "fa-low", po::value<float>(),
        "DTI opacity ramp (dti.transfer.opacity [[low, 0], [high, opacity]]): opacity 0 at "
        "and below this measure value (default 0.25)")(
        "fa-high", po::value<float>(),
        "DTI opacity ramp: full opacity at and above this value (default 0.7)")(
        "fa-opacity", po::value<float>(),
        "DTI opacity ramp: opacity per tensor voxel length at and above --fa-high (default "
        "0.5)")("preset", po::value(&preset),
                "quality preset: interactive, balanced (the server's default), refined or "
                "reference")(
        "samples-per-voxel", po::value<float>(),
        "ray samples per tensor voxel, 0.25..16 (quality.samples_per_voxel; overrides the "
        "preset's)")("scene", po::value(&scene_file),
                     "a JSON file with a merge patch (RFC 7396) of the scene document, applied "
                     "over what the other options set (see protocol/PROTOCOL.md)")(
        "timeout", po::value(&timeout_s)->default_value(timeout_s), "seconds per network step")(
        "token-file", po::value(&token_file),
        "file holding the token for a server with tokens (else $TENSORCAST_TOKEN)");
    po::variables_map vm;
    try {
        po::store(po::command_line_parser(argc, argv).options(opts).run(), vm);
        if (vm.count("help")) {
            std::cout
                << "Usage: tensorcast render --out FILE [options]\n\n"
                   "Connects to a tensorcast server, loads a dataset, renders one frame and\n"
                   "saves it. Without --eye the server's default view frames the dataset.\n"
                   "The options build a scene patch; --scene FILE is merged over it, so the\n"
                   "file wins where both set a field.\n\n"
                << opts
                << "\nExit codes: 0 saved, 2 bad command line, 3 cannot connect, 4 the server\n"
                   "answered with an error, 5 cannot write the output, 6 unexpected reply.\n";
            return kExitOk;
        }
        po::notify(vm);
    } catch (const po::error& e) {
        std::cerr << "tensorcast render: " << e.what() << "\n(see tensorcast render --help)\n";
        return kExitUsage;
    }
    auto usage = [](std::string msg) {
        std::cerr << "tensorcast render: " << msg << "\n";
        return kExitUsage;
    };
    int width = 0, height = 0;
    {
        char x = 0;
        std::stringstream in(size);
        if (!(in >> width >> x >> height) || x != 'x' || width < 1 || height < 1 || width > 4096 ||
            height > 4096) {
            return usage(
                fmt::format("--size \"{}\": expected WxH with each side in 1..4096", size));
        }
    }
    std::string ext = std::filesystem::path(out).extension().string();
    for (auto& c : ext)
        c = static_cast<char>(std::tolower(static_cast<unsigned char>(c)));
    tc::protocol::Encoding enc = ext == ".jpg" || ext == ".jpeg" ? tc::protocol::Encoding::jpeg
                                                                 : tc::protocol::Encoding::png;
    if (!encoding.empty()) {
        auto e = tc::protocol::encoding_from_string(encoding);
        if (!e)
            return usage("--encoding must be png or jpeg");
        enc = *e;
    }
    if (quality < 1 || quality > 100)
        return usage("--quality must be in 1..100");
    json scene{{"viewport", {{"width", width}, {"height", height}}}};
    if (!eye.empty() || !target.empty() || !up.empty()) {
        auto e = parse_vec3(eye), t = parse_vec3(target.empty() ? "0,0,0" : target),
             u = parse_vec3(up.empty() ? "0,0,1" : up);
        if (!e)
            return usage("--eye must be X,Y,Z (and is required with --target/--up)");
        if (!t)
            return usage("--target must be X,Y,Z");
        if (!u)
            return usage("--up must be X,Y,Z");
        scene["camera"] = {{"eye", *e}, {"target", *t}, {"up", *u}, {"fov_deg", fov}};
    }
    if (vm.count("fa-low") || vm.count("fa-high") || vm.count("fa-opacity")) {
        const auto& ramp = tc::protocol::DtiLayer{}.transfer.opacity.points;
        const float low = vm.count("fa-low") ? vm["fa-low"].as<float>() : ramp.front().x;
        const float high = vm.count("fa-high") ? vm["fa-high"].as<float>() : ramp.back().x;
        const float opacity = vm.count("fa-opacity") ? vm["fa-opacity"].as<float>() : ramp.back().y;
        if (!(low < high)) {
            return usage(
                fmt::format("--fa-high ({}) must be greater than --fa-low ({})", high, low));
        }
        scene["dti"]["transfer"]["opacity"] = {{low, 0.0f}, {high, opacity}};
    }
    if (!preset.empty()) {
        if (!tc::protocol::parse_preset(preset)) {
            return usage(fmt::format(
                "--preset \"{}\": expected interactive, balanced, refined or reference", preset));
        }
        scene["quality"]["preset"] = preset;
    }
    if (vm.count("samples-per-voxel")) {
        scene["quality"]["samples_per_voxel"] = vm["samples-per-voxel"].as<float>();
    }
    if (!scene_file.empty()) {
        std::ifstream f(scene_file);
        if (!f) {
            return usage(
                fmt::format("--scene {}: cannot open it: {}", scene_file, std::strerror(errno)));
        }
        json patch;
        try {
            patch = json::parse(f);
        } catch (const json::exception& e) {
            return usage(fmt::format("--scene {}: not JSON: {}", scene_file, e.what()));
        }
        if (!patch.is_object()) {
            return usage(fmt::format(
                "--scene {}: must be a JSON object (a merge patch of the scene document)",
                scene_file));
        }
        scene.merge_patch(patch);
    }
    auto url = tc::client::parse_url(server);
    if (!url)
        return usage("--server " + url.error());
    const auto timeout = std::chrono::milliseconds(static_cast<long>(timeout_s * 1000.0));

    tc::client::WsClient ws;
    auto fail = [](Failure f) {
        std::cerr << "tensorcast render: " << f.message << "\n";
        return f.code;
    };
    if (auto ok = ws.connect(*url, timeout); !ok) {
        return fail({kExitConnect, ok.error() +
                                       "\n  Is the server running? Start it with "
                                       "'bash deploy/run.sh' or 'tensorcast-server serve'."});
    }
    // Reads the reply to a request; an error reply or anything unexpected ends the run.
    const bool tty = ::isatty(STDERR_FILENO) != 0;
    std::string last_stage;
    auto expect = [&](const char* type) -> std::expected<json, Failure> {
        auto j = ws.read_json(timeout);
        // Progress of a load: shown on stderr (every percent on a terminal, each stage in a
        // log), then the wait for the reply goes on.
        while (j && j->value("type", "") == "progress") {
            if (auto p = tc::protocol::progress_from_json(*j)) {
                const int pct = static_cast<int>(p->fraction * 100.0 + 0.5);
                if (tty) {
                    std::cerr << fmt::format("\rloading {}: {} {:3d}%", p->dataset, p->stage, pct)
                              << std::flush;
                } else if (p->stage != last_stage) {
                    std::cerr << fmt::format("loading {}: {}\n", p->dataset, p->stage);
                }
                last_stage = p->stage;
            }
            j = ws.read_json(timeout);
        }
        if (tty && !last_stage.empty()) {
            std::cerr << "\n";
            last_stage.clear();
        }
        if (!j)
            return std::unexpected(Failure{kExitProtocol, j.error()});
        const std::string t = j->value("type", "");
        if (t == "error") {
            return std::unexpected(
                Failure{kExitServerError, "the server answered: " + describe_error(*j)});
        }
        if (t != type) {
            return std::unexpected(
                Failure{kExitProtocol, fmt::format("expected \"{}\", got \"{}\"", type, t)});
        }
        return *j;
    };
    tc::protocol::Hello hello;
    hello.client = "tensorcast-cli/" TENSORCAST_VERSION;
    // The token comes from a file or the environment, never from the command line (which
    // other users of the machine can read).
    if (!token_file.empty()) {
        std::ifstream in(token_file);
        std::string token;
        if (!in || !std::getline(in, token) || token.empty()) {
            return fail({kExitUsage, fmt::format("cannot read a token from {}", token_file)});
        }
        hello.token = token;
    } else if (const char* t = std::getenv("TENSORCAST_TOKEN"); t && *t) {
        hello.token = std::string(t);
    }
    if (auto ok = ws.send_json(tc::protocol::to_json(hello), timeout); !ok) {
        return fail({kExitConnect, ok.error()});
    }
    auto welcome_json = expect("welcome");
    if (!welcome_json)
        return fail(welcome_json.error());
    auto welcome = tc::protocol::welcome_from_json(*welcome_json);
    if (!welcome)
        return fail({kExitProtocol, "bad welcome: " + welcome.error()});
    if (auto ok =
            ws.send_json(tc::protocol::to_json(tc::protocol::Load{dataset, 1, true}), timeout);
        !ok) {
        return fail({kExitConnect, ok.error()});
    }
    auto loaded_json = expect("loaded");
    if (!loaded_json)
        return fail(loaded_json.error());
    auto loaded = tc::protocol::loaded_from_json(*loaded_json);
    if (!loaded)
        return fail({kExitProtocol, "bad loaded reply: " + loaded.error()});
    for (const auto& w : loaded->warnings)
        std::cerr << "tensorcast render: warning: " << w << "\n";
    tc::protocol::Update update{2, scene};
    tc::protocol::Render render;
    render.seq = 3;
    render.encoding = enc;
    render.quality = quality;
    if (auto ok = ws.send_json(tc::protocol::to_json(update), timeout); !ok) {
        return fail({kExitConnect, ok.error()});
    }
    if (auto ok = ws.send_json(tc::protocol::to_json(render), timeout); !ok) {
        return fail({kExitConnect, ok.error()});
    }
    // An update error arrives before the frame (messages are answered in order).
    for (;;) {
        auto msg = ws.read(timeout);
        if (!msg)
            return fail({kExitProtocol, msg.error()});
        if (!msg->binary) {
            auto j = json::parse(msg->text(), nullptr, false);
            if (!j.is_discarded() && j.value("type", "") == "error") {
                return fail({kExitServerError, "the server answered: " + describe_error(j)});
            }
            continue;  // not for us
        }
        auto frame = tc::protocol::decode_frame(msg->data);
        if (!frame)
            return fail({kExitProtocol, "bad frame: " + frame.error()});
        const auto& h = frame->header;
        const bool direct =
            (ext == ".png" && h.encoding == tc::protocol::Encoding::png) ||
            ((ext == ".jpg" || ext == ".jpeg") && h.encoding == tc::protocol::Encoding::jpeg);
        if (direct) {
            std::ofstream f(out, std::ios::binary);
            f.write(reinterpret_cast<const char*>(frame->payload.data()),
                    static_cast<std::streamsize>(frame->payload.size()));
            f.close();
            if (!f)
                return fail({kExitOutput, fmt::format("cannot write {}", out)});
        } else {
            auto img = tc::decode_image(frame->payload);
            if (!img)
                return fail({kExitProtocol, img.error()});
            if (auto ok = tc::write_image_file(*img, out); !ok) {
                return fail({kExitOutput, ok.error()});
            }
        }
        std::cout << fmt::format(
            "{}: {}x{} {} frame {} (state seq {}), render {:.1f} ms, readback {:.1f} ms, "
            "encode {:.1f} ms, {} bytes; renderer: {}\n",
            out, h.width, h.height, tc::protocol::to_string(h.encoding), h.frame_number,
            h.state_seq, h.render_ms, h.readback_ms, h.encode_ms, h.payload_size,
            welcome->renderer);
        ws.close();
        return kExitOk;
    }
}

void usage_text(std::ostream& os) {
    os << "Usage: tensorcast COMMAND [options]\n\n"
          "Commands:\n"
          "  render   render one frame to a file (tensorcast render --help)\n\n"
          "  --help     this text\n"
          "  --version  print the version\n";
}

}  // namespace

int main(int argc, char** argv) {
    const std::string cmd = argc > 1 ? argv[1] : "";
    if (cmd == "render")
        return render_command(argc - 1, argv + 1);
    if (cmd == "--version") {
        std::cout << "tensorcast " TENSORCAST_VERSION "\n";
        return kExitOk;
    }
    if (cmd == "--help" || cmd == "-h" || cmd == "help") {
        usage_text(std::cout);
        return kExitOk;
    }
    std::cerr << (cmd.empty() ? std::string("tensorcast: a command is required\n")
                              : fmt::format("tensorcast: unknown command \"{}\"\n", cmd));
    usage_text(std::cerr);
    return kExitUsage;
}
