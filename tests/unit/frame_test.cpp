// The binary frame header: exact byte layout (as PROTOCOL.md specifies) and validation.
#include "tensorcast/protocol/frame.hpp"

#include <gtest/gtest.h>

#include <cstring>

namespace tc::protocol {
namespace {

template <class T>
T read_le(const std::vector<std::uint8_t>& b, std::size_t offset) {
    T v{};
    std::memcpy(&v, &b[offset], sizeof(T));  // the test machine is little-endian (x86_64)
    return v;
}

FrameHeader sample_header() {
    FrameHeader h;
    h.frame_number = 0x0102030405060708ull;
    h.state_seq = 42;
    h.width = 640;
    h.height = 480;
    h.encoding = Encoding::jpeg;
    h.lossless = false;
    h.render_ms = 12.5f;
    h.readback_ms = 0.25f;
    h.encode_ms = 3.0f;
    h.request_seq = 77;
    h.level = Level::interactive;
    h.subsampled = true;
    h.streamed = true;
    h.server_ms = 31.5f;
    return h;
}

TEST(Frame, LayoutMatchesTheSpec) {
    const std::vector<std::uint8_t> payload{1, 2, 3, 4, 5};
    const auto bytes = encode_frame(sample_header(), payload);
    ASSERT_EQ(bytes.size(), 64u + payload.size());
    EXPECT_EQ(std::string(bytes.begin(), bytes.begin() + 4), "TCF1");
    EXPECT_EQ(read_le<std::uint16_t>(bytes, 4), 64);
    EXPECT_EQ(read_le<std::uint16_t>(bytes, 6), 1);
    EXPECT_EQ(read_le<std::uint64_t>(bytes, 8), 0x0102030405060708ull);
    EXPECT_EQ(bytes[8], 0x08);  // little-endian
    EXPECT_EQ(read_le<std::uint64_t>(bytes, 16), 42u);
    EXPECT_EQ(read_le<std::uint32_t>(bytes, 24), 640u);
    EXPECT_EQ(read_le<std::uint32_t>(bytes, 28), 480u);
    EXPECT_EQ(bytes[32], 2);      // jpeg
    EXPECT_EQ(bytes[33], 2 | 4);  // lossy, 4:2:0, a stream frame
    EXPECT_EQ(bytes[34], 1);      // interactive
    EXPECT_EQ(bytes[35], 0);
    EXPECT_EQ(read_le<std::uint32_t>(bytes, 36), 5u);
    EXPECT_FLOAT_EQ(read_le<float>(bytes, 40), 12.5f);
    EXPECT_FLOAT_EQ(read_le<float>(bytes, 44), 0.25f);
    EXPECT_FLOAT_EQ(read_le<float>(bytes, 48), 3.0f);
    EXPECT_EQ(read_le<std::uint64_t>(bytes, 52), 77u);
    EXPECT_FLOAT_EQ(read_le<float>(bytes, 60), 31.5f);
    EXPECT_EQ(bytes[64], 1);
}

TEST(Frame, RoundTrip) {
    const std::vector<std::uint8_t> payload(1000, 0xAB);
    const auto bytes = encode_frame(sample_header(), payload);
    auto f = decode_frame(bytes);
    ASSERT_TRUE(f) << f.error();
    EXPECT_EQ(f->header.frame_number, sample_header().frame_number);
    EXPECT_EQ(f->header.state_seq, 42u);
    EXPECT_EQ(f->header.request_seq, 77u);
    EXPECT_EQ(f->header.encoding, Encoding::jpeg);
    EXPECT_FALSE(f->header.lossless);
    EXPECT_TRUE(f->header.subsampled);
    EXPECT_TRUE(f->header.streamed);
    EXPECT_EQ(f->header.level, Level::interactive);
    EXPECT_FLOAT_EQ(f->header.server_ms, 31.5f);
    EXPECT_EQ(f->payload.size(), 1000u);
    EXPECT_EQ(f->payload[999], 0xAB);
}

TEST(Frame, RejectsDamagedMessages) {
    const std::vector<std::uint8_t> payload(10, 1);
    const auto good = encode_frame(sample_header(), payload);
    EXPECT_FALSE(decode_frame(std::span(good).first(4)));
    auto bad_magic = good;
    bad_magic[0] = 'X';
    EXPECT_FALSE(decode_frame(bad_magic));
    auto truncated = good;
    truncated.pop_back();
    EXPECT_FALSE(decode_frame(truncated));
    auto bad_encoding = good;
    bad_encoding[32] = 9;
    EXPECT_FALSE(decode_frame(bad_encoding));
    auto bad_version = good;
    bad_version[6] = 2;
    EXPECT_FALSE(decode_frame(bad_version));
    auto bad_level = good;
    bad_level[34] = 0;
    EXPECT_FALSE(decode_frame(bad_level));
    bad_level[34] = 4;
    EXPECT_FALSE(decode_frame(bad_level));
    auto renumbered = good;
    set_frame_number(renumbered, 99);
    auto rn = decode_frame(renumbered);
    ASSERT_TRUE(rn);
    EXPECT_EQ(rn->header.frame_number, 99u);
    EXPECT_EQ(rn->header.state_seq, 42u);
    auto header_only = std::vector<std::uint8_t>(good.begin(), good.begin() + 40);
    EXPECT_FALSE(decode_frame(header_only));
}

TEST(Frame, SharedFramesCarryFlagBit3AndTheirTierInByte35) {
    FrameHeader h = sample_header();
    h.shared = true;
    h.tier = Tier::small;
    const auto bytes = encode_frame(h, std::vector<std::uint8_t>{9});
    EXPECT_EQ(bytes[33], 2 | 4 | 8);
    EXPECT_EQ(bytes[35], 2);
    auto d = decode_frame(bytes);
    ASSERT_TRUE(d) << d.error();
    EXPECT_TRUE(d->header.shared);
    EXPECT_EQ(d->header.tier, Tier::small);
    auto bad = bytes;
    bad[35] = 3;  // no such tier
    EXPECT_FALSE(decode_frame(bad));
}

}  // namespace
}  // namespace tc::protocol
