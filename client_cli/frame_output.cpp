#include "frame_output.hpp"

#include <dlfcn.h>
#include <fmt/format.h>

#include <algorithm>
#include <cctype>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <limits>
#include <vector>

#include "codec/encoder.hpp"
#include "oiio_module.hpp"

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

struct OiioModule {
    tc_oiio_write_fn write = nullptr;
    tc_oiio_read_fn read = nullptr;
    tc_oiio_free_fn free = nullptr;
};

}  // namespace
}  // namespace tc::cli

// The module's entry points when its code is linked into this program (the unit tests do that);
// null in the client binary, which loads the module instead.
extern "C" {
int tc_oiio_write(const unsigned char*, int, int, int, int, const char*, char*, std::size_t)
    __attribute__((weak));
int tc_oiio_read(const char*, unsigned char**, int*, int*, char*, std::size_t)
    __attribute__((weak));
void tc_oiio_free(unsigned char*) __attribute__((weak));
}

namespace tc::cli {
namespace {

/// libtensorcast_oiio.so, loaded on first use: from $TENSORCAST_OIIO_MODULE, else beside the
/// executable, else where the build put it (or its code, where it is linked in).
std::expected<const OiioModule*, std::string> oiio_module() {
    static const std::expected<OiioModule, std::string> loaded =
        []() -> std::expected<OiioModule, std::string> {
        if (tc_oiio_write && tc_oiio_read && tc_oiio_free)
            return OiioModule{tc_oiio_write, tc_oiio_read, tc_oiio_free};
        std::vector<std::string> candidates;
        if (const char* env = std::getenv("TENSORCAST_OIIO_MODULE"); env && *env)
            candidates.emplace_back(env);
        std::error_code ec;
        const auto exe = std::filesystem::read_symlink("/proc/self/exe", ec);
        if (!ec)
            candidates.push_back((exe.parent_path() / "libtensorcast_oiio.so").string());
#ifdef TENSORCAST_OIIO_MODULE_BUILD_PATH
        candidates.emplace_back(TENSORCAST_OIIO_MODULE_BUILD_PATH);
#endif
        std::string tried;
        for (const std::string& c : candidates) {
            if (void* h = dlopen(c.c_str(), RTLD_NOW | RTLD_LOCAL)) {
                OiioModule m;
                m.write = reinterpret_cast<tc_oiio_write_fn>(dlsym(h, TC_OIIO_WRITE));
                m.read = reinterpret_cast<tc_oiio_read_fn>(dlsym(h, TC_OIIO_READ));
                m.free = reinterpret_cast<tc_oiio_free_fn>(dlsym(h, TC_OIIO_FREE));
                if (m.write && m.read && m.free)
                    return m;  // kept loaded for the process
                tried += fmt::format("\n  {}: not the tensorcast OpenImageIO module", c);
                dlclose(h);
                continue;
            }
            const char* why = dlerror();
            tried += fmt::format("\n  {}: {}", c, why ? why : "cannot be loaded");
        }
        return std::unexpected(fmt::format(
            "TIFF and OpenEXR files need OpenImageIO, through libtensorcast_oiio.so (built with "
            "tensorcast; TENSORCAST_OIIO_MODULE names it), which could not be loaded:{}",
            tried));
    }();
    if (!loaded)
        return std::unexpected(loaded.error());
    return &*loaded;
}

std::expected<void, std::string> write_bytes(std::span<const std::uint8_t> bytes,
                                             const std::string& path) {
    std::ofstream f(path, std::ios::binary);
    f.write(reinterpret_cast<const char*>(bytes.data()),
            static_cast<std::streamsize>(bytes.size()));
    f.close();
    if (!f)
        return std::unexpected(fmt::format("cannot write {}", path));
    return {};
}

}  // namespace

std::expected<void, std::string> write_image(const Image& image, const std::string& path) {
    auto format = format_for_path(path);
    if (!format)
        return std::unexpected(format.error());
    if (auto ok = make_parent(path); !ok)
        return ok;
    if (*format == FileFormat::png || *format == FileFormat::jpeg) {
        // tensorcast_codecs: PNG lossless (RGB when opaque), JPEG at quality 95, full chroma.
        EncodeOptions o;
        o.encoding =
            *format == FileFormat::png ? protocol::Encoding::png : protocol::Encoding::jpeg;
        o.jpeg_quality = 95;
        o.png_level = 6;
        auto bytes = encode_image(image, o);
        if (!bytes)
            return std::unexpected(fmt::format("cannot write {}: {}", path, bytes.error()));
        return write_bytes(*bytes, path);
    }
    auto oiio = oiio_module();
    if (!oiio)
        return std::unexpected(fmt::format("cannot write {}: {}", path, oiio.error()));
    bool opaque = true;
    for (std::size_t p = 3; p < image.rgba.size() && opaque; p += 4)
        opaque = image.rgba[p] == 255;
    const int channels = opaque ? 3 : 4;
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
    char error[512] = {};
    if ((*oiio)->write(data, image.width, image.height, channels,
                       *format == FileFormat::exr ? 1 : 0, path.c_str(), error, sizeof error) != 0)
        return std::unexpected(std::string(error));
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
    return write_bytes(payload, path);  // as it arrived
}

std::expected<Image, std::string> read_image(const std::string& path) {
    std::ifstream f(path, std::ios::binary);
    if (!f)
        return std::unexpected(fmt::format("cannot read {}", path));
    std::vector<std::uint8_t> head(8);
    f.read(reinterpret_cast<char*>(head.data()), static_cast<std::streamsize>(head.size()));
    head.resize(static_cast<std::size_t>(f.gcount()));
    if (sniff_image(head) != ImageFormat::other) {
        std::vector<std::uint8_t> bytes = head;
        bytes.insert(bytes.end(), std::istreambuf_iterator<char>(f), {});
        auto img = decode_image(bytes);
        if (!img)
            return std::unexpected(fmt::format("cannot read {}: {}", path, img.error()));
        return img;
    }
    auto oiio = oiio_module();
    if (!oiio)
        return std::unexpected(fmt::format("cannot read {}: {}", path, oiio.error()));
    unsigned char* rgba = nullptr;
    Image img;
    char error[512] = {};
    if ((*oiio)->read(path.c_str(), &rgba, &img.width, &img.height, error, sizeof error) != 0)
        return std::unexpected(std::string(error));
    img.rgba.assign(rgba, rgba + static_cast<std::size_t>(img.width) * img.height * 4);
    (*oiio)->free(rgba);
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
