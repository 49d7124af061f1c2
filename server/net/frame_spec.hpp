#pragma once
// How a frame is rendered and encoded, from what asks for it (PROTOCOL.md, "The quality
// ladder" and "render"): a step of the ladder at the server's settings, or a render message's
// level, encoding and quality, within what the connection's hello accepts. Pure: the session,
// the stream and review sessions all take their specs from here.

#include <expected>

#include "net/server.hpp"
#include "render/render_service.hpp"
#include "tensorcast/protocol/messages.hpp"

namespace tc {

/// The encodings a connection's hello accepts.
struct Accepted {
    bool png = true;
    bool jpeg = true;
};

/// A step of the ladder: interactive frames at the interactive preset and JPEG quality
/// (4:2:0 if so configured), full frames as JPEG 4:4:4 at the full quality, lossless frames as
/// PNG; PNG for every step when the connection takes no JPEG.
RenderService::FrameSpec level_spec(const ServerConfig& config, protocol::Level level,
                                    bool accepts_jpeg);

/// What a render message asks for: without a level, the scene's own quality as a PNG labelled
/// lossless (a JPEG at quality 90 labelled full when it asks for JPEG); an explicit encoding
/// overrides the level's (a JPEG is never labelled lossless), and `quality` the JPEG quality.
/// bad_field when the encoding is not one the connection accepts.
std::expected<RenderService::FrameSpec, protocol::ProtocolError> render_spec(
    const ServerConfig& config, const protocol::Render& render, Accepted accepted);

}  // namespace tc
