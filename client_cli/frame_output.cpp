#include "frame_output.hpp"

#include <fmt/format.h>

#include <OpenImageIO/imageio.h>

#include <algorithm>
#include <cctype>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <limits>

#include "core/encoder.hpp"

namespace tc::cli {

std::expected<std::string, std::string> numbered_path(std::string_view pattern, std::uint64_t n) {
    std::string out;
    bool numbered = false;
    for (std::size_t i = 0; i < pattern.size(); ++i) {
        const char c = pattern[i];
        if (c != '%') {
            out += c;
            continue;
        }
        if (i + 1 < pattern.size() && pattern[i + 1] == '%') {
            out += '%';
            ++i;
            continue;
        }
        // %[0][width]d
        std::size_t j = i + 1;
        bool zero = false;
        if (j < pattern.size() && pattern[j] == '0') {
            zero = true;
            ++j;
        }
        int width = 0;
        while (j < pattern.size() && std::isdigit(static_cast<unsigned char>(pattern[j]))) {
            width = width * 10 + (pattern[j] - '0');
            if (width > 20)
                return std::unexpected(
                    fmt::format("\"{}\": the number's width is over 20", pattern));
            ++j;
        }
        if (j >= pattern.size() || pattern[j] != 'd') {
            return std::unexpected(fmt::format(
                "\"{}\": only one %d (or %04d and the like) may stand in a file pattern; write "
                "%% for a percent sign",
                pattern));
        }
        if (numbered)
            return std::unexpected(fmt::format("\"{}\": more than one %d", pattern));
        numbered = true;
        std::string digits = std::to_string(n);
        if (static_cast<int>(digits.size()) < width)
            digits.insert(0, static_cast<std::size_t>(width) - digits.size(), zero ? '0' : ' ');
        out += digits;
        i = j;
    }
    if (!numbered) {
        const std::filesystem::path p(out);
        const std::string stem = p.stem().string(), ext = p.extension().string();
        const std::string name = fmt::format("{}_{:06d}{}", stem, n, ext);
        return (p.parent_path() / name).string();
    }
    return out;
}

std::expected<FileFormat, std::string> format_for_path(const std::string& path) {
    std::string ext = std::filesystem::path(path).extension().string();
    std::transform(ext.begin(), ext.end(), ext.begin(),
                   [](unsigned char c) { return static_cast<char>(std::tolower(c)); });
    if (ext == ".png")
        return FileFormat::png;
    if (ext == ".jpg" || ext == ".jpeg")
        return FileFormat::jpeg;
    if (ext == ".tif" || ext == ".tiff")
        return FileFormat::tiff;
    if (ext == ".exr")
        return FileFormat::exr;
    return std::unexpected(fmt::format(
        "{}: the extension must be .png, .jpg, .tif or .exr (it picks the format)", path));
}

std::string_view to_string(FileFormat f) {
    switch (f) {
        case FileFormat::png:
            return "png";
        case FileFormat::jpeg:
            return "jpeg";
        case FileFormat::tiff:
            return "tiff";
        case FileFormat::exr:
            return "exr";
    }
    return "?";
}

namespace {

std::expected<void, std::string> make_parent(const std::string& path) {
    const auto parent = std::filesystem::path(path).parent_path();
    if (parent.empty())
        return {};
    std::error_code ec;
    std::filesystem::create_directories(parent, ec);
    if (ec)
        return std::unexpected(fmt::format("cannot create {}: {}", parent.string(), ec.message()));
    return {};
}

}  // namespace

std::expected<void, std::string> write_image(const Image& image, const std::string& path) {
    auto format = format_for_path(path);
    if (!format)
        return std::unexpected(format.error());
    if (auto ok = make_parent(path); !ok)
        return ok;
    bool opaque = true;
    for (std::size_t p = 3; p < image.rgba.size() && opaque; p += 4)
        opaque = image.rgba[p] == 255;
    const int channels = (*format == FileFormat::jpeg || opaque) ? 3 : 4;
    std::vector<std::uint8_t> pixels;
    const std::uint8_t* data = image.rgba.data();
    if (channels == 3) {
        pixels.resize(static_cast<std::size_t>(image.width) * image.height * 3);
        for (std::size_t p = 0, q = 0; p < image.rgba.size(); p += 4, q += 3) {
            pixels[q] = image.rgba[p];
            pixels[q + 1] = image.rgba[p + 1];
            pixels[q + 2] = image.rgba[p + 2];
        }
        data = pixels.data();
    }
    auto out = OIIO::ImageOutput::create(path);
    if (!out)
        return std::unexpected(fmt::format("cannot write {}: {}", path, OIIO::geterror()));
    OIIO::ImageSpec spec(image.width, image.height, channels,
                         *format == FileFormat::exr ? OIIO::TypeDesc::HALF : OIIO::TypeDesc::UINT8);
    if (channels == 4) {
        spec.alpha_channel = 3;
        spec.attribute("oiio:UnassociatedAlpha", 1);
    }
    if (*format == FileFormat::jpeg)
        spec.attribute("Compression", "jpeg:95");
    if (*format == FileFormat::exr) {
        // 8-bit sRGB-encoded levels stored as 0..1 values (not linearised).
        spec.attribute("oiio:ColorSpace", "sRGB");
    }
    if (!out->open(path, spec) || !out->write_image(OIIO::TypeDesc::UINT8, data) || !out->close()) {
        return std::unexpected(fmt::format("cannot write {}: {}", path, out->geterror()));
    }
    return {};
}

std::expected<void, std::string> save_frame(std::span<const std::uint8_t> payload,
                                            protocol::Encoding encoding, const std::string& path) {
    auto format = format_for_path(path);
    if (!format)
        return std::unexpected(format.error());
    const bool direct = (*format == FileFormat::png && encoding == protocol::Encoding::png) ||
                        (*format == FileFormat::jpeg && encoding == protocol::Encoding::jpeg);
    if (!direct) {
        auto img = decode_image(payload);
        if (!img)
            return std::unexpected(img.error());
        return write_image(*img, path);
    }
    if (auto ok = make_parent(path); !ok)
        return ok;
    std::ofstream f(path, std::ios::binary);
    f.write(reinterpret_cast<const char*>(payload.data()),
            static_cast<std::streamsize>(payload.size()));
    f.close();
    if (!f)
        return std::unexpected(fmt::format("cannot write {}", path));
    return {};
}

std::expected<Image, std::string> read_image(const std::string& path) {
    auto in = OIIO::ImageInput::open(path);
    if (!in)
        return std::unexpected(fmt::format("cannot read {}: {}", path, OIIO::geterror()));
    const OIIO::ImageSpec& spec = in->spec();
    if (spec.nchannels < 1)
        return std::unexpected(fmt::format("{}: no channels", path));
    Image img;
    img.width = spec.width;
    img.height = spec.height;
    const int nc = std::min(spec.nchannels, 4);
    std::vector<std::uint8_t> raw(static_cast<std::size_t>(spec.width) * spec.height * nc);
    if (!in->read_image(0, 0, 0, nc, OIIO::TypeDesc::UINT8, raw.data()))
        return std::unexpected(fmt::format("cannot read {}: {}", path, in->geterror()));
    img.rgba.assign(static_cast<std::size_t>(spec.width) * spec.height * 4, 255);
    for (std::size_t p = 0, q = 0; q < raw.size(); p += 4, q += static_cast<std::size_t>(nc)) {
        if (nc < 3) {
            img.rgba[p] = img.rgba[p + 1] = img.rgba[p + 2] = raw[q];
            if (nc == 2)
                img.rgba[p + 3] = raw[q + 1];
        } else {
            for (int c = 0; c < nc; ++c)
                img.rgba[p + static_cast<std::size_t>(c)] = raw[q + static_cast<std::size_t>(c)];
        }
    }
    return img;
}

ImageStats image_stats(const Image& image) {
    ImageStats s;
    const std::size_t n = image.rgba.size() / 4;
    if (n == 0)
        return s;
    std::array<double, 3> sum{};
    std::size_t lit = 0;
    for (std::size_t p = 0; p < image.rgba.size(); p += 4) {
        const int r = image.rgba[p], g = image.rgba[p + 1], b = image.rgba[p + 2];
        sum[0] += r;
        sum[1] += g;
        sum[2] += b;
        lit += r + g + b > 30;
    }
    for (int c = 0; c < 3; ++c)
        s.mean_rgb[static_cast<std::size_t>(c)] = sum[static_cast<std::size_t>(c)] / n;
    s.mean = (s.mean_rgb[0] + s.mean_rgb[1] + s.mean_rgb[2]) / 3.0;
    s.lit = static_cast<double>(lit) / static_cast<double>(n);
    return s;
}

std::expected<ImageDiff, std::string> compare_images(const Image& a, const Image& b) {
    if (a.width != b.width || a.height != b.height) {
        return std::unexpected(fmt::format("the sizes differ: {}x{} against {}x{}", a.width,
                                           a.height, b.width, b.height));
    }
    ImageDiff d;
    double sq = 0.0;
    std::size_t count = 0;
    for (std::size_t p = 0; p < a.rgba.size(); p += 4) {
        for (std::size_t c = 0; c < 3; ++c) {
            const int diff = std::abs(static_cast<int>(a.rgba[p + c]) - b.rgba[p + c]);
            d.max_abs = std::max(d.max_abs, diff);
            sq += static_cast<double>(diff) * diff;
            ++count;
        }
    }
    d.rmse = count ? std::sqrt(sq / static_cast<double>(count)) : 0.0;
    d.psnr =
        d.rmse == 0.0 ? std::numeric_limits<double>::infinity() : 20.0 * std::log10(255.0 / d.rmse);
    return d;
}

}  // namespace tc::cli
