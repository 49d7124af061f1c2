#pragma once
// A PNG writer of our own: signature, IHDR, IDAT, IEND around a zlib stream made by libdeflate
// (one thread) or by zlib over horizontal strips deflated in parallel (each strip a raw deflate
// stream ended by a full flush, the last one final; the Adler-32s combined). 8-bit RGBA with
// straight alpha, or RGB when asked and every alpha is 255. Thread-safe; its scratch buffers and
// compressors are per thread and reused. Every knob is here for the benchmark
// (tests/bench/encode_bench.cpp); encode_image uses the defaults it measured.

#include <cstdint>
#include <expected>
#include <string>
#include <vector>

#include "codec/image.hpp"

namespace tc::png {

/// The PNG row filter (one for every row), or adaptive: per row the filter whose output has the
/// smallest sum of absolute values as signed bytes (the PNG specification's heuristic).
enum class Filter { none, sub, up, average, paeth, adaptive };

enum class Deflater { libdeflate, zlib };

/// zlib's strategies (ignored by libdeflate).
enum class Strategy { standard, filtered, rle, huffman };

struct Params {
    Filter filter = Filter::up;
    Deflater deflater = Deflater::libdeflate;
    int level = 1;  // 0..9 (libdeflate takes up to 12)
    Strategy strategy = Strategy::standard;
    /// Strips deflated in parallel on that many threads (the caller's included); needs zlib
    /// (libdeflate always ends its stream with a final block, so its streams do not concatenate).
    int strips = 1;
    bool rgb_when_opaque = true;  // colour type 2 (RGB) when every alpha is 255
};

std::string_view to_string(Filter f);
std::string_view to_string(Deflater d);
std::string_view to_string(Strategy s);

/// Encodes the image as a PNG file in memory.
std::expected<std::vector<std::uint8_t>, std::string> encode(const Image& image,
                                                             const Params& params);

}  // namespace tc::png
