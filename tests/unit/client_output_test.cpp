// Frame files of the client (client_cli/frame_output.hpp): numbered names, formats by extension,
// writing and reading through OpenImageIO, image statistics and comparisons.
#include <gtest/gtest.h>
#include <unistd.h>

#include <cmath>
#include <filesystem>

#include <fmt/format.h>

#include "codec/encoder.hpp"
#include "frame_output.hpp"

namespace {

using tc::cli::numbered_path;

TEST(ClientOutput, NumberedNames) {
    EXPECT_EQ(*numbered_path("out_%04d.png", 7), "out_0007.png");
    EXPECT_EQ(*numbered_path("frames/f%d.jpg", 123), "frames/f123.jpg");
    EXPECT_EQ(*numbered_path("f%3d.png", 5), "f  5.png");
    EXPECT_EQ(*numbered_path("100%%_%02d.tif", 3), "100%_03.tif");
    EXPECT_EQ(*numbered_path("dir/shot.png", 7), "dir/shot_000007.png");
    EXPECT_EQ(*numbered_path("shot", 12), "shot_000012");
    EXPECT_EQ(*numbered_path("a_%04d.exr", 123456), "a_123456.exr") << "wider numbers are kept";
    EXPECT_FALSE(numbered_path("a_%s.png", 1));
    EXPECT_FALSE(numbered_path("a_%d_%d.png", 1));
    EXPECT_FALSE(numbered_path("a_%", 1));
    EXPECT_FALSE(numbered_path("a_%099d", 1));
}

TEST(ClientOutput, FormatsByExtension) {
    using tc::cli::FileFormat;
    EXPECT_EQ(*tc::cli::format_for_path("a.png"), FileFormat::png);
    EXPECT_EQ(*tc::cli::format_for_path("a.JPG"), FileFormat::jpeg);
    EXPECT_EQ(*tc::cli::format_for_path("a.jpeg"), FileFormat::jpeg);
    EXPECT_EQ(*tc::cli::format_for_path("x/a.tiff"), FileFormat::tiff);
    EXPECT_EQ(*tc::cli::format_for_path("a.tif"), FileFormat::tiff);
    EXPECT_EQ(*tc::cli::format_for_path("a.exr"), FileFormat::exr);
    auto bad = tc::cli::format_for_path("a.bmp");
    ASSERT_FALSE(bad);
    EXPECT_NE(bad.error().find(".exr"), std::string::npos);
    EXPECT_FALSE(tc::cli::format_for_path("noext"));
}

tc::Image gradient(int w, int h) {
    tc::Image img;
    img.width = w;
    img.height = h;
    img.rgba.resize(static_cast<std::size_t>(w) * h * 4);
    for (int y = 0; y < h; ++y) {
        for (int x = 0; x < w; ++x) {
            auto* p = &img.rgba[(static_cast<std::size_t>(y) * w + x) * 4];
            p[0] = static_cast<std::uint8_t>(x * 255 / (w - 1));
            p[1] = static_cast<std::uint8_t>(y * 255 / (h - 1));
            p[2] = 40;
            p[3] = 255;
        }
    }
    return img;
}

TEST(ClientOutput, EveryFormatWritesAndReadsBack) {
    const auto dir = std::filesystem::temp_directory_path() /
                     fmt::format("tensorcast_client_output_{}", ::getpid());
    const tc::Image img = gradient(48, 32);
    for (const char* ext : {"png", "tif", "exr", "jpg"}) {
        const std::string path = (dir / "sub" / fmt::format("img.{}", ext)).string();
        ASSERT_TRUE(tc::cli::write_image(img, path)) << path;
        auto back = tc::cli::read_image(path);
        ASSERT_TRUE(back) << back.error();
        EXPECT_EQ(back->width, 48);
        EXPECT_EQ(back->height, 32);
        auto d = tc::cli::compare_images(img, *back);
        ASSERT_TRUE(d);
        if (std::string(ext) == "jpg") {
            EXPECT_GT(d->psnr, 35.0) << ext;
        } else {
            EXPECT_LE(d->max_abs, std::string(ext) == "exr" ? 1 : 0) << ext;  // EXR: half floats
        }
    }
    // A PNG payload saved as TIFF is decoded and re-encoded; as PNG it is written as sent.
    tc::EncodeOptions opt;
    opt.encoding = tc::protocol::Encoding::png;
    auto png = tc::encode_image(img, opt);
    ASSERT_TRUE(png);
    const std::string as_png = (dir / "frame.png").string(), as_tif = (dir / "frame.tif").string();
    ASSERT_TRUE(tc::cli::save_frame(*png, tc::protocol::Encoding::png, as_png));
    EXPECT_EQ(std::filesystem::file_size(as_png), png->size());
    ASSERT_TRUE(tc::cli::save_frame(*png, tc::protocol::Encoding::png, as_tif));
    auto tif = tc::cli::read_image(as_tif);
    ASSERT_TRUE(tif);
    EXPECT_EQ(tc::cli::compare_images(img, *tif)->max_abs, 0);
    EXPECT_FALSE(tc::cli::save_frame(*png, tc::protocol::Encoding::png, (dir / "x.bmp").string()));
    EXPECT_FALSE(tc::cli::read_image((dir / "missing.png").string()));
    std::filesystem::remove_all(dir);
}

TEST(ClientOutput, StatisticsAndDifferences) {
    tc::Image black;
    black.width = 4;
    black.height = 2;
    black.rgba.assign(4 * 2 * 4, 0);
    for (std::size_t p = 3; p < black.rgba.size(); p += 4)
        black.rgba[p] = 255;
    tc::Image lit = black;
    lit.rgba[0] = 200;  // one red pixel, one grey one
    lit.rgba[4] = lit.rgba[5] = lit.rgba[6] = 11;
    const auto s = tc::cli::image_stats(lit);
    EXPECT_DOUBLE_EQ(s.mean_rgb[0], (200.0 + 11.0) / 8);
    EXPECT_DOUBLE_EQ(s.mean_rgb[1], 11.0 / 8);
    EXPECT_DOUBLE_EQ(s.mean, (211.0 + 11 + 11) / 24);
    EXPECT_DOUBLE_EQ(s.lit, 2.0 / 8);  // R+G+B > 30: 200 and 33
    EXPECT_EQ(tc::cli::image_stats(black).lit, 0.0);

    auto same = tc::cli::compare_images(lit, lit);
    ASSERT_TRUE(same);
    EXPECT_EQ(same->max_abs, 0);
    EXPECT_TRUE(std::isinf(same->psnr));
    auto d = tc::cli::compare_images(lit, black);
    ASSERT_TRUE(d);
    EXPECT_EQ(d->max_abs, 200);
    const double rmse = std::sqrt((200.0 * 200 + 3 * 11.0 * 11) / 24);
    EXPECT_NEAR(d->rmse, rmse, 1e-9);
    EXPECT_NEAR(d->psnr, 20 * std::log10(255 / rmse), 1e-9);
    tc::Image other = black;
    other.width = 2;
    other.height = 4;
    EXPECT_FALSE(tc::cli::compare_images(lit, other));
}

}  // namespace
