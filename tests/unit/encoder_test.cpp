#include "codec/encoder.hpp"
#include "codec/image_files.hpp"

#include <fmt/format.h>
#include <gtest/gtest.h>

#include <algorithm>
#include <cstdlib>
#include <thread>

#include "codec/png_writer.hpp"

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
            p[0] = static_cast<std::uint8_t>(x * 255 / std::max(w - 1, 1));
            p[1] = static_cast<std::uint8_t>(y * 255 / std::max(h - 1, 1));
            p[2] = static_cast<std::uint8_t>((x + y) % 256);
            p[3] = static_cast<std::uint8_t>(255 - (x * 7 + y * 3) % 200);  // varied alpha
        }
    }
    return img;
}

Image opaque(Image img) {
    for (std::size_t i = 3; i < img.rgba.size(); i += 4)
        img.rgba[i] = 255;
    return img;
}

int max_error(const Image& src, const Image& back) {
    int m = 0;
    for (std::size_t i = 0; i < src.rgba.size() && i < back.rgba.size(); ++i)
        if (i % 4 != 3)
            m = std::max(m, std::abs(int(src.rgba[i]) - int(back.rgba[i])));
    return m;
}

/// Mean absolute error per colour channel (alpha ignored), and checks that alpha came back 255.
double jpeg_error(const Image& src, const Image& back) {
    EXPECT_EQ(back.width, src.width);
    EXPECT_EQ(back.height, src.height);
    if (back.rgba.size() != src.rgba.size())
        return 1e9;
    double err = 0.0;
    for (std::size_t i = 0; i < src.rgba.size(); ++i) {
        if (i % 4 == 3) {
            EXPECT_EQ(back.rgba[i], 255);  // JPEG has no alpha: decoded as opaque
            continue;
        }
        err += std::abs(int(src.rgba[i]) - int(back.rgba[i]));
    }
    return err / (0.75 * static_cast<double>(src.rgba.size()));
}

/// The IHDR colour type of a PNG (2: RGB, 6: RGBA).
int png_colour_type(const std::vector<std::uint8_t>& bytes) {
    return bytes.size() > 25 ? bytes[25] : -1;
}

