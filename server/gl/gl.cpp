#include "gl/gl.hpp"

#include <fmt/format.h>

namespace tc::gl {

std::expected<void, std::string> check(const char* what) {
    std::string errors;
    for (int i = 0; i < 16; ++i) {
        const GLenum e = glGetError();
        if (e == GL_NO_ERROR)
            break;
        errors += fmt::format("{}0x{:04x}", errors.empty() ? "" : ", ", e);
    }
    if (errors.empty())
        return {};
    return std::unexpected(fmt::format("GL error after {}: {}", what, errors));
}

}  // namespace tc::gl
