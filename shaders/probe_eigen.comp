#version 430 core
// The GPU probe: runs the GLSL tensor functions over a batch of tensors so tests can judge
// them against the double-precision CPU reference. In: 6 floats per tensor (FSL order).
// Out: 16 floats per tensor: eigenvalues (3), valid (1 or 0), e1 (3), FA, RA, cl, cp, cs, MD,
// and the directional filter weight of e1 for v = +z, 30 degrees, sharpness 0.5, with the
// cubic and with the degree-9 step. PROBE_HASAN selects the Hasan solver.

#include "tensor.glsl"

layout(local_size_x = 64) in;
layout(std430, binding = 0) readonly buffer Input {
    float t_in[];
};
layout(std430, binding = 1) writeonly buffer Output {
    float t_out[];
};
uniform uint u_count;

void main() {
    uint i = gl_GlobalInvocationID.x;
    if (i >= u_count) {
        return;
    }
    uint s = 6u * i;
    Tensor d;
    d.diag = vec3(t_in[s + 0u], t_in[s + 3u], t_in[s + 5u]);
    d.off = vec3(t_in[s + 1u], t_in[s + 2u], t_in[s + 4u]);
    vec3 e1;
    bool valid;
#ifdef PROBE_HASAN
    vec3 l = tensor_eigen_hasan(d, e1, valid);
#else
    vec3 l = tensor_eigen_robust(d, e1, valid);
#endif
    Anisotropy an = tensor_anisotropy(l);
    uint o = 16u * i;
    t_out[o + 0u] = l.x;
    t_out[o + 1u] = l.y;
    t_out[o + 2u] = l.z;
    t_out[o + 3u] = valid ? 1.0 : 0.0;
    t_out[o + 4u] = e1.x;
    t_out[o + 5u] = e1.y;
    t_out[o + 6u] = e1.z;
    t_out[o + 7u] = an.fa;
    t_out[o + 8u] = an.ra;
    t_out[o + 9u] = an.cl;
    t_out[o + 10u] = an.cp;
    t_out[o + 11u] = an.cs;
    t_out[o + 12u] = an.md;
    t_out[o + 13u] = direction_weight(e1, vec3(0.0, 0.0, 1.0), 30.0, 0.5, false);
    t_out[o + 14u] = direction_weight(e1, vec3(0.0, 0.0, 1.0), 30.0, 0.5, true);
    t_out[o + 15u] = 0.0;
}
