// Transfer-function tables, the jitter hash and the lens weight; mirrors raycast/cpu_raycast.cpp
// (see protocol/RENDERING.md).

// The rows of the 1-D table (TF_ROW_DTI_OUT, _DTI_IN, _DTI_BRIGHTNESS, _MRI_OUT, _MRI_IN; TF_ROWS
// of them, TF1D_SIZE texels each), the 2-D tables' TF2D_SIZE and the texture units come as
// defines from server/gl/renderer.cpp (interface_defines), where the tables are baked.
#if !defined(TF_ROWS) || !defined(TF1D_SIZE) || !defined(TF2D_SIZE) || !defined(UNIT_TF1D)
#error "transfer.glsl needs the renderer's interface defines"
#endif

layout(binding = UNIT_TF1D) uniform sampler2D u_tf1d;       // R32F, TF1D_SIZE x TF_ROWS
layout(binding = UNIT_TF2D) uniform sampler2DArray u_tf2d;  // R32F, TF2D_SIZE^2, layer 0 out, 1 in
uniform vec2 u_tf_domain[TF_ROWS];                   // (x of the first point, 1 / x range)
uniform vec4 u_tf2d_domain[2];                       // (x0, 1 / x range, y0, 1 / y range)

// The baked piecewise-linear function of `row` at x: texel k holds f(x0 + k / (N - 1) * range).
float tf1d(int row, float x) {
    float u = clamp((x - u_tf_domain[row].x) * u_tf_domain[row].y, 0.0, 1.0);
    vec2 tc = vec2((u * float(TF1D_SIZE - 1) + 0.5) / float(TF1D_SIZE),
                   (float(row) + 0.5) / float(TF_ROWS));
    return textureLod(u_tf1d, tc, 0.0).r;
}

float tf2d(int layer, float x, float y) {
    vec4 d = u_tf2d_domain[layer];
    vec2 u = clamp((vec2(x, y) - d.xz) * d.yw, 0.0, 1.0);
    vec2 tc = (u * float(TF2D_SIZE - 1) + 0.5) / float(TF2D_SIZE);
    return textureLod(u_tf2d, vec3(tc, float(layer)), 0.0).r;
}

// The 32-bit PCG hash (Jarzynski & Olano 2020).
uint pcg_hash(uint v) {
    uint s = v * 747796405u + 2891336453u;
    uint w = ((s >> ((s >> 28u) + 4u)) ^ s) * 277803737u;
    return (w >> 22u) ^ w;
}

// Offset of the sample lattice in [0, 1) steps for integer pixel (px, py).
float jitter_offset(uvec2 p) { return float(pcg_hash(p.x + pcg_hash(p.y)) >> 8u) / 16777216.0; }

// 1 inside the lens, 0 outside, a cubic smoothstep over the edge. q: pixel centre; lens:
// (centre x, centre y in pixels, radius, edge in units of the image height).
float lens_weight(vec2 q, vec2 viewport, vec4 lens) {
    float d = length(q - lens.xy) / viewport.y;
    if (lens.w <= 0.0) {
        return d < lens.z ? 1.0 : 0.0;
    }
    return 1.0 - smoothstep(lens.z - lens.w, lens.z, d);
}
