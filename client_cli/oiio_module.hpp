#pragma once
// The client's OpenImageIO module (libtensorcast_oiio.so), loaded with dlopen only when a TIFF or
// OpenEXR file is written or a file other than PNG or JPEG is read: OpenImageIO brings about 260
// shared libraries, which every start of `tensorcast` would otherwise load. PNG and JPEG go
// through tensorcast_codecs (TurboJPEG, libpng). A C interface, so the module and the binary
// share no C++ types.

#include <cstddef>

extern "C" {

/// The entry points' names, looked up with dlsym.
#define TC_OIIO_WRITE "tc_oiio_write"
#define TC_OIIO_READ "tc_oiio_read"
#define TC_OIIO_FREE "tc_oiio_free"

/// Writes `pixels` (`channels` 3 or 4, 8 bits each, rows top first) to `path` in the format its
/// extension names; `half`: as 16-bit floats (OpenEXR), the 8-bit levels over 255. Returns 0, or
/// -1 with a message in `error`.
using tc_oiio_write_fn = int (*)(const unsigned char* pixels, int width, int height, int channels,
                                 int half, const char* path, char* error, std::size_t error_size);
/// Reads `path` as 8-bit RGBA (grey replicated, alpha 255 where the file has none) into a buffer
/// that tc_oiio_free releases. Returns 0, or -1 with a message in `error`.
using tc_oiio_read_fn = int (*)(const char* path, unsigned char** rgba, int* width, int* height,
                                char* error, std::size_t error_size);
using tc_oiio_free_fn = void (*)(unsigned char* rgba);
}
