// libtensorcast_oiio.so: OpenImageIO for the client's TIFF and OpenEXR files (oiio_module.hpp).
#include "oiio_module.hpp"

#include <OpenImageIO/imageio.h>

#include <algorithm>
#include <cstdlib>
#include <cstring>
#include <string>
#include <vector>

namespace {

int fail(char* error, std::size_t size, const std::string& message) {
    if (error && size > 0) {
        const std::size_t n = std::min(size - 1, message.size());
        std::memcpy(error, message.data(), n);
        error[n] = '\0';
    }
    return -1;
}

}  // namespace

extern "C" __attribute__((visibility("default"))) int tc_oiio_write(const unsigned char* pixels,
                                                                    int width, int height,
                                                                    int channels, int half,
                                                                    const char* path, char* error,
                                                                    std::size_t error_size) {
    try {
        auto out = OIIO::ImageOutput::create(path);
        if (!out)
            return fail(error, error_size,
                        std::string("cannot write ") + path + ": " + OIIO::geterror());
        OIIO::ImageSpec spec(width, height, channels,
                             half ? OIIO::TypeDesc::HALF : OIIO::TypeDesc::UINT8);
        if (channels == 4) {
            spec.alpha_channel = 3;
            spec.attribute("oiio:UnassociatedAlpha", 1);
        }
        if (half) {
            // 8-bit sRGB-encoded levels stored as 0..1 values (not linearised).
            spec.attribute("oiio:ColorSpace", "sRGB");
        }
        if (!out->open(path, spec) || !out->write_image(OIIO::TypeDesc::UINT8, pixels) ||
            !out->close())
            return fail(error, error_size,
                        std::string("cannot write ") + path + ": " + out->geterror());
        return 0;
    } catch (const std::exception& e) {
        return fail(error, error_size, std::string("cannot write ") + path + ": " + e.what());
    }
}

extern "C" __attribute__((visibility("default"))) int tc_oiio_read(const char* path,
                                                                   unsigned char** rgba, int* width,
                                                                   int* height, char* error,
                                                                   std::size_t error_size) {
    try {
        auto in = OIIO::ImageInput::open(path);
        if (!in)
            return fail(error, error_size,
                        std::string("cannot read ") + path + ": " + OIIO::geterror());
        const OIIO::ImageSpec& spec = in->spec();
        if (spec.nchannels < 1 || spec.width < 1 || spec.height < 1)
            return fail(error, error_size, std::string(path) + ": no pixels");
        const int nc = std::min(spec.nchannels, 4);
        const std::size_t pixels = static_cast<std::size_t>(spec.width) * spec.height;
        std::vector<unsigned char> raw(pixels * static_cast<std::size_t>(nc));
        if (!in->read_image(0, 0, 0, nc, OIIO::TypeDesc::UINT8, raw.data()))
            return fail(error, error_size,
                        std::string("cannot read ") + path + ": " + in->geterror());
        auto* out = static_cast<unsigned char*>(std::malloc(pixels * 4));
        if (!out)
            return fail(error, error_size, std::string(path) + ": out of memory");
        std::memset(out, 255, pixels * 4);
        for (std::size_t p = 0, q = 0; q < raw.size(); p += 4, q += static_cast<std::size_t>(nc)) {
            if (nc < 3) {
                out[p] = out[p + 1] = out[p + 2] = raw[q];
                if (nc == 2)
                    out[p + 3] = raw[q + 1];
            } else {
                for (int c = 0; c < nc; ++c)
                    out[p + static_cast<std::size_t>(c)] = raw[q + static_cast<std::size_t>(c)];
            }
        }
        *rgba = out;
        *width = spec.width;
        *height = spec.height;
        return 0;
    } catch (const std::exception& e) {
        return fail(error, error_size, std::string("cannot read ") + path + ": " + e.what());
    }
}

extern "C" __attribute__((visibility("default"))) void tc_oiio_free(unsigned char* rgba) {
    std::free(rgba);
}
