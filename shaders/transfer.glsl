// Transfer-function tables, the jitter hash and the lens weight; mirrors core/cpu_raycast.cpp
// (see protocol/RENDERING.md).

// Rows of the 1-D table (TF1D_SIZE texels each, one row per function).
#define TF_ROW_DTI_OUT 0
#define TF_ROW_DTI_IN 1
#define TF_ROW_DTI_BRIGHTNESS 2
#define TF_ROW_MRI_OUT 3
#define TF_ROW_MRI_IN 4
#define TF_ROWS 5
#define TF1D_SIZE 1024
#define TF2D_SIZE 256

layout(binding = 4) uniform sampler2D u_tf1d;       // R32F, TF1D_SIZE x TF_ROWS
layout(binding = 5) uniform sampler2DArray u_tf2d;  // R32F, TF2D_SIZE^2, layer 0 out, 1 in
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
