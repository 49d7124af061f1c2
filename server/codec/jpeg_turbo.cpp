#include "codec/jpeg_turbo.hpp"

#include <fmt/format.h>
#include <turbojpeg.h>

#include <climits>

namespace tc::turbo {
namespace {

/// The calling thread's compressor and its output buffer (tjBufSize of the largest frame so
/// far, so TurboJPEG never reallocates it: TJFLAG_NOREALLOC).
struct Compressor {
    tjhandle handle = nullptr;
    unsigned char* buffer = nullptr;
    unsigned long capacity = 0;
    Compressor() = default;
    Compressor(const Compressor&) = delete;
    Compressor& operator=(const Compressor&) = delete;
    ~Compressor() {
        if (buffer)
            tjFree(buffer);
        if (handle)
            tjDestroy(handle);
    }
};

}  // namespace

std::expected<std::vector<std::uint8_t>, std::string> encode_jpeg(const Image& image, int quality,
                                                                  Subsampling subsampling) {
    if (image.width <= 0 || image.height <= 0 || image.width > INT_MAX / 4 ||
        image.rgba.size() != static_cast<std::size_t>(image.width) * image.height * 4)
        return std::unexpected(std::string("jpeg: image is empty or its size is inconsistent"));
    if (quality < 1 || quality > 100)
        return std::unexpected(fmt::format("jpeg: quality {} is outside [1, 100]", quality));
    thread_local Compressor c;
    if (!c.handle) {
        c.handle = tjInitCompress();
        if (!c.handle)
            return std::unexpected(
                fmt::format("jpeg: tjInitCompress: {}", tjGetErrorStr2(nullptr)));
    }
    const int samp = subsampling == Subsampling::s420 ? TJSAMP_420 : TJSAMP_444;
    const unsigned long need = tjBufSize(image.width, image.height, samp);
    if (need == static_cast<unsigned long>(-1))
        return std::unexpected(fmt::format("jpeg: tjBufSize: {}", tjGetErrorStr2(nullptr)));
    if (need > static_cast<unsigned long>(INT_MAX))  // tjAlloc takes an int
        return std::unexpected(std::string("jpeg: the frame is too large"));
    if (need > c.capacity) {
        if (c.buffer)
            tjFree(c.buffer);
        c.capacity = 0;
        c.buffer = tjAlloc(static_cast<int>(need));
        if (!c.buffer)
            return std::unexpected(std::string("jpeg: out of memory"));
        c.capacity = need;
    }
    unsigned long size = c.capacity;
    if (tjCompress2(c.handle, image.rgba.data(), image.width, image.width * 4, image.height,
                    TJPF_RGBX, &c.buffer, &size, samp, quality, TJFLAG_NOREALLOC) != 0)
        return std::unexpected(fmt::format("jpeg: {}", tjGetErrorStr2(c.handle)));
    return std::vector<std::uint8_t>(c.buffer, c.buffer + size);
}

}  // namespace tc::turbo