void expect_png_round_trip(const Image& img, const std::vector<std::uint8_t>& bytes,
                           const std::string& what) {
    ASSERT_GT(bytes.size(), 8u) << what;
    EXPECT_EQ(bytes[1], 'P') << what;
    auto back = decode_image(bytes);
    ASSERT_TRUE(back) << what << ": " << back.error();
    EXPECT_EQ(back->width, img.width) << what;
    EXPECT_EQ(back->height, img.height) << what;
    EXPECT_TRUE(back->rgba == img.rgba) << what;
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

// Every mode of the PNG writer, on sizes that are multiples of nothing (1x1, one row, one
// column, odd heights that strips do not divide), with varied alpha and opaque.
TEST(Encoder, PngWriterEveryModeIsLossless) {
    using png::Deflater;
    using png::Filter;
    using png::Strategy;
    // Every filter through both deflaters and through strips (the first row of a strip predicts
    // from the last of the one above); the levels and strategies with the default filter.
    std::vector<png::Params> modes;
    for (Filter f : {Filter::none, Filter::sub, Filter::up, Filter::average, Filter::paeth,
                     Filter::adaptive}) {
        modes.push_back({.filter = f, .deflater = Deflater::libdeflate, .level = 1});
        modes.push_back({.filter = f, .deflater = Deflater::zlib, .level = 1});
        for (int strips : {3, 7})
            modes.push_back(
                {.filter = f, .deflater = Deflater::zlib, .level = 1, .strips = strips});
    }
    const Filter def = Filter::average;
    for (int level : {0, 6, 12})
        modes.push_back({.filter = def, .deflater = Deflater::libdeflate, .level = level});
    for (int level : {0, 6, 9})
        modes.push_back({.filter = def, .deflater = Deflater::zlib, .level = level});
    for (Strategy st : {Strategy::rle, Strategy::huffman, Strategy::filtered})
        modes.push_back({.filter = def, .deflater = Deflater::zlib, .level = 6, .strategy = st});
    for (int strips : {2, 4})
        modes.push_back({.filter = def, .deflater = Deflater::zlib, .level = 6, .strips = strips});
    const std::pair<int, int> sizes[] = {{1, 1}, {37, 21}, {1, 17}, {19, 1}, {13, 9}, {101, 7}};
    for (const auto& [w, h] : sizes) {
        for (bool alpha : {true, false}) {
            const Image img = alpha ? gradient(w, h) : opaque(gradient(w, h));
            const bool all_opaque = img.rgba == opaque(img).rgba;  // a 1x1 gradient is
            for (const png::Params& p : modes) {
                for (bool rgb : {true, false}) {
                    png::Params q = p;
                    q.rgb_when_opaque = rgb;
                    const std::string what =
                        fmt::format("{}x{} alpha={} {} L{} {} {} strips={} rgb={}", w, h, alpha,
                                    png::to_string(q.deflater), q.level, png::to_string(q.filter),
                                    png::to_string(q.strategy), q.strips, rgb);
                    auto bytes = png::encode(img, q);
                    ASSERT_TRUE(bytes) << what << ": " << bytes.error();
                    EXPECT_EQ(png_colour_type(*bytes), (rgb && all_opaque) ? 2 : 6) << what;
                    expect_png_round_trip(img, *bytes, what);
                }
            }
        }
    }
}

// encode_image's PNG at every level and thread count it takes (and alpha < 255 in a single
// pixel of an otherwise opaque frame: RGBA then, not RGB).
TEST(Encoder, PngEncodeImageLevelsAndThreads) {
    Image img = opaque(gradient(203, 77));
    for (int level = 0; level <= 9; ++level) {
        for (int threads : {0, 1, 2, 3, 8}) {
            const std::string what = fmt::format("level {} threads {}", level, threads);
            auto bytes = encode_image(
                img,
                {.encoding = protocol::Encoding::png, .png_level = level, .png_threads = threads});
            ASSERT_TRUE(bytes) << what << ": " << bytes.error();
            EXPECT_EQ(png_colour_type(*bytes), 2) << what;
            expect_png_round_trip(img, *bytes, what);
        }
    }
    img.rgba[(5 * 203 + 100) * 4 + 3] = 254;
    auto bytes = encode_image(img, {protocol::Encoding::png, 90});
    ASSERT_TRUE(bytes) << bytes.error();
    EXPECT_EQ(png_colour_type(*bytes), 6);
    expect_png_round_trip(img, *bytes, "one translucent pixel");
    auto oiio =
        encode_any(img, {.encoding = protocol::Encoding::png, .backend = EncoderBackend::oiio});
    ASSERT_TRUE(oiio) << oiio.error();
    expect_png_round_trip(img, *oiio, "oiio backend");
}

TEST(Encoder, JpegIsCloseAtHighQuality) {
    const Image img = gradient(64, 48);
    auto bytes = encode_image(img, {protocol::Encoding::jpeg, 95});
    ASSERT_TRUE(bytes) << bytes.error();
    EXPECT_EQ((*bytes)[0], 0xFF);
    EXPECT_EQ((*bytes)[1], 0xD8);
    auto back = decode_image(*bytes);
    ASSERT_TRUE(back) << back.error();
    // q95 4:4:4 on a smooth gradient: well under 2 levels per colour channel on average.
    EXPECT_LT(jpeg_error(img, *back), 2.0);
}

TEST(Encoder, JpegBackendsAndSubsampling) {
    const Image img = gradient(64, 48);
    struct Case {
        EncoderBackend backend;
        Subsampling sub;
        double mean;  // mean absolute error per colour channel, levels
        int max;      // largest error of a sample
    };
    // Measured on this 64x48 gradient (libjpeg-turbo 2.1.5, both backends): q95 4:4:4 mean
    // 0.5-0.65, max 3; 4:2:0 mean 0.65-0.7, max 4 (its chroma is smooth, so averaging it over
    // 2x2 pixels loses under a level). The bounds leave about 2x for other libjpeg versions'
    // DCT and colour conversion rounding, and still fail on a wrong pixel layout (RGBA read
    // as RGB, swapped channels or rows: errors of tens of levels).
    for (const Case& c : {Case{EncoderBackend::fast, Subsampling::s444, 1.5, 6},
                          Case{EncoderBackend::fast, Subsampling::s420, 2.0, 8},
                          Case{EncoderBackend::oiio, Subsampling::s444, 1.5, 6},
                          Case{EncoderBackend::oiio, Subsampling::s420, 2.0, 8}}) {
        auto bytes = encode_any(img, {.encoding = protocol::Encoding::jpeg,
                                      .jpeg_quality = 95,
                                      .subsampling = c.sub,
                                      .backend = c.backend});
        ASSERT_TRUE(bytes) << bytes.error();
        auto back = decode_image(*bytes);
        ASSERT_TRUE(back) << back.error();
        const std::string what = fmt::format("oiio={} 420={}", c.backend == EncoderBackend::oiio,
                                             c.sub == Subsampling::s420);
        EXPECT_LT(jpeg_error(img, *back), c.mean) << what;
        EXPECT_LE(max_error(img, *back), c.max) << what;
    }
    // Odd sizes (partial MCUs) and the extremes of the quality range.
    for (const auto& [w, h] : {std::pair{1, 1}, std::pair{17, 13}, std::pair{3, 100}}) {
        for (int q : {1, 100}) {
            for (Subsampling sub : {Subsampling::s444, Subsampling::s420}) {
                auto bytes = encode_image(
                    gradient(std::max(w, 2), std::max(h, 2)),
                    {.encoding = protocol::Encoding::jpeg, .jpeg_quality = q, .subsampling = sub});
                ASSERT_TRUE(bytes) << bytes.error();
                auto back = decode_image(*bytes);
                ASSERT_TRUE(back) << back.error();
            }
        }
    }
    Image one;
    one.width = one.height = 1;
    one.rgba = {10, 200, 30, 255};
    auto bytes = encode_image(one, {protocol::Encoding::jpeg, 95});
    ASSERT_TRUE(bytes) << bytes.error();
    auto back = decode_image(*bytes);
    ASSERT_TRUE(back) << back.error();
    EXPECT_EQ(back->width, 1);
    EXPECT_LT(jpeg_error(one, *back), 4.0);
}

// encode_image from 4 threads at once gives, byte for byte, what one thread gives.
TEST(Encoder, ConcurrentEncodingMatchesSingleThreaded) {
    const std::vector<Image> images = {gradient(64, 48), opaque(gradient(301, 99)), gradient(1, 1),
                                       opaque(gradient(128, 257))};
    const std::vector<EncodeOptions> options = {
        {protocol::Encoding::png, 90},
        {.encoding = protocol::Encoding::png, .png_level = 6, .png_threads = 2},
        {.encoding = protocol::Encoding::jpeg, .jpeg_quality = 95},
        {.encoding = protocol::Encoding::jpeg,
         .jpeg_quality = 80,
         .subsampling = Subsampling::s420}};
    std::vector<std::vector<std::uint8_t>> expected;
    for (const Image& img : images) {
        for (const EncodeOptions& o : options) {
            auto b = encode_image(img, o);
            ASSERT_TRUE(b) << b.error();
            expected.push_back(std::move(*b));
        }
    }
    std::vector<int> mismatches(4, 0);
    {
        std::vector<std::jthread> threads;
        for (int t = 0; t < 4; ++t) {
            threads.emplace_back([&, t] {
                for (int round = 0; round < 8; ++round) {
                    // Each thread in its own order, so different encodes overlap.
                    for (std::size_t k = 0; k < expected.size(); ++k) {
                        const std::size_t i =
                            (k + static_cast<std::size_t>(t * 5 + round)) % expected.size();
                        auto b =
                            encode_image(images[i / options.size()], options[i % options.size()]);
                        if (!b || *b != expected[i])
                            ++mismatches[static_cast<std::size_t>(t)];
                    }
                }
            });
        }
    }
    EXPECT_EQ(mismatches, std::vector<int>(4, 0));
}

TEST(Encoder, RejectsInconsistentImagesAndGarbage) {
    Image bad;
    bad.width = 10;
    bad.height = 10;
    EXPECT_FALSE(encode_image(bad, {}));
    for (auto enc : {protocol::Encoding::png, protocol::Encoding::jpeg}) {
        for (auto backend : {EncoderBackend::fast, EncoderBackend::oiio}) {
            const EncodeOptions o{.encoding = enc, .jpeg_quality = 90, .backend = backend};
            EXPECT_FALSE(encode_any(Image{}, o));  // empty
            Image wrong = gradient(8, 8);
            wrong.height = 9;  // the pixels of 8x8
            EXPECT_FALSE(encode_any(wrong, o));
            Image negative;
            negative.width = -2;
            negative.height = -2;
            negative.rgba.resize(16);
            EXPECT_FALSE(encode_any(negative, o));
        }
    }
    const Image ok = gradient(8, 8);
    EXPECT_FALSE(encode_image(ok, {protocol::Encoding::jpeg, 0}));
    EXPECT_FALSE(encode_image(ok, {protocol::Encoding::jpeg, 101}));
    EXPECT_FALSE(encode_image(ok, {.encoding = protocol::Encoding::png, .png_level = -1}));
    EXPECT_FALSE(encode_image(ok, {.encoding = protocol::Encoding::png, .png_level = 10}));
    EXPECT_FALSE(encode_image(ok, {.encoding = protocol::Encoding::png, .png_threads = -1}));
    EXPECT_FALSE(png::encode(ok, {.deflater = png::Deflater::libdeflate, .level = 13}));
    EXPECT_FALSE(png::encode(ok, {.deflater = png::Deflater::zlib, .level = 10}));
    EXPECT_FALSE(png::encode(ok, {.deflater = png::Deflater::libdeflate, .strips = 2}));
    EXPECT_FALSE(png::encode(Image{}, {}));
    const std::vector<std::uint8_t> junk(100, 7);
    EXPECT_FALSE(decode_image(junk));
}

TEST(Image, DownsampleHalfAveragesBlocksAndKeepsOddEdges) {
    Image in;
    in.width = 3;
    in.height = 3;
    in.rgba.resize(3 * 3 * 4);
    for (int y = 0; y < 3; ++y)
        for (int x = 0; x < 3; ++x)
            for (int c = 0; c < 4; ++c)
                in.rgba[static_cast<std::size_t>((y * 3 + x) * 4 + c)] =
                    static_cast<std::uint8_t>(10 * (y * 3 + x) + c);
    const Image out = downsample_half(in);
    ASSERT_EQ(out.width, 2);
    ASSERT_EQ(out.height, 2);
    // Top left: pixels 0, 1, 3, 4 -> mean 20 (+c); right edge: 2, 2, 5, 5 -> 35; bottom edge:
    // 6, 7, 6, 7 -> 65; the corner: pixel 8 alone -> 80.
    EXPECT_EQ(out.pixel(0, 0)[0], 20);
    EXPECT_EQ(out.pixel(0, 0)[3], 23);
    EXPECT_EQ(out.pixel(1, 0)[0], 35);
    EXPECT_EQ(out.pixel(0, 1)[0], 65);
    EXPECT_EQ(out.pixel(1, 1)[2], 82);
    // Rounding to nearest: 0, 0, 1, 1 averages to 0.5 -> 1 (+2 before the division by 4).
    Image two;
    two.width = 2;
    two.height = 2;
    two.rgba = {0, 0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 1, 1, 1};
    EXPECT_EQ(downsample_half(two).pixel(0, 0)[0], 1);
}

}  // namespace
}  // namespace tc
