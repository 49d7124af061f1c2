#pragma once
// Move-only RAII owners of GL object names with an explicit empty state (name 0), so a class
// can hold GL members before any context exists. Default construction and destruction of an
// empty object never touch GL. Creating one (make_*) needs a current context.

#include <type_traits>
#include <utility>

#include "gl/gl.hpp"

namespace tc::gl {

template <class Traits>
class Object {
  public:
    constexpr Object() noexcept = default;
    /// Takes ownership of an existing name.
    constexpr explicit Object(GLuint name) noexcept : name_(name) {}
    Object(const Object&) = delete;
    Object& operator=(const Object&) = delete;
    constexpr Object(Object&& other) noexcept : name_(std::exchange(other.name_, 0)) {}
    Object& operator=(Object&& other) noexcept {
        if (this != &other) {
            reset();
            name_ = std::exchange(other.name_, 0);
        }
        return *this;
    }
    constexpr ~Object() { reset(); }

    constexpr GLuint name() const noexcept { return name_; }
    constexpr bool empty() const noexcept { return name_ == 0; }
    constexpr explicit operator bool() const noexcept { return name_ != 0; }
    /// Gives up ownership without deleting.
    constexpr GLuint release() noexcept { return std::exchange(name_, 0); }
    constexpr void reset() noexcept {
        if (name_ != 0) {
            Traits::destroy(name_);
            name_ = 0;
        }
    }

  private:
    GLuint name_ = 0;
};

struct TextureTraits {
    static void destroy(GLuint n) noexcept { glDeleteTextures(1, &n); }
};
struct BufferTraits {
    static void destroy(GLuint n) noexcept { glDeleteBuffers(1, &n); }
};
struct FramebufferTraits {
    static void destroy(GLuint n) noexcept { glDeleteFramebuffers(1, &n); }
};
struct RenderbufferTraits {
    static void destroy(GLuint n) noexcept { glDeleteRenderbuffers(1, &n); }
};
struct VertexArrayTraits {
    static void destroy(GLuint n) noexcept { glDeleteVertexArrays(1, &n); }
};
struct ShaderTraits {
    static void destroy(GLuint n) noexcept { glDeleteShader(n); }
};
struct ProgramTraits {
    static void destroy(GLuint n) noexcept { glDeleteProgram(n); }
};
struct QueryTraits {
    static void destroy(GLuint n) noexcept { glDeleteQueries(1, &n); }
};

using Texture = Object<TextureTraits>;
using Buffer = Object<BufferTraits>;
using Framebuffer = Object<FramebufferTraits>;
using Renderbuffer = Object<RenderbufferTraits>;
using VertexArray = Object<VertexArrayTraits>;
using Shader = Object<ShaderTraits>;
using Program = Object<ProgramTraits>;
using Query = Object<QueryTraits>;

inline Texture make_texture(GLenum target) {
    GLuint n = 0;
    glCreateTextures(target, 1, &n);
    return Texture(n);
}
inline Buffer make_buffer() {
    GLuint n = 0;
    glCreateBuffers(1, &n);
    return Buffer(n);
}
inline Framebuffer make_framebuffer() {
    GLuint n = 0;
    glCreateFramebuffers(1, &n);
    return Framebuffer(n);
}
inline Renderbuffer make_renderbuffer() {
    GLuint n = 0;
    glCreateRenderbuffers(1, &n);
    return Renderbuffer(n);
}
inline VertexArray make_vertex_array() {
    GLuint n = 0;
    glCreateVertexArrays(1, &n);
    return VertexArray(n);
}
inline Shader make_shader(GLenum type) {
    return Shader(glCreateShader(type));
}
inline Program make_program() {
    return Program(glCreateProgram());
}

// The contracts, checked at compile time for every wrapper.
template <class T>
constexpr bool kIsGlOwner =
    std::is_nothrow_default_constructible_v<T> && !std::is_copy_constructible_v<T> &&
    !std::is_copy_assignable_v<T> && std::is_nothrow_move_constructible_v<T> &&
    std::is_nothrow_move_assignable_v<T> && std::is_nothrow_destructible_v<T> &&
    sizeof(T) == sizeof(GLuint);
static_assert(kIsGlOwner<Texture> && kIsGlOwner<Buffer> && kIsGlOwner<Framebuffer> &&
              kIsGlOwner<Renderbuffer> && kIsGlOwner<VertexArray> && kIsGlOwner<Shader> &&
              kIsGlOwner<Program> && kIsGlOwner<Query>);
static_assert(!std::is_convertible_v<Texture, GLuint>, "no silent decay to a raw name");
static_assert(!std::is_convertible_v<GLuint, Texture>, "adopting a name must be explicit");
static_assert(!std::is_assignable_v<Texture&, Buffer>, "distinct object kinds do not mix");

}  // namespace tc::gl
