#pragma once
// JPEG through libjpeg-turbo's TurboJPEG API, straight from the RGBA pixels (alpha ignored).
// Thread-safe: one compressor handle and one output buffer per thread, freed at thread exit.

#include <cstdint>
#include <expected>
#include <string>
#include <vector>

#include "codec/encoder.hpp"
#include "codec/image.hpp"

namespace tc::turbo {

std::expected<std::vector<std::uint8_t>, std::string> encode_jpeg(const Image& image, int quality,
                                                                  Subsampling subsampling);

}  // namespace tc::turbo
