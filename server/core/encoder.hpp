#pragma once
// In-memory image encoding through OpenImageIO.

#include <cstdint>
#include <expected>
#include <span>
#include <string>
#include <vector>

#include "core/image.hpp"
#include "tensorcast/protocol/messages.hpp"

namespace tc {

struct EncodeOptions {
    protocol::Encoding encoding = protocol::Encoding::png;
    int jpeg_quality = 90;  // 1..100; 4:4:4 (no chroma subsampling: colour is fibre direction)
};

std::expected<std::vector<std::uint8_t>, std::string> encode_image(const Image& image,
                                                                   const EncodeOptions& options);

/// Decodes PNG or JPEG bytes into RGBA (alpha 255 when the file has none).
std::expected<Image, std::string> decode_image(std::span<const std::uint8_t> bytes);

/// Writes an image file; the format follows the extension (OpenImageIO).
std::expected<void, std::string> write_image_file(const Image& image, const std::string& path);

}  // namespace tc
