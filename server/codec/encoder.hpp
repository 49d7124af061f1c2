#pragma once
// In-memory frame encoding and decoding (library tensorcast_codecs, which the client links
// too): JPEG through libjpeg-turbo (TurboJPEG), PNG through the project's own PNG writer
// (codec/png_writer.hpp) and libpng to decode. No OpenImageIO here: its encoders, for
// comparison (EncoderBackend::oiio), and image files are in codec/image_files.hpp
// (tensorcast_core). Every function is thread-safe.

#include <cstdint>
#include <expected>
#include <span>
#include <string>
#include <vector>

#include "codec/image.hpp"
#include "codec/png_writer.hpp"
#include "tensorcast/protocol/messages.hpp"

namespace tc {

/// JPEG chroma subsampling. Colour encodes fibre direction, so the default keeps full chroma
/// (4:4:4); 4:2:0 (chroma at half resolution both ways) is an explicit, lossy-in-colour choice.
enum class Subsampling { s444, s420 };

/// fast: TurboJPEG for JPEG, codec/png_writer for PNG. oiio: OpenImageIO (libjpeg / libpng),
/// through encode_any (codec/image_files.hpp) only.
enum class EncoderBackend { fast, oiio };

struct EncodeOptions {
    protocol::Encoding encoding = protocol::Encoding::png;
    int jpeg_quality = 90;  // 1..100
    Subsampling subsampling = Subsampling::s444;
    EncoderBackend backend = EncoderBackend::fast;
    /// PNG deflate level, 0 (stored) .. 9. The fast backend deflates with libdeflate at this
    /// level after the `average` row filter (zlib when png_threads > 1). Level 1, by
    /// tests/bench/encode_bench (results/encode.txt): on rendered 512x512 and 1024x768 frames it
    /// costs 2.6-3.3x the TurboJPEG q95 4:4:4 time (the aim: at most 4x; OpenImageIO's PNG
    /// 13-28x) for files no larger than OpenImageIO's; levels 2..6 cost up to 2.8x as much for
    /// at most 11 % fewer bytes (none on the real scan).
    int png_level = 1;
    /// Threads of one PNG encode: 0 = auto (1), n > 1 = n horizontal strips deflated at once by
    /// zlib (libdeflate's streams cannot be concatenated), a few % larger and slower per frame
    /// than libdeflate on one thread. Auto is 1: the encoder pool's threads already share the
    /// cores, and with them busy the strips only add work (encode.txt, busy pool).
    int png_threads = 0;
};

/// Encodes an RGBA frame. JPEG drops alpha (frames are opaque). PNG is lossless: RGB when every
/// alpha is 255 (decoders give alpha 255 back), RGBA with straight alpha otherwise. The fast
/// backend only (EncoderBackend::oiio is an error here: encode_any has it).
std::expected<std::vector<std::uint8_t>, std::string> encode_image(const Image& image,
                                                                   const EncodeOptions& options);

/// What encode_image refuses: an empty or inconsistent image, options out of range.
std::expected<void, std::string> check_encode(const Image& image, const EncodeOptions& options);

/// The PNG writer's parameters that encode_image uses for `options` (fast backend).
png::Params png_params(const EncodeOptions& options);

/// What the first bytes of an encoded image say it is (the PNG signature, JPEG's SOI marker).
enum class ImageFormat { png, jpeg, other };
ImageFormat sniff_image(std::span<const std::uint8_t> bytes);

/// Decodes PNG (libpng) or JPEG (TurboJPEG) bytes into RGBA with straight alpha (255 when the
/// file has none).
std::expected<Image, std::string> decode_image(std::span<const std::uint8_t> bytes);

}  // namespace tc
