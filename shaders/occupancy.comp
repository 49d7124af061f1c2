#version 430 core
// Empty-space skipping: marks each block of an occupancy grid that the current transfer
// functions can make visible. u_bounds holds, per block, conservative intervals of what the
// transfer function reads anywhere in the block (made once per dataset; see
// Renderer::ensure_occupancy), so a block marked empty is transparent at every sample the ray
// caster would take there, and skipping it does not change the image.
//
//   KIND 0  DTI: (measure lo, measure hi, FA upper bound) against 1-D rows u_rows
//   KIND 1  MRI value: (v lo, v hi) against 1-D rows u_rows
//   KIND 2  MRI value x FA: (v lo, v hi) x [0, 1] against 2-D layers 0..u_layers-1
//   KIND 3  MRI value x |grad|: (v lo, v hi, g lo, g hi) against 2-D layers

layout(local_size_x = 4, local_size_y = 4, local_size_z = 4) in;

#include "transfer.glsl"

layout(binding = OCC_UNIT_BOUNDS) uniform sampler3D u_bounds;
layout(r8ui, binding = OCC_IMAGE_GRID) writeonly uniform uimage3D u_occupancy;
uniform ivec2 u_rows;    // the 1-D rows to consult (the same row twice when there is one)
uniform int u_layers;    // 2-D layers to consult (1 or 2)
uniform float u_weight;  // the largest layer weight the scene can apply
uniform float u_fa_clip;

// The largest table value over [lo, hi]: the sampled function is linear between texel centres
// (and constant beyond the ends), so the texels from floor to ceil of the range bound it.
float max_1d(int row, float lo, float hi) {
    vec2 dom = u_tf_domain[row];
    float a = clamp((lo - dom.x) * dom.y, 0.0, 1.0) * float(TF1D_SIZE - 1);
    float b = clamp((hi - dom.x) * dom.y, 0.0, 1.0) * float(TF1D_SIZE - 1);
    int k0 = int(floor(a)), k1 = int(ceil(b));
    float m = 0.0;
    for (int k = k0; k <= k1; ++k) {
        m = max(m, texelFetch(u_tf1d, ivec2(k, row), 0).r);
    }
    return m;
}

// The 2-D table is consulted through its block maxima (TF2D_MAX_CELL^2 texels per cell), so
// a block's cost does not grow with the intensity range it spans.
#define TF2D_MAX_CELL 8
layout(binding = OCC_UNIT_TF2D_MAX) uniform sampler2DArray u_tf2d_max;

float max_2d(int layer, vec2 x, vec2 y) {
    vec4 d = u_tf2d_domain[layer];
    vec2 xa = clamp((x - d.x) * d.y, 0.0, 1.0) * float(TF2D_SIZE - 1);
    vec2 ya = clamp((y - d.z) * d.w, 0.0, 1.0) * float(TF2D_SIZE - 1);
    int i0 = int(floor(xa.x)) / TF2D_MAX_CELL, i1 = int(ceil(xa.y)) / TF2D_MAX_CELL;
    int j0 = int(floor(ya.x)) / TF2D_MAX_CELL, j1 = int(ceil(ya.y)) / TF2D_MAX_CELL;
    float m = 0.0;
    for (int j = j0; j <= j1; ++j) {
        for (int i = i0; i <= i1; ++i) {
            m = max(m, texelFetch(u_tf2d_max, ivec3(i, j, layer), 0).r);
        }
    }
    return m;
}

void main() {
    ivec3 b = ivec3(gl_GlobalInvocationID);
    if (any(greaterThanEqual(b, imageSize(u_occupancy)))) {
        return;
    }
    vec4 bound = texelFetch(u_bounds, b, 0);
    float m = 0.0;
    if (u_weight > 0.0) {
#if KIND == 0
        if (!(u_fa_clip > 0.0 && bound.z < u_fa_clip)) {
            m = max(max_1d(u_rows.x, bound.x, bound.y), max_1d(u_rows.y, bound.x, bound.y));
        }
#elif KIND == 1
        m = max(max_1d(u_rows.x, bound.x, bound.y), max_1d(u_rows.y, bound.x, bound.y));
#else
#if KIND == 2
        vec2 y = vec2(0.0, 1.0);
#else
        vec2 y = bound.zw;
#endif
        for (int l = 0; l < u_layers; ++l) {
            m = max(m, max_2d(l, bound.xy, y));
        }
#endif
    }
    imageStore(u_occupancy, b, uvec4(m > 0.0 ? 1u : 0u));
}
