#pragma once
// Compiling and linking shader programs from the embedded library; compile errors are reported
// with the original file names and lines.

#include <expected>
#include <span>
#include <string>
#include <string_view>

#include "core/shader_source.hpp"
#include "gl/objects.hpp"

namespace tc::gl {

std::expected<Program, std::string> build_program(const ShaderLibrary& library,
                                                  std::string_view vertex,
                                                  std::string_view fragment,
                                                  std::span<const ShaderDefine> defines = {});

/// Compiles one stage; exposed so tests can check error mapping against the real driver.
std::expected<Shader, std::string> compile_shader(GLenum stage, const AssembledShader& source);

}  // namespace tc::gl
