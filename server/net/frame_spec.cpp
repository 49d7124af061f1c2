#include "net/frame_spec.hpp"

#include <fmt/format.h>

namespace tc {

RenderService::FrameSpec level_spec(const ServerConfig& config, protocol::Level level,
                                    bool accepts_jpeg) {
    RenderService::FrameSpec spec;
    spec.level = level;
    if (level == protocol::Level::interactive)
        spec.preset = config.interactive_preset;
    if (level == protocol::Level::lossless || !accepts_jpeg) {
        spec.encode.encoding = protocol::Encoding::png;
    } else {
        spec.encode.encoding = protocol::Encoding::jpeg;
        const bool moving = level == protocol::Level::interactive;
        spec.encode.jpeg_quality =
            moving ? config.interactive_jpeg_quality : config.full_jpeg_quality;
        spec.encode.subsampling =
            moving && config.interactive_subsampled ? Subsampling::s420 : Subsampling::s444;
    }
    return spec;
}

std::expected<RenderService::FrameSpec, protocol::ProtocolError> render_spec(
    const ServerConfig& config, const protocol::Render& r, Accepted accepted) {
    const protocol::Level level = r.level.value_or(
        r.encoding == protocol::Encoding::jpeg ? protocol::Level::full : protocol::Level::lossless);
    RenderService::FrameSpec spec = level_spec(config, level, accepted.jpeg);
    if (!r.level)
        spec.encode.jpeg_quality = 90;
    if (r.encoding && *r.encoding != spec.encode.encoding) {
        spec.encode.encoding = *r.encoding;
        spec.encode.subsampling = Subsampling::s444;
        if (*r.encoding == protocol::Encoding::jpeg && spec.level == protocol::Level::lossless)
            spec.level = protocol::Level::full;  // a JPEG is never labelled lossless
    }
    if (r.quality)
        spec.encode.jpeg_quality = *r.quality;
    const bool png = spec.encode.encoding == protocol::Encoding::png;
    if ((png && !accepted.png) || (!png && !accepted.jpeg)) {
        return std::unexpected(protocol::ProtocolError{
            protocol::ErrorCode::bad_field,
            fmt::format("this connection's hello.accept does not include {}",
                        protocol::to_string(spec.encode.encoding)),
            r.seq, r.encoding ? "encoding" : "level"});
    }
    spec.request_seq = r.seq.value_or(0);
    return spec;
}

}  // namespace tc
