#include "tensorcast/protocol/frame.hpp"

#include <fmt/format.h>
#include <bit>
#include <cstring>

namespace tc::protocol {
namespace {

class Writer {
  public:
    explicit Writer(std::span<std::uint8_t> out) : out_(out) {}
    template <class T>
    void put(T v) {
        using U = std::conditional_t<
            sizeof(T) == 8, std::uint64_t,
            std::conditional_t<sizeof(T) == 4, std::uint32_t,
                               std::conditional_t<sizeof(T) == 2, std::uint16_t, std::uint8_t>>>;
        const U u = std::bit_cast<U>(v);
        for (size_t i = 0; i < sizeof(U); ++i) {
            out_[pos_++] = static_cast<std::uint8_t>((u >> (8 * i)) & 0xFFu);
        }
    }

  private:
    std::span<std::uint8_t> out_;
    size_t pos_ = 0;
};

class Reader {
  public:
    explicit Reader(std::span<const std::uint8_t> in) : in_(in) {}
    template <class T>
    T get() {
        using U = std::conditional_t<
            sizeof(T) == 8, std::uint64_t,
            std::conditional_t<sizeof(T) == 4, std::uint32_t,
                               std::conditional_t<sizeof(T) == 2, std::uint16_t, std::uint8_t>>>;
        U u = 0;
        for (size_t i = 0; i < sizeof(U); ++i) {
            u = static_cast<U>(u | (static_cast<U>(in_[pos_++]) << (8 * i)));
        }
        return std::bit_cast<T>(u);
    }

  private:
    std::span<const std::uint8_t> in_;
    size_t pos_ = 0;
};

}  // namespace

std::vector<std::uint8_t> encode_frame(const FrameHeader& h,
                                       std::span<const std::uint8_t> payload) {
    std::vector<std::uint8_t> out(kFrameHeaderSize + payload.size(), 0);
    Writer w(std::span<std::uint8_t>(out.data(), kFrameHeaderSize));
    w.put(kFrameMagic);                            // 0
    w.put(kFrameHeaderSize);                       // 4
    w.put(kFrameVersion);                          // 6
    w.put(h.frame_number);                         // 8
    w.put(h.state_seq);                            // 16
    w.put(h.width);                                // 24
    w.put(h.height);                               // 28
    w.put(static_cast<std::uint8_t>(h.encoding));  // 32
    w.put(static_cast<std::uint8_t>((h.lossless ? 1u : 0u) | (h.subsampled ? 2u : 0u) |
                                    (h.streamed ? 4u : 0u) | (h.shared ? 8u : 0u)));  // 33 flags
    w.put(static_cast<std::uint8_t>(h.level));                                        // 34
    w.put(static_cast<std::uint8_t>(h.tier));                                         // 35
    w.put(static_cast<std::uint32_t>(payload.size()));                                // 36
    w.put(h.render_ms);                                                               // 40
    w.put(h.readback_ms);                                                             // 44
    w.put(h.encode_ms);                                                               // 48
    w.put(h.request_seq);                                                             // 52
    w.put(h.server_ms);                                                               // 60
    if (!payload.empty()) {
        std::memcpy(out.data() + kFrameHeaderSize, payload.data(), payload.size());
    }
    return out;
}

void set_frame_number(std::span<std::uint8_t> message, std::uint64_t frame_number) {
    if (message.size() < 16)
        return;
    Writer w(message.subspan(8, 8));
    w.put(frame_number);
}

std::expected<DecodedFrame, std::string> decode_frame(std::span<const std::uint8_t> message) {
    if (message.size() < 8) {
        return std::unexpected(
            fmt::format("frame of {} bytes is shorter than a header", message.size()));
    }
    Reader r(message);
    const auto magic = r.get<std::uint32_t>();
    if (magic != kFrameMagic) {
        return std::unexpected(fmt::format("bad frame magic 0x{:08x}", magic));
    }
    const auto header_size = r.get<std::uint16_t>();
    const auto version = r.get<std::uint16_t>();
    if (version != kFrameVersion) {
        return std::unexpected(fmt::format("unsupported frame version {}", version));
    }
    if (header_size < kFrameHeaderSize || header_size > message.size()) {
        return std::unexpected(fmt::format("bad frame header size {}", header_size));
    }
    DecodedFrame f;
    auto& h = f.header;
    h.frame_number = r.get<std::uint64_t>();
    h.state_seq = r.get<std::uint64_t>();
    h.width = r.get<std::uint32_t>();
    h.height = r.get<std::uint32_t>();
    const auto enc = r.get<std::uint8_t>();
    if (enc != static_cast<std::uint8_t>(Encoding::png) &&
        enc != static_cast<std::uint8_t>(Encoding::jpeg)) {
        return std::unexpected(fmt::format("unknown frame encoding {}", enc));
    }
    h.encoding = static_cast<Encoding>(enc);
    const auto flags = r.get<std::uint8_t>();
    h.lossless = (flags & 1u) != 0;
    h.subsampled = (flags & 2u) != 0;
    h.streamed = (flags & 4u) != 0;
    h.shared = (flags & 8u) != 0;
    const auto level = r.get<std::uint8_t>();
    if (level < 1 || level > 3)
        return std::unexpected(fmt::format("unknown frame quality level {}", level));
    h.level = static_cast<Level>(level);
    const auto tier = r.get<std::uint8_t>();
    if (tier > static_cast<std::uint8_t>(Tier::small))
        return std::unexpected(fmt::format("unknown frame tier {}", tier));
    h.tier = static_cast<Tier>(tier);
    h.payload_size = r.get<std::uint32_t>();
    h.render_ms = r.get<float>();
    h.readback_ms = r.get<float>();
    h.encode_ms = r.get<float>();
    h.request_seq = r.get<std::uint64_t>();
    h.server_ms = r.get<float>();
    if (static_cast<std::size_t>(header_size) + h.payload_size != message.size()) {
        return std::unexpected(
            fmt::format("frame payload size {} does not match message of {} bytes", h.payload_size,
                        message.size()));
    }
    f.payload = message.subspan(header_size, h.payload_size);
    return f;
}

}  // namespace tc::protocol
