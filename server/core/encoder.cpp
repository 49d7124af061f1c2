#include "core/encoder.hpp"
#include "core/jpeg_turbo.hpp"

#include <fmt/format.h>

#include <algorithm>

#include <OpenImageIO/filesystem.h>
#include <OpenImageIO/imageio.h>

namespace tc {

namespace {

// Chosen by tests/bench/encode_bench (tests/bench/results/encode.txt).
constexpr png::Filter kPngFilter = png::Filter::average;
constexpr int kAutoPngThreads = 1;

std::expected<std::vector<std::uint8_t>, std::string> encode_oiio(const Image& image,
                                                                  const EncodeOptions& options) {
    const bool jpeg = options.encoding == protocol::Encoding::jpeg;
    const char* fake_name = jpeg ? "frame.jpg" : "frame.png";
    std::vector<unsigned char> bytes;
    OIIO::Filesystem::IOVecOutput proxy(bytes);
    auto out = OIIO::ImageOutput::create(fake_name, &proxy);
    if (!out) {
        return std::unexpected(
            fmt::format("encode: no {} writer: {}", fake_name, OIIO::geterror()));
    }
    // JPEG has no alpha: send RGB, the alpha of a frame is always opaque over the background.
    const int channels = jpeg ? 3 : 4;
    OIIO::ImageSpec spec(image.width, image.height, channels, OIIO::TypeDesc::UINT8);
    // Our pixels have straight alpha: OpenImageIO must not un-premultiply them.
    spec.attribute("oiio:UnassociatedAlpha", 1);
    if (jpeg) {
        spec.attribute("Compression", fmt::format("jpeg:{}", options.jpeg_quality));
        spec.attribute("jpeg:subsampling",
                       options.subsampling == Subsampling::s420 ? "4:2:0" : "4:4:4");
    } else {
        spec.attribute("png:compressionLevel", options.png_level);
    }
    if (!out->open(fake_name, spec)) {
        return std::unexpected(fmt::format("encode: {}", out->geterror()));
    }
    const OIIO::stride_t xstride = 4;  // read RGB out of RGBA for JPEG
    if (!out->write_image(OIIO::TypeDesc::UINT8, image.rgba.data(), xstride,
                          static_cast<OIIO::stride_t>(image.width) * 4)) {
        return std::unexpected(fmt::format("encode: {}", out->geterror()));
    }
    if (!out->close()) {
        return std::unexpected(fmt::format("encode: {}", out->geterror()));
    }
    return std::vector<std::uint8_t>(bytes.begin(), bytes.end());
}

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

std::expected<std::vector<std::uint8_t>, std::string> encode_image(const Image& image,
                                                                   const EncodeOptions& options) {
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
    if (options.backend == EncoderBackend::oiio)
        return encode_oiio(image, options);
    if (jpeg)
        return turbo::encode_jpeg(image, options.jpeg_quality, options.subsampling);
    return png::encode(image, png_params(options));
}

std::expected<Image, std::string> decode_image(std::span<const std::uint8_t> bytes) {
    OIIO::Filesystem::IOMemReader proxy(bytes.data(), bytes.size());
    const bool png = bytes.size() >= 8 && bytes[0] == 0x89 && bytes[1] == 'P';
    const char* fake_name = png ? "frame.png" : "frame.jpg";
    // Create the reader for the known format (never probe others on an in-memory proxy),
    // then open it with the proxy and keep straight alpha as stored.
    auto in = OIIO::ImageInput::create(png ? "png" : "jpeg");
    if (!in) {
        return std::unexpected(fmt::format("decode: {}", OIIO::geterror()));
    }
    OIIO::ImageSpec config;
    config.attribute("oiio:UnassociatedAlpha", 1);
    OIIO::Filesystem::IOProxy* proxy_ptr = &proxy;  // a PTR attribute copies the pointer value
    config.attribute("oiio:ioproxy", OIIO::TypeDesc::PTR, &proxy_ptr);
    OIIO::ImageSpec opened;
    if (!in->open(fake_name, opened, config)) {
        return std::unexpected(fmt::format("decode: {}", in->geterror()));
    }
    const OIIO::ImageSpec& spec = in->spec();
    if (spec.nchannels < 3 || spec.nchannels > 4) {
        return std::unexpected(fmt::format("decode: {} channels", spec.nchannels));
    }
    Image img;
    img.width = spec.width;
    img.height = spec.height;
    img.rgba.assign(static_cast<std::size_t>(spec.width) * spec.height * 4, 255);
    if (!in->read_image(0, 0, 0, spec.nchannels, OIIO::TypeDesc::UINT8, img.rgba.data(), 4)) {
        return std::unexpected(fmt::format("decode: {}", in->geterror()));
    }
    return img;
}

std::expected<void, std::string> write_image_file(const Image& image, const std::string& path) {
    auto out = OIIO::ImageOutput::create(path);
    if (!out) {
        return std::unexpected(fmt::format("cannot write {}: {}", path, OIIO::geterror()));
    }
    OIIO::ImageSpec spec(image.width, image.height, 4, OIIO::TypeDesc::UINT8);
    spec.attribute("oiio:UnassociatedAlpha", 1);
    if (!out->open(path, spec) || !out->write_image(OIIO::TypeDesc::UINT8, image.rgba.data()) ||
        !out->close()) {
        return std::unexpected(fmt::format("cannot write {}: {}", path, out->geterror()));
    }
    return {};
}

}  // namespace tc
