#pragma once
// The binary frame message: a fixed little-endian header followed by the encoded image.
// Layout (byte offsets) is specified in PROTOCOL.md and checked by the unit tests.

#include <cstdint>
#include <expected>
#include <span>
#include <string>
#include <vector>

#include "tensorcast/protocol/messages.hpp"

namespace tc::protocol {

inline constexpr std::uint32_t kFrameMagic = 0x31464354;  // bytes "TCF1"
inline constexpr std::uint16_t kFrameHeaderSize = 64;
inline constexpr std::uint16_t kFrameVersion = 1;

struct FrameHeader {
    std::uint64_t frame_number = 0;  // per connection, from 1
    std::uint64_t state_seq = 0;     // seq of the newest update the frame shows (0: none)
    std::uint32_t width = 0;
    std::uint32_t height = 0;
    Encoding encoding = Encoding::png;
    bool lossless = true;     // flags bit 0
    bool subsampled = false;  // flags bit 1: JPEG with 4:2:0 chroma subsampling
    bool streamed = false;    // flags bit 2: a stream frame (not the answer to a render)
    bool shared = false;      // flags bit 3: a review session's frame, the same for its followers
    Tier tier = Tier::full;   // byte 35: the follower's quality tier (review sessions)
    Level level = Level::full;
    std::uint32_t payload_size = 0;
    float render_ms = 0.0f;
    float readback_ms = 0.0f;
    float encode_ms = 0.0f;
    std::uint64_t request_seq = 0;  // seq of the render request (0: none given)
    /// From the arrival of the newest input the frame shows (update, load, stream or render)
    /// to the end of its encoding, ms: the server's share of motion-to-photon latency.
    float server_ms = 0.0f;
};

/// Header followed by `payload`, ready to send as one binary WebSocket message.
std::vector<std::uint8_t> encode_frame(const FrameHeader& header,
                                       std::span<const std::uint8_t> payload);

/// Rewrites the frame number of an encoded frame message (frames are numbered when sent).
void set_frame_number(std::span<std::uint8_t> message, std::uint64_t frame_number);

struct DecodedFrame {
    FrameHeader header;
    std::span<const std::uint8_t> payload;  // points into the input
};
/// Validates magic, version, header size and payload size.
std::expected<DecodedFrame, std::string> decode_frame(std::span<const std::uint8_t> message);

}  // namespace tc::protocol
