#include "codec/image_files.hpp"

#include <fmt/format.h>

#include <OpenImageIO/filesystem.h>
#include <OpenImageIO/imageio.h>

namespace tc {
namespace {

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

std::expected<std::vector<std::uint8_t>, std::string> encode_any(const Image& image,
                                                                 const EncodeOptions& options) {
    if (options.backend != EncoderBackend::oiio)
        return encode_image(image, options);
    if (auto ok = check_encode(image, options); !ok)
        return std::unexpected(ok.error());
    return encode_oiio(image, options);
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
