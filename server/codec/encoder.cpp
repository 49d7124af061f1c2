#include "codec/encoder.hpp"
#include "codec/jpeg_turbo.hpp"

#include <fmt/format.h>

#include <algorithm>

#include <png.h>
#include <turbojpeg.h>

#include <memory>

namespace tc {

namespace {

// Chosen by tests/bench/encode_bench (tests/bench/results/encode.txt).
constexpr png::Filter kPngFilter = png::Filter::average;
constexpr int kAutoPngThreads = 1;

}  // namespace

png::Params png_params(const EncodeOptions& options) {
    png::Params p;
    const int threads = options.png_threads == 0 ? kAutoPngThreads : options.png_threads;
    p.strips = std::max(threads, 1);  // encode_image rejects negative counts
    p.deflater = p.strips > 1 ? png::Deflater::zlib : png::Deflater::libdeflate;
    p.level = options.png_level;
    p.filter = kPngFilter;
    return p;
}

std::expected<void, std::string> check_encode(const Image& image, const EncodeOptions& options) {
    if (image.width <= 0 || image.height <= 0 ||
        image.rgba.size() != static_cast<std::size_t>(image.width) * image.height * 4) {
        return std::unexpected("encode: image is empty or its size is inconsistent");
    }
    const bool jpeg = options.encoding == protocol::Encoding::jpeg;
    if (jpeg && (options.jpeg_quality < 1 || options.jpeg_quality > 100))
        return std::unexpected(
            fmt::format("encode: JPEG quality {} is outside [1, 100]", options.jpeg_quality));
    if (!jpeg && (options.png_level < 0 || options.png_level > 9))
        return std::unexpected(
            fmt::format("encode: PNG level {} is outside [0, 9]", options.png_level));
    if (!jpeg && options.png_threads < 0)
        return std::unexpected(
            fmt::format("encode: PNG threads {} is negative", options.png_threads));
    return {};
}

std::expected<std::vector<std::uint8_t>, std::string> encode_image(const Image& image,
                                                                   const EncodeOptions& options) {
    if (auto ok = check_encode(image, options); !ok)
        return std::unexpected(ok.error());
    const bool jpeg = options.encoding == protocol::Encoding::jpeg;
    if (options.backend == EncoderBackend::oiio)
        return std::unexpected("encode: the OpenImageIO backend is encode_any's (tensorcast_core)");
    if (jpeg)
        return turbo::encode_jpeg(image, options.jpeg_quality, options.subsampling);
    return png::encode(image, png_params(options));
}

ImageFormat sniff_image(std::span<const std::uint8_t> bytes) {
    if (bytes.size() >= 8 && png_sig_cmp(bytes.data(), 0, 8) == 0)
        return ImageFormat::png;
    if (bytes.size() >= 3 && bytes[0] == 0xFF && bytes[1] == 0xD8 && bytes[2] == 0xFF)
        return ImageFormat::jpeg;
    return ImageFormat::other;
}

std::expected<Image, std::string> decode_image(std::span<const std::uint8_t> bytes) {
    const ImageFormat format = sniff_image(bytes);
    if (format == ImageFormat::png) {
        png_image png{};
        png.version = PNG_IMAGE_VERSION;
        if (!png_image_begin_read_from_memory(&png, bytes.data(), bytes.size()))
            return std::unexpected(fmt::format("decode: PNG: {}", png.message));
        // 8-bit sRGB RGBA: straight alpha (the simplified API premultiplies only linear output).
        png.format = PNG_FORMAT_RGBA;
        Image img;
        img.width = static_cast<int>(png.width);
        img.height = static_cast<int>(png.height);
        if (png.width == 0 || png.height == 0 || png.width > 1u << 15 || png.height > 1u << 15) {
            png_image_free(&png);
            return std::unexpected(
                fmt::format("decode: PNG of {}x{} pixels is refused", png.width, png.height));
        }
        img.rgba.resize(PNG_IMAGE_SIZE(png));
        if (!png_image_finish_read(&png, nullptr, img.rgba.data(), 0, nullptr)) {
            const std::string message = png.message;
            png_image_free(&png);
            return std::unexpected(fmt::format("decode: PNG: {}", message));
        }
        return img;
    }
    if (format != ImageFormat::jpeg)
        return std::unexpected("decode: neither PNG nor JPEG");
    const std::unique_ptr<void, int (*)(tjhandle)> tj(tjInitDecompress(), tjDestroy);
    if (!tj)
        return std::unexpected(fmt::format("decode: JPEG: {}", tjGetErrorStr2(nullptr)));
    int width = 0, height = 0, subsampling = 0, colourspace = 0;
    if (tjDecompressHeader3(tj.get(), bytes.data(), static_cast<unsigned long>(bytes.size()),
                            &width, &height, &subsampling, &colourspace) != 0)
        return std::unexpected(fmt::format("decode: JPEG: {}", tjGetErrorStr2(tj.get())));
    if (width <= 0 || height <= 0 || width > 1 << 15 || height > 1 << 15)
        return std::unexpected(
            fmt::format("decode: JPEG of {}x{} pixels is refused", width, height));
    Image img;
    img.width = width;
    img.height = height;
    img.rgba.resize(static_cast<std::size_t>(width) * static_cast<std::size_t>(height) * 4);
    // TJPF_RGBA: the alpha bytes are 255.
    if (tjDecompress2(tj.get(), bytes.data(), static_cast<unsigned long>(bytes.size()),
                      img.rgba.data(), width, 0, height, TJPF_RGBA, TJFLAG_ACCURATEDCT) != 0)
        return std::unexpected(fmt::format("decode: JPEG: {}", tjGetErrorStr2(tj.get())));
    return img;
}

}  // namespace tc
