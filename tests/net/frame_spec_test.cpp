// How a frame is encoded, from a step of the ladder or a render message (net/frame_spec.hpp):
// the table of PROTOCOL.md ("The quality ladder", "render"), case by case.
#include "net/frame_spec.hpp"

#include <gtest/gtest.h>

namespace tc {
namespace {

using protocol::Encoding;
using protocol::Level;

ServerConfig ladder() {
    ServerConfig c;
    c.interactive_preset = protocol::Preset::interactive;
    c.interactive_jpeg_quality = 70;
    c.interactive_subsampled = true;
    c.full_jpeg_quality = 93;
    return c;
}

TEST(FrameSpec, EachStepOfTheLadderHasItsPresetEncodingAndQuality) {
    const ServerConfig c = ladder();
    const auto moving = level_spec(c, Level::interactive, true);
    EXPECT_EQ(moving.preset, protocol::Preset::interactive);
    EXPECT_EQ(moving.encode.encoding, Encoding::jpeg);
    EXPECT_EQ(moving.encode.jpeg_quality, 70);
    EXPECT_EQ(moving.encode.subsampling, Subsampling::s420);
    const auto full = level_spec(c, Level::full, true);
    EXPECT_FALSE(full.preset);  // the scene's own quality
    EXPECT_EQ(full.encode.encoding, Encoding::jpeg);
    EXPECT_EQ(full.encode.jpeg_quality, 93);
    EXPECT_EQ(full.encode.subsampling, Subsampling::s444);
    EXPECT_EQ(level_spec(c, Level::lossless, true).encode.encoding, Encoding::png);
    // No JPEG accepted: PNG at every step, the interactive preset kept.
    const auto png = level_spec(c, Level::interactive, false);
    EXPECT_EQ(png.encode.encoding, Encoding::png);
    EXPECT_EQ(png.preset, protocol::Preset::interactive);
    // 4:4:4 while moving when so configured.
    ServerConfig c444 = c;
    c444.interactive_subsampled = false;
    EXPECT_EQ(level_spec(c444, Level::interactive, true).encode.subsampling, Subsampling::s444);
}

TEST(FrameSpec, ARenderMessageChoosesLevelEncodingAndQuality) {
    const ServerConfig c = ladder();
    const Accepted both;
    // Nothing asked: a lossless PNG of the scene's own quality, answering its seq.
    auto s = render_spec(c, protocol::Render{.seq = 5}, both);
    ASSERT_TRUE(s);
    EXPECT_EQ(s->level, Level::lossless);
    EXPECT_EQ(s->encode.encoding, Encoding::png);
    EXPECT_FALSE(s->preset);
    EXPECT_EQ(s->request_seq, 5u);
    // JPEG asked without a level: full, quality 90, 4:4:4.
    s = render_spec(c, protocol::Render{.encoding = Encoding::jpeg}, both);
    ASSERT_TRUE(s);
    EXPECT_EQ(s->level, Level::full);
    EXPECT_EQ(s->encode.jpeg_quality, 90);
    EXPECT_EQ(s->encode.subsampling, Subsampling::s444);
    // A JPEG of the lossless step is labelled full, never lossless.
    s = render_spec(c, protocol::Render{.level = Level::lossless, .encoding = Encoding::jpeg},
                    both);
    ASSERT_TRUE(s);
    EXPECT_EQ(s->level, Level::full);
    EXPECT_EQ(s->encode.encoding, Encoding::jpeg);
    // The interactive step as PNG keeps its preset; quality sets the JPEG quality.
    s = render_spec(c, protocol::Render{.level = Level::interactive, .encoding = Encoding::png},
                    both);
    ASSERT_TRUE(s);
    EXPECT_EQ(s->encode.encoding, Encoding::png);
    EXPECT_EQ(s->preset, protocol::Preset::interactive);
    s = render_spec(c, protocol::Render{.level = Level::full, .quality = 40}, both);
    ASSERT_TRUE(s);
    EXPECT_EQ(s->encode.jpeg_quality, 40);
}

TEST(FrameSpec, AnEncodingTheHelloDidNotAcceptIsABadField) {
    const ServerConfig c = ladder();
    auto s = render_spec(c, protocol::Render{.seq = 3, .encoding = Encoding::png},
                         {.png = false, .jpeg = true});
    ASSERT_FALSE(s);
    EXPECT_EQ(s.error().code, protocol::ErrorCode::bad_field);
    EXPECT_EQ(s.error().field, "encoding");
    EXPECT_EQ(s.error().seq, 3u);
    // Without an explicit encoding the level's is refused, named as the level.
    s = render_spec(c, protocol::Render{.level = Level::lossless}, {.png = false, .jpeg = true});
    ASSERT_FALSE(s);
    EXPECT_EQ(s.error().field, "level");
    // A connection that takes only PNG gets PNG for the full step.
    s = render_spec(c, protocol::Render{.level = Level::full}, {.png = true, .jpeg = false});
    ASSERT_TRUE(s);
    EXPECT_EQ(s->encode.encoding, Encoding::png);
}

}  // namespace
}  // namespace tc
