#include "gl/program.hpp"

#include <algorithm>
#include <vector>

#include <fmt/format.h>

namespace tc::gl {
namespace {

/// The info log of a shader or program (glGetShaderiv/glGetShaderInfoLog or the program pair).
template <auto GetIv, auto GetLog>
std::string info_log(GLuint object) {
    GLint len = 0;
    GetIv(object, GL_INFO_LOG_LENGTH, &len);
    std::string log(static_cast<size_t>(std::max(len, 1)), '\0');
    GetLog(object, len, nullptr, log.data());
    while (!log.empty() && (log.back() == '\0' || log.back() == '\n'))
        log.pop_back();
    return log;
}

std::string shader_log(GLuint s) {
    return info_log<glGetShaderiv, glGetShaderInfoLog>(s);
}
std::string program_log(GLuint p) {
    return info_log<glGetProgramiv, glGetProgramInfoLog>(p);
}

}  // namespace

std::expected<Shader, std::string> compile_shader(GLenum stage, const AssembledShader& source) {
    Shader s = make_shader(stage);
    if (!s)
        return std::unexpected("glCreateShader failed");
    const char* text = source.source.c_str();
    const GLint length = static_cast<GLint>(source.source.size());
    glShaderSource(s.name(), 1, &text, &length);
    glCompileShader(s.name());
    GLint ok = GL_FALSE;
    glGetShaderiv(s.name(), GL_COMPILE_STATUS, &ok);
    if (ok != GL_TRUE) {
        return std::unexpected(source.map_log(shader_log(s.name())));
    }
    return s;
}

std::expected<Program, std::string> build_program(const ShaderLibrary& library,
                                                  std::string_view vertex,
                                                  std::string_view fragment,
                                                  std::span<const ShaderDefine> defines) {
    std::vector<Shader> stages;
    for (auto [name, stage] : {std::pair{vertex, GLenum{GL_VERTEX_SHADER}},
                               std::pair{fragment, GLenum{GL_FRAGMENT_SHADER}}}) {
        auto src = assemble_shader(library, name, defines);
        if (!src)
            return std::unexpected(src.error());
        auto shader = compile_shader(stage, *src);
        if (!shader) {
            return std::unexpected(fmt::format("compiling {} failed:\n{}", name, shader.error()));
        }
        stages.push_back(std::move(*shader));
    }
    Program p = make_program();
    for (const auto& s : stages)
        glAttachShader(p.name(), s.name());
    glLinkProgram(p.name());
    GLint ok = GL_FALSE;
    glGetProgramiv(p.name(), GL_LINK_STATUS, &ok);
    for (const auto& s : stages)
        glDetachShader(p.name(), s.name());
    if (ok != GL_TRUE) {
        return std::unexpected(
            fmt::format("linking {} + {} failed:\n{}", vertex, fragment, program_log(p.name())));
    }
    if (auto e = check("build_program"); !e)
        return std::unexpected(e.error());
    return p;
}

}  // namespace tc::gl
