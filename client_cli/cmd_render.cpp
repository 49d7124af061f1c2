// tensorcast render: one frame of a scene given by flags or a scene file, saved to a file.

#include <fmt/format.h>

#include <iostream>

#include "cli_common.hpp"
#include "commands.hpp"
#include "frame_output.hpp"
#include "scene_flags.hpp"

namespace tc::cli {

namespace po = boost::program_options;
using nlohmann::json;

int render_main(int argc, char** argv) {
    constexpr std::string_view kCmd = "render";
    ConnectOptions conn;
    SceneFlags scene_flags;
    std::string out, encoding, level;
    int quality = 95;
    po::options_description opts("render options");
    opts.add_options()("help,h", "show this help")(
        "out,o", po::value(&out)->required(),
        "output file: .png, .jpg, .tif or .exr (the extension picks the format; a frame in that "
        "encoding is written as sent, others decoded and written; .tif and .exr through "
        "OpenImageIO, loaded then)")(
        "encoding", po::value(&encoding),
        "png or jpeg: the frame's encoding (default: the --level's, else jpeg for a .jpg file "
        "and png for the others)")("quality", po::value(&quality)->default_value(quality),
                                   "JPEG quality 1..100")(
        "level", po::value(&level),
        "a step of the quality ladder: interactive, full or lossless (default: the scene's own "
        "quality)");
    add_scene_options(opts, scene_flags);
    add_connect_options(opts, conn);
    po::variables_map vm;
    if (auto done = parse_command_line(
            kCmd, argc, argv, opts, vm,
            {std::string(
                 "Usage: tensorcast render --out FILE [options]\n\n"
                 "Connects to a tensorcast server, loads a dataset, renders one frame and\n"
                 "saves it. Without --eye the server's default view frames the dataset.\n"
                 "The options build a scene patch; --scene FILE is merged over it, so the\n"
                 "file wins where both set a field.\n\n"
                 "Example:\n"
                 "  tensorcast render --server ws://127.0.0.1:8700 --size 512x512 --out a.png\n\n"),
             ""}))
        return *done;
    auto format = format_for_path(out);
    if (!format)
        return usage_error(kCmd, "--out " + format.error());
    protocol::Encoding enc =
        *format == FileFormat::jpeg ? protocol::Encoding::jpeg : protocol::Encoding::png;
    if (!encoding.empty()) {
        auto e = protocol::encoding_from_string(encoding);
        if (!e)
            return usage_error(kCmd, "--encoding must be png or jpeg");
        enc = *e;
    }
    std::optional<protocol::Level> lvl;
    if (!level.empty()) {
        lvl = protocol::level_from_string(level);
        if (!lvl)
            return usage_error(kCmd, "--level must be interactive, full or lossless");
    }
    if (quality < 1 || quality > 100)
        return usage_error(kCmd, "--quality must be in 1..100");
    auto scene = scene_patch(scene_flags, vm);
    if (!scene)
        return usage_error(kCmd, scene.error());

    auto loaded = connect_and_load(kCmd, conn, scene_flags.dataset);
    if (!loaded)
        return loaded.error();
    Connection& cn = *loaded->connection;
    protocol::Render render;
    render.seq = 3;
    render.level = lvl;
    // With --level and no --encoding the level picks the encoding (lossless: PNG, else JPEG).
    if (!lvl || !encoding.empty())
        render.encoding = enc;
    render.quality = quality;
    if (auto ok = cn.send(protocol::Update{2, scene->patch}); !ok)
        return report(kCmd, ok.error());
    if (auto ok = cn.send(render); !ok)
        return report(kCmd, ok.error());
    // An update error arrives before the frame (messages are answered in order).
    for (;;) {
        auto msg = cn.ws().read(cn.timeout());
        if (!msg)
            return report(kCmd, {kExitProtocol, msg.error()});
        if (!msg->binary) {
            auto message = decode_control(*msg);
            if (!message)
                return report(kCmd, message.error());
            if (const auto* e = std::get_if<protocol::ProtocolError>(&*message))
                return report(kCmd, server_failure(*e));
            continue;  // not for us
        }
        auto frame = decode(*msg);
        if (!frame)
            return report(kCmd, frame.error());
        const auto& h = frame->header;
        if (auto ok = save_frame(frame->payload, h.encoding, out); !ok)
            return report(kCmd, {kExitOutput, ok.error()});
        std::cout << fmt::format(
            "{}: {}x{} {} frame {} (state seq {}), {}, render {:.1f} ms, readback {:.1f} ms, "
            "encode {:.1f} ms, server {:.1f} ms, {} bytes; renderer: {}\n",
            out, h.width, h.height, protocol::to_string(h.encoding), h.frame_number, h.state_seq,
            describe_quality(h), h.render_ms, h.readback_ms, h.encode_ms, h.server_ms,
            h.payload_size, cn.welcome().renderer);
        cn.ws().close();
        return kExitOk;
    }
}

}  // namespace tc::cli
