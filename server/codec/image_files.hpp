#pragma once
// What of images needs OpenImageIO on the server's side: its encoders, for comparison with
// encode_image in the tests and benchmarks (EncoderBackend::oiio), and image files. The frame
// codecs themselves are in codec/encoder.hpp (tensorcast_codecs, no OpenImageIO).

#include <cstdint>
#include <expected>
#include <string>
#include <vector>

#include "codec/encoder.hpp"
#include "codec/image.hpp"

namespace tc {

/// encode_image for the fast backend; OpenImageIO's JPEG and PNG writers for the oiio one.
std::expected<std::vector<std::uint8_t>, std::string> encode_any(const Image& image,
                                                                 const EncodeOptions& options);

/// Writes an image file; the format follows the extension (OpenImageIO).
std::expected<void, std::string> write_image_file(const Image& image, const std::string& path);

}  // namespace tc
