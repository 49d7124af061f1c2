#include "core/encoder.hpp"

#include <gtest/gtest.h>

#include <cstdlib>

namespace tc {
namespace {

Image gradient(int w, int h) {
    Image img;
    img.width = w;
    img.height = h;
    img.rgba.resize(static_cast<std::size_t>(w) * h * 4);
    for (int y = 0; y < h; ++y) {
        for (int x = 0; x < w; ++x) {
            auto* p = &img.rgba[(static_cast<std::size_t>(y) * w + x) * 4];
            p[0] = static_cast<std::uint8_t>(x * 255 / (w - 1));
            p[1] = static_cast<std::uint8_t>(y * 255 / (h - 1));
            p[2] = static_cast<std::uint8_t>((x + y) % 256);
            p[3] = static_cast<std::uint8_t>(255 - (x * 7 + y * 3) % 200);  // varied alpha
        }
    }
    return img;
}

TEST(Encoder, PngIsLosslessIncludingStraightAlpha) {
    const Image img = gradient(37, 21);
    auto bytes = encode_image(img, {protocol::Encoding::png, 90});
    ASSERT_TRUE(bytes) << bytes.error();
    EXPECT_EQ((*bytes)[1], 'P');
    auto back = decode_image(*bytes);
    ASSERT_TRUE(back) << back.error();
    EXPECT_EQ(back->width, 37);
    EXPECT_EQ(back->height, 21);
    EXPECT_EQ(back->rgba, img.rgba);
}

TEST(Encoder, JpegIsCloseAtHighQuality) {
    const Image img = gradient(64, 48);
    auto bytes = encode_image(img, {protocol::Encoding::jpeg, 95});
    ASSERT_TRUE(bytes) << bytes.error();
    EXPECT_EQ((*bytes)[0], 0xFF);
    EXPECT_EQ((*bytes)[1], 0xD8);
    auto back = decode_image(*bytes);
    ASSERT_TRUE(back) << back.error();
    ASSERT_EQ(back->rgba.size(), img.rgba.size());
    double err = 0.0;
    for (std::size_t i = 0; i < img.rgba.size(); ++i) {
        if (i % 4 == 3) {
            EXPECT_EQ(back->rgba[i], 255);  // JPEG has no alpha: decoded as opaque
            continue;
        }
        err += std::abs(int(img.rgba[i]) - int(back->rgba[i]));
    }
    // q95 4:4:4 on a smooth gradient: well under 2 levels per colour channel on average.
    EXPECT_LT(err / (0.75 * static_cast<double>(img.rgba.size())), 2.0);
}

TEST(Encoder, RejectsInconsistentImagesAndGarbage) {
    Image bad;
    bad.width = 10;
    bad.height = 10;
    EXPECT_FALSE(encode_image(bad, {}));
    const std::vector<std::uint8_t> junk(100, 7);
    EXPECT_FALSE(decode_image(junk));
}

}  // namespace
}  // namespace tc
