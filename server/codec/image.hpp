#pragma once

#include <algorithm>
#include <cstdint>
#include <vector>

namespace tc {

/// 8-bit RGBA, rows from the top, tightly packed.
struct Image {
    int width = 0;
    int height = 0;
    std::vector<std::uint8_t> rgba;

    const std::uint8_t* pixel(int x, int y) const {
        return &rgba[(static_cast<std::size_t>(y) * static_cast<std::size_t>(width) +
                      static_cast<std::size_t>(x)) *
                     4];
    }
};

/// Half the size in each direction (rounded up), each pixel the mean of its 2x2 block (edge
/// blocks of an odd size repeat their last row or column), rounded to nearest.
inline Image downsample_half(const Image& in) {
    Image out;
    out.width = (in.width + 1) / 2;
    out.height = (in.height + 1) / 2;
    out.rgba.resize(static_cast<std::size_t>(out.width) * static_cast<std::size_t>(out.height) * 4);
    std::uint8_t* o = out.rgba.data();
    for (int y = 0; y < out.height; ++y) {
        const int y0 = 2 * y, y1 = std::min(2 * y + 1, in.height - 1);
        for (int x = 0; x < out.width; ++x) {
            const int x0 = 2 * x, x1 = std::min(2 * x + 1, in.width - 1);
            const std::uint8_t* p[4] = {in.pixel(x0, y0), in.pixel(x1, y0), in.pixel(x0, y1),
                                        in.pixel(x1, y1)};
            for (int c = 0; c < 4; ++c)
                *o++ = static_cast<std::uint8_t>((p[0][c] + p[1][c] + p[2][c] + p[3][c] + 2) / 4);
        }
    }
    return out;
}

}  // namespace tc
