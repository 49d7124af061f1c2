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

}  // namespace tc
