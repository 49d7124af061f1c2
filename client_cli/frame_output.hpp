#pragma once
// Frames to files: numbered names for sequences, saving in the format the extension names (PNG
// and JPEG through tensorcast_codecs, TIFF and OpenEXR through OpenImageIO in a module loaded on
// first use: oiio_module.hpp), and image statistics and comparisons for the script's
// expectations.

#include <array>
#include <cstdint>
#include <expected>
#include <span>
#include <string>
#include <string_view>

#include "codec/image.hpp"
#include "tensorcast/protocol/messages.hpp"

namespace tc::cli {

/// The file of frame `n` of a sequence: the pattern's one printf-style number directive
/// (`%d`, `%04d`, ...) replaced by n, `%%` by `%`. A pattern without a directive gets `_%06d`
/// before its extension ("shot.png" -> "shot_000007.png"). Errors for any other directive or
/// more than one number.
std::expected<std::string, std::string> numbered_path(std::string_view pattern, std::uint64_t n);

enum class FileFormat { png, jpeg, tiff, exr };
/// By extension, case-insensitive: .png, .jpg/.jpeg, .tif/.tiff, .exr.
std::expected<FileFormat, std::string> format_for_path(const std::string& path);
std::string_view to_string(FileFormat f);

/// Writes an encoded frame payload to `path`: as sent when the file's format is the payload's
/// encoding, else decoded and written as write_image does. Creates missing parent folders.
std::expected<void, std::string> save_frame(std::span<const std::uint8_t> payload,
                                            protocol::Encoding encoding, const std::string& path);
/// Writes a decoded image (RGB when every alpha is 255, else RGBA; JPEG always RGB, quality 95,
/// 4:4:4). TIFF and OpenEXR need the OpenImageIO module (an error names where it was looked for).
std::expected<void, std::string> write_image(const Image& image, const std::string& path);
/// Reads an image file as 8-bit RGBA: PNG and JPEG directly, any other format OpenImageIO reads
/// through the module.
std::expected<Image, std::string> read_image(const std::string& path);

struct ImageStats {
    double mean = 0.0;                 // of R, G and B over every pixel, 0..255
    std::array<double, 3> mean_rgb{};  // per channel
    double lit = 0.0;                  // fraction of pixels with R + G + B > 30
};
ImageStats image_stats(const Image& image);

struct ImageDiff {
    int max_abs = 0;    // largest difference of one channel (R, G, B), 0..255
    double rmse = 0.0;  // over the R, G, B values
    double psnr = 0.0;  // dB, peak 255; infinity when identical
};
/// Compares R, G, B (alpha ignored); the images must have the same size.
std::expected<ImageDiff, std::string> compare_images(const Image& a, const Image& b);

}  // namespace tc::cli
