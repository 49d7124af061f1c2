#include "gl/probe.hpp"

#include <chrono>
#include <vector>

#include <fmt/format.h>

#include "gl/program.hpp"
#include "raycast/shader_source.hpp"

namespace tc::gl {

std::expected<EigenProbe, std::string> EigenProbe::create(ProbeSolver solver) {
    std::vector<ShaderDefine> defines;
    if (solver == ProbeSolver::hasan)
        defines.push_back({"PROBE_HASAN", ""});
    auto src = assemble_shader(ShaderLibrary::embedded(), "probe_eigen.comp", defines);
    if (!src)
        return std::unexpected(src.error());
    auto shader = compile_shader(GL_COMPUTE_SHADER, *src);
    if (!shader)
        return std::unexpected("compiling probe_eigen.comp failed:\n" + shader.error());
    EigenProbe p;
    p.program_ = make_program();
    glAttachShader(p.program_.name(), shader->name());
    glLinkProgram(p.program_.name());
    GLint ok = GL_FALSE;
    glGetProgramiv(p.program_.name(), GL_LINK_STATUS, &ok);
    glDetachShader(p.program_.name(), shader->name());
    if (ok != GL_TRUE)
        return std::unexpected("linking probe_eigen.comp failed");
    p.count_location_ = glGetUniformLocation(p.program_.name(), "u_count");
    if (auto e = check("EigenProbe::create"); !e)
        return std::unexpected(e.error());
    return p;
}

std::expected<std::vector<ProbeResult>, std::string> EigenProbe::run(
    const std::vector<Tensor6<float>>& tensors, double* gpu_ms) const {
    const auto n = static_cast<GLuint>(tensors.size());
    if (n == 0)
        return std::vector<ProbeResult>{};
    std::vector<float> in(static_cast<std::size_t>(n) * 6);
    for (std::size_t i = 0; i < tensors.size(); ++i) {
        const auto& t = tensors[i];
        const float c[6] = {t.xx, t.xy, t.xz, t.yy, t.yz, t.zz};
        std::copy(c, c + 6, &in[i * 6]);
    }
    Buffer input = make_buffer(), output = make_buffer();
    glNamedBufferStorage(input.name(), static_cast<GLsizeiptr>(in.size() * sizeof(float)),
                         in.data(), 0);
    glNamedBufferStorage(output.name(), static_cast<GLsizeiptr>(n) * 16 * sizeof(float), nullptr,
                         GL_MAP_READ_BIT);
    glUseProgram(program_.name());
    glProgramUniform1ui(program_.name(), count_location_, n);
    glBindBufferBase(GL_SHADER_STORAGE_BUFFER, 0, input.name());
    glBindBufferBase(GL_SHADER_STORAGE_BUFFER, 1, output.name());
    const auto t0 = std::chrono::steady_clock::now();
    glDispatchCompute((n + 63) / 64, 1, 1);
    glMemoryBarrier(GL_BUFFER_UPDATE_BARRIER_BIT);
    glFinish();
    if (gpu_ms) {
        *gpu_ms = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0)
                      .count();
    }
    std::vector<float> out(static_cast<std::size_t>(n) * 16);
    glGetNamedBufferSubData(output.name(), 0, static_cast<GLsizeiptr>(out.size() * sizeof(float)),
                            out.data());
    glBindBufferBase(GL_SHADER_STORAGE_BUFFER, 0, 0);
    glBindBufferBase(GL_SHADER_STORAGE_BUFFER, 1, 0);
    if (auto e = check("EigenProbe::run"); !e)
        return std::unexpected(e.error());
    std::vector<ProbeResult> results(n);
    for (std::size_t i = 0; i < n; ++i) {
        const float* o = &out[i * 16];
        results[i] = {{o[0], o[1], o[2]},
                      o[3] > 0.5f,
                      {o[4], o[5], o[6]},
                      o[7],
                      o[8],
                      o[9],
                      o[10],
                      o[11],
                      o[12],
                      o[13],
                      o[14]};
    }
    return results;
}

}  // namespace tc::gl
