#version 430 core
// Direct volume rendering of the tensor field and the MRI, as protocol/RENDERING.md defines it.
// A template: the renderer prepends #defines for exactly the features the scene uses, so a
// DTI-only scene compiles no MRI code, a scene without a lens no lens code, and so on.
//
//   LAYER_DTI, LAYER_MRI   the scene's active layers (they define the span and the step)
//   PASS                   0 both layers in one march; 1 the DTI layer alone into a float
//                          image (importance mode, first pass); 2 the MRI layer alone,
//                          composited with the pass-1 image by the importance mask
//   MEASURE                0 fa, 1 ra, 2 cl, 3 cp, 4 cs, 5 md
//   SOLVER                 0 robust, 1 hasan, 2 fast (interpolated per-voxel eigensystems)
//   BRIGHTNESS             the DTI transfer function modulates the colour
//   NUM_FILTERS            directional filters (0..8)
//   NUM_CLIP               clip planes (0..6)
//   FA_CLIP                clipping by an FA threshold
//   MRI_KIND               0 value, 1 value x FA, 2 value x gradient magnitude
//   SHADING                gradient shading of the MRI
//   LENS, LENS_MODEL       the magic lens; model 0 weights, 1 contour
//   JITTER                 per-pixel lattice offset
//   ESS                    empty-space skipping over the occupancy grids
//   MRI_GRADIENTS          the MRI's gradients are read (protocol::scene_needs)

#include "camera.glsl"
#include "tensor.glsl"
#include "transfer.glsl"

#define COMPOSITE_DTI (LAYER_DTI && PASS != 2)
#define COMPOSITE_MRI (LAYER_MRI && PASS != 1)
// MRI_GRADIENTS: protocol::scene_needs (shading, the value-gradient transfer, the contour lens).
#define NEED_GRADIENT (COMPOSITE_MRI && MRI_GRADIENTS)
#define NEED_TENSOR (COMPOSITE_DTI || (COMPOSITE_MRI && MRI_KIND == MRI_VALUE_FA))
// Empty-space skipping over the occupancy grids of the layers this pass composites: 1 the
// tensor grid, 2 the MRI grid, 3 both (the union of their occupied ranges).
#if ESS && COMPOSITE_DTI && COMPOSITE_MRI
#define ESS_GRID 3
#elif ESS && COMPOSITE_DTI
#define ESS_GRID 1
#elif ESS && COMPOSITE_MRI
#define ESS_GRID 2
#else
#define ESS_GRID 0
#endif

layout(binding = UNIT_TENSOR_A) uniform sampler3D u_tensor_a;  // xx xy xz yy   (fast: e1.xyz, l1)
layout(binding = UNIT_TENSOR_B) uniform sampler3D u_tensor_b;  // yz zz         (fast: l2, l3)
layout(binding = UNIT_MRI) uniform sampler3D u_mri;
layout(binding = UNIT_MRI_GRADIENT) uniform sampler3D u_mri_gradient;  // g.xyz, |g| (normalised per mm)
layout(binding = UNIT_DTI_OCCUPANCY) uniform usampler3D u_dti_occupancy;
layout(binding = UNIT_MRI_OCCUPANCY) uniform usampler3D u_mri_occupancy;
layout(binding = UNIT_FIRST_PASS) uniform sampler2D u_first_pass;  // PASS 2: premultiplied DTI (C_d, A_d)

uniform mat4 u_inv_view_proj;
uniform vec3 u_eye;
uniform vec2 u_viewport;  // the rendered image
uniform mat4 u_dti_world_to_tex;
uniform mat4 u_mri_world_to_tex;
uniform float u_step_mm;
uniform float u_ref_step_mm;
uniform vec4 u_background;
uniform float u_termination;
uniform float u_tensor_scale;  // textures hold components / scale
uniform vec2 u_mri_norm;       // normalised intensity v = x + y * texel
uniform vec2 u_weights_out;    // (DTI, MRI) outside the lens
uniform vec2 u_weights_in;     // inside
uniform float u_context;
uniform float u_fa_clip;
uniform vec3 u_filter_dir[8];
uniform vec4 u_filter_par[8];  // cos(cut-off), transition width, degree-9 step, hide + 2 mirrored
uniform vec4 u_clip[6];        // normal, offset (removes dot(n, p) > offset)
uniform vec4 u_lens;           // centre (pixels), radius, edge (image heights)
uniform float u_contour_exponent;
uniform vec4 u_material;  // ambient, diffuse, specular, shininess
uniform vec3 u_light_dir;
uniform int u_headlight;
uniform float u_importance_strength;
uniform vec3 u_dti_blocks_per_tex;  // occupancy blocks per unit of texture coordinate
uniform vec3 u_mri_blocks_per_tex;

out vec4 o_colour;

Tensor sample_tensor(vec3 tex) {
    vec4 a = texture(u_tensor_a, tex);
    vec2 b = texture(u_tensor_b, tex).xy;
    Tensor d;
    d.diag = vec3(a.x, a.w, b.y);
    d.off = vec3(a.y, a.z, b.x);
    return d;
}

bool inside_unit_box(vec3 p) {
    return all(greaterThanEqual(p, vec3(0.0))) && all(lessThanEqual(p, vec3(1.0)));
}

float step_corrected(float a, float exponent) {
    return a >= 1.0 ? 1.0 : 1.0 - exp2(log2(1.0 - a) * exponent);
}

#if ESS_GRID
// Empty-space skipping: walks the occupancy grid along the ray (Amanatides & Woo) and returns
// up to 8 disjoint ranges [start, end) of lattice indices that lie in occupied blocks; the
// march takes only those samples. A range overflow merges into the last one (conservative).
#define MAX_RANGES 8
// Appends the lattice indices within [run_start, run_end] as a range.
void add_range(float run_start, float run_end, float t0, float step, float jitter, int first,
               int last, inout ivec2 ranges[MAX_RANGES], inout int count) {
    int a = int(clamp(ceil((run_start - t0) / step - jitter), float(first), float(last)));
    int b = int(clamp(floor((run_end - t0) / step - jitter) + 1.0, float(first), float(last)));
    if (count > 0) {
        a = max(a, ranges[count - 1].y);
    }
    if (a < b) {
        if (count < MAX_RANGES) {
            ranges[count] = ivec2(a, b);
            ++count;
        } else {
            ranges[count - 1].y = b;
        }
    }
}

int occupied_ranges(usampler3D grid, vec3 blocks_per_tex, vec3 origin, vec3 dir, vec2 span,
                    float t0, float step, float jitter, int first, int last,
                    out ivec2 ranges[MAX_RANGES]) {
    int count = 0;
    if (!(span.x < span.y)) {
        return 0;
    }
    ivec3 size = textureSize(grid, 0);
    vec3 safe = mix(dir, vec3(1e-20), lessThan(abs(dir), vec3(1e-20)));
    vec3 inv = 1.0 / safe;
    float t = span.x;
    vec3 p = (origin + dir * t) * blocks_per_tex;
    ivec3 c = clamp(ivec3(floor(p)), ivec3(0), size - 1);
    ivec3 stp = ivec3(sign(safe));
    vec3 boundary = vec3(c) + max(vec3(stp), vec3(0.0));
    vec3 t_next = (boundary / blocks_per_tex - origin) * inv;
    vec3 t_delta = abs(inv) / blocks_per_tex;
    bool open = false;
    float run_start = 0.0;
    for (int guard = 0; guard < 4096; ++guard) {
        float t_exit = min(min(t_next.x, t_next.y), min(t_next.z, span.y));
        bool busy = texelFetch(grid, c, 0).r != 0u;
        if (busy && !open) {
            open = true;
            run_start = t;
        } else if (!busy && open) {
            add_range(run_start, t, t0, step, jitter, first, last, ranges, count);
            open = false;
        }
        if (t_exit >= span.y) {
            break;
        }
        // Into the next block along the axis whose boundary comes first.
        t = t_exit;
        if (t_next.x <= t_next.y && t_next.x <= t_next.z) {
            c.x += stp.x;
            t_next.x += t_delta.x;
        } else if (t_next.y <= t_next.z) {
            c.y += stp.y;
            t_next.y += t_delta.y;
        } else {
            c.z += stp.z;
            t_next.z += t_delta.z;
        }
        // Rounding can put the last boundary a hair before the box exit: leaving the grid
        // ends the walk like reaching the exit does.
        if (any(lessThan(c, ivec3(0))) || any(greaterThanEqual(c, size))) {
            break;
        }
    }
    if (open) {
        add_range(run_start, span.y, t0, step, jitter, first, last, ranges, count);
    }
    return count;
}

#if ESS_GRID == 3
// The union of two sorted lists of disjoint ranges (an overflow merges into the last one).
int merge_ranges(ivec2 a[MAX_RANGES], int na, ivec2 b[MAX_RANGES], int nb,
                 out ivec2 r[MAX_RANGES]) {
    int ia = 0, ib = 0, n = 0;
    for (int guard = 0; guard < 2 * MAX_RANGES && (ia < na || ib < nb); ++guard) {
        ivec2 next;
        if (ib >= nb || (ia < na && a[ia].x <= b[ib].x)) {
            next = a[ia];
            ++ia;
        } else {
            next = b[ib];
            ++ib;
        }
        if (n > 0 && (next.x <= r[n - 1].y || n == MAX_RANGES)) {
            r[n - 1].y = max(r[n - 1].y, next.y);
        } else {
            r[n] = next;
            ++n;
        }
    }
    return n;
}
#endif
#endif

#if COMPOSITE_DTI
// The selection of the directional filters and the context (RENDERING.md, Filters).
float filter_factor(vec3 e1) {
#if NUM_FILTERS == 0
    return 1.0;
#else
    float keep = 1.0, hide = 1.0;
    bool any_keep = false;
    for (int k = 0; k < NUM_FILTERS; ++k) {
        vec4 par = u_filter_par[k];
        int flags = int(par.w + 0.5);
        vec3 v = u_filter_dir[k];
        bool degree9 = par.z > 0.5;
        float c = clamp(abs(dot(e1, v)), 0.0, 1.0);
        float x = (c - par.x) / par.y;
        float w = degree9 ? smoothstep_9(x) : smoothstep(0.0, 1.0, x);
        if ((flags & 2) != 0) {
            float cm = clamp(abs(dot(e1, mirror_sagittal(v))), 0.0, 1.0);
            float xm = (cm - par.x) / par.y;
            w = max(w, degree9 ? smoothstep_9(xm) : smoothstep(0.0, 1.0, xm));
        }
        if ((flags & 1) != 0) {
            hide *= 1.0 - w;
        } else {
            keep = any_keep ? max(keep, w) : w;
            any_keep = true;
        }
    }
    float s = keep * hide;
    return u_context + (1.0 - u_context) * s;
#endif
}
#endif

// The eigensystem the solver knob selects: values (descending) and the major eigenvector.
struct Eigen {
    vec3 values;  // at texture scale
    vec3 e1;
};

#if NEED_TENSOR
#if SOLVER == SOLVER_FAST
Eigen fast_eigen(vec3 tex) {
    vec4 a = texture(u_tensor_a, tex);
    vec2 b = texture(u_tensor_b, tex).xy;
    Eigen e;
    e.values = vec3(a.w, b.x, b.y);
    float len = length(a.xyz);
    e.e1 = len > 1e-6 ? a.xyz / len : vec3(1.0, 0.0, 0.0);
    return e;
}
#else
Eigen full_eigen(Tensor d) {
    Eigen e;
    bool valid;
#if SOLVER == SOLVER_HASAN
    e.values = tensor_eigen_hasan(d, e.e1, valid);
#else
    e.values = tensor_eigen_robust(d, e.e1, valid);
#endif
    if (!valid) {
        e.values = vec3(tensor_trace(d) / 3.0);
        e.e1 = vec3(1.0, 0.0, 0.0);
    }
    return e;
}
#endif
#endif

// ---- The stages of one ray: sample, classify DTI, classify MRI, composite, finish. main()
// sets the ray up and marches it; a feature lands in the stage it changes.

#if NEED_TENSOR
// Sample: the tensor field at one point (the FA, the tensor, or the fast solver's eigensystem),
// what the DTI classification, the FA clip and the MRI's value-FA transfer read.
struct TensorSample {
    float fa;
    Tensor d;
#if SOLVER == SOLVER_FAST
    Eigen eig;
    Anisotropy an;
#endif
};

TensorSample sample_tensor_at(vec3 dti_tex, bool in_dti) {
    TensorSample ts;
    ts.fa = 0.0;
#if SOLVER == SOLVER_FAST
    ts.an = Anisotropy(0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
#endif
    if (in_dti) {
#if SOLVER == SOLVER_FAST
        ts.eig = fast_eigen(dti_tex);
        ts.an = tensor_anisotropy(ts.eig.values);
        ts.fa = ts.an.fa;
#else
        ts.d = sample_tensor(dti_tex);
#if (MEASURE == MEASURE_FA && SOLVER == SOLVER_ROBUST) || FA_CLIP || (COMPOSITE_MRI && MRI_KIND == MRI_VALUE_FA)
        ts.fa = tensor_fa(ts.d);
#endif
#endif
    }
    return ts;
}
#endif

#if COMPOSITE_DTI
// Classify DTI: the measure through the transfer function (inside and outside the lens), the FA
// clip, the directional filters, the colour of the major eigenvector. Returns (colour, opacity).
vec4 classify_dti(TensorSample ts, float lens, float weight) {
    // The measure; eigenvalues only where it needs them (and the solver gives them).
    float m;
#if SOLVER == SOLVER_ROBUST && MEASURE == MEASURE_FA
    m = ts.fa;
#elif SOLVER == SOLVER_ROBUST && MEASURE == MEASURE_MD
    m = tensor_trace(ts.d) / 3.0 * u_tensor_scale;
#else
#if SOLVER != SOLVER_FAST
    Eigen eig = full_eigen(ts.d);
    Anisotropy an = tensor_anisotropy(eig.values);
#else
    Eigen eig = ts.eig;
    Anisotropy an = ts.an;
#endif
#if MEASURE == MEASURE_FA
    m = an.fa;
#elif MEASURE == MEASURE_RA
    m = an.ra;
#elif MEASURE == MEASURE_CL
    m = an.cl;
#elif MEASURE == MEASURE_CP
    m = an.cp;
#elif MEASURE == MEASURE_CS
    m = an.cs;
#else
    m = an.md * u_tensor_scale;
#endif
#endif
#if LENS
    float tf = mix(tf1d(TF_ROW_DTI_OUT, m), tf1d(TF_ROW_DTI_IN, m), lens);
#else
    float tf = tf1d(TF_ROW_DTI_OUT, m);
#endif
    float a_d = weight * tf;
    vec3 c_d = vec3(0.0);
#if FA_CLIP
    if (ts.fa < u_fa_clip) {
        a_d = 0.0;
    }
#endif
    if (a_d > 0.0) {
#if SOLVER == SOLVER_ROBUST && (MEASURE == MEASURE_FA || MEASURE == MEASURE_MD)
        vec3 e1 = tensor_major_vector(ts.d);
#else
        vec3 e1 = eig.e1;
#endif
        a_d = clamp(a_d * filter_factor(e1), 0.0, 1.0);
        c_d = abs(e1);
#if BRIGHTNESS
        c_d *= tf1d(TF_ROW_DTI_BRIGHTNESS, m);
#endif
    }
    return vec4(c_d, a_d);
}
#endif

#if COMPOSITE_MRI
// Classify MRI: the value (and FA or gradient magnitude) through the transfer function, the
// contour lens, the shading. `fa`: the tensor sample's, for the value-FA transfer. Returns
// (colour, opacity).
vec4 classify_mri(vec3 mri_tex, float fa, float lens, float weight, vec3 ray_direction) {
    float v = u_mri_norm.x + u_mri_norm.y * texture(u_mri, mri_tex).r;
#if NEED_GRADIENT
    vec4 g = texture(u_mri_gradient, mri_tex);
    float glen = length(g.xyz);
    vec3 normal = glen > 1e-5 ? g.xyz / glen : vec3(0.0);
#endif
#if MRI_KIND == MRI_VALUE
#if LENS
    float tf = mix(tf1d(TF_ROW_MRI_OUT, v), tf1d(TF_ROW_MRI_IN, v), lens);
#else
    float tf = tf1d(TF_ROW_MRI_OUT, v);
#endif
#else
#if MRI_KIND == MRI_VALUE_FA
    float y = fa;
#else
    float y = g.w;
#endif
#if LENS
    float tf = mix(tf2d(0, v, y), tf2d(1, v, y), lens);
#else
    float tf = tf2d(0, v, y);
#endif
#endif
    float a_m = clamp(weight * tf, 0.0, 1.0);
#if LENS && LENS_MODEL == LENS_CONTOUR
    if (glen > 1e-5) {
        float facing = abs(dot(normal, ray_direction));
        a_m *= mix(1.0, pow(max(1.0 - facing, 0.0), u_contour_exponent), lens);
    }
#endif
    vec3 c_m;
#if SHADING
    vec3 view = -ray_direction;
    vec3 light = u_headlight != 0 ? view : u_light_dir;
    if (glen > 1e-5) {
        vec3 h = normalize(light + view);
        c_m = vec3(v * (u_material.x + u_material.y * abs(dot(normal, light))) +
                   u_material.z * pow(abs(dot(normal, h)), u_material.w));
    } else {
        c_m = vec3(v * (u_material.x + u_material.y));
    }
#else
    c_m = vec3(v);
#endif
    return vec4(c_m, a_m);
}
#endif

// Composite: one sample of the two layers, front to back, their opacities corrected for the
// step. True once the ray is opaque enough to stop (early ray termination).
bool composite(vec4 dti, vec4 mri, float exponent, inout vec3 acc, inout float alpha) {
    float ad = step_corrected(dti.a, exponent);
    float am = step_corrected(mri.a, exponent);
    float sample_alpha = 1.0 - (1.0 - ad) * (1.0 - am);
    if (sample_alpha > 0.0) {
        vec3 colour = sample_alpha * (ad * dti.rgb + am * mri.rgb) / (ad + am);
        acc += (1.0 - alpha) * colour;
        alpha += (1.0 - alpha) * sample_alpha;
        return alpha >= u_termination;
    }
    return false;
}

// Finish: the importance mode's second pass over the first's image, then the background; the
// output has straight (unassociated) alpha, as PNG defines it. The first pass writes its
// premultiplied image as it is.
vec4 finish(vec3 acc, float alpha, uvec2 pixel_index) {
#if PASS == PASS_DTI
    return vec4(acc, alpha);  // premultiplied, no background: read by pass 2
#else
#if PASS == PASS_MRI
    vec4 first = texelFetch(u_first_pass, ivec2(pixel_index), 0);
    float k = 1.0 - u_importance_strength * first.a;
    vec3 m_c = k * acc;
    float m_a = k * alpha;
    acc = m_c + (1.0 - m_a) * first.rgb;
    alpha = m_a + (1.0 - m_a) * first.a;
#endif
    vec3 premultiplied = acc + (1.0 - alpha) * u_background.a * u_background.rgb;
    float out_alpha = alpha + (1.0 - alpha) * u_background.a;
    return clamp(vec4(out_alpha > 0.0 ? premultiplied / out_alpha : vec3(0.0), out_alpha), 0.0,
                 1.0);
#endif
}

void main() {
    uvec2 pixel_index = uvec2(gl_FragCoord.xy);
    Ray ray = camera_ray(u_inv_view_proj, u_eye, gl_FragCoord.xy, u_viewport);

    float t0 = 1e30, t1 = -1e30;
#if LAYER_DTI || NEED_TENSOR
    vec3 dti_origin = (u_dti_world_to_tex * vec4(ray.origin, 1.0)).xyz;
    vec3 dti_dir = (u_dti_world_to_tex * vec4(ray.direction, 0.0)).xyz;
#endif
#if LAYER_DTI
    vec2 dti_span = intersect_unit_box(dti_origin, dti_dir);
    if (dti_span.x < dti_span.y) {
        t0 = dti_span.x;
        t1 = dti_span.y;
    }
#endif
#if LAYER_MRI
    vec3 mri_origin = (u_mri_world_to_tex * vec4(ray.origin, 1.0)).xyz;
    vec3 mri_dir = (u_mri_world_to_tex * vec4(ray.direction, 0.0)).xyz;
    vec2 mri_span = intersect_unit_box(mri_origin, mri_dir);
    if (mri_span.x < mri_span.y) {
        t0 = min(t0, mri_span.x);
        t1 = max(t1, mri_span.y);
    }
#endif

#if LENS
    float lens = lens_weight(gl_FragCoord.xy, u_viewport, u_lens);
    vec2 weights = mix(u_weights_out, u_weights_in, lens);
#else
    float lens = 0.0;
    vec2 weights = u_weights_out;
#endif
#if JITTER
    float jitter = jitter_offset(pixel_index);
#else
    float jitter = 0.5;
#endif

    vec3 acc = vec3(0.0);
    float alpha = 0.0;
    if (t0 < t1) {
        int n = int(floor((t1 - t0) / u_step_mm + 0.5));
        int first = 0, last = n;  // samples [first, last)
#if NUM_CLIP > 0
        // The interval of the ray on the kept side of every plane.
        float lo = -1e30, hi = 1e30;
        for (int k = 0; k < NUM_CLIP; ++k) {
            float denom = dot(u_clip[k].xyz, ray.direction);
            float num = u_clip[k].w - dot(u_clip[k].xyz, ray.origin);
            if (denom > 0.0) {
                hi = min(hi, num / denom);
            } else if (denom < 0.0) {
                lo = max(lo, num / denom);
            } else if (num < 0.0) {
                hi = -1e30;
            }
        }
        float f_first = ceil((lo - t0) / u_step_mm - jitter);
        float f_last = floor((hi - t0) / u_step_mm - jitter) + 1.0;
        first = int(clamp(f_first, 0.0, float(n)));
        last = int(clamp(f_last, 0.0, float(n)));
#endif
        float exponent = u_step_mm / u_ref_step_mm;
#if ESS_GRID == 1
        ivec2 ranges[MAX_RANGES];
        int range_count = occupied_ranges(u_dti_occupancy, u_dti_blocks_per_tex, dti_origin,
                                          dti_dir, dti_span, t0, u_step_mm, jitter, first, last,
                                          ranges);
#elif ESS_GRID == 2
        ivec2 ranges[MAX_RANGES];
        int range_count = occupied_ranges(u_mri_occupancy, u_mri_blocks_per_tex, mri_origin,
                                          mri_dir, mri_span, t0, u_step_mm, jitter, first, last,
                                          ranges);
#elif ESS_GRID == 3
        ivec2 dti_ranges[MAX_RANGES], mri_ranges[MAX_RANGES], ranges[MAX_RANGES];
        int dti_count = occupied_ranges(u_dti_occupancy, u_dti_blocks_per_tex, dti_origin,
                                        dti_dir, dti_span, t0, u_step_mm, jitter, first, last,
                                        dti_ranges);
        int mri_count = occupied_ranges(u_mri_occupancy, u_mri_blocks_per_tex, mri_origin,
                                        mri_dir, mri_span, t0, u_step_mm, jitter, first, last,
                                        mri_ranges);
        int range_count = merge_ranges(dti_ranges, dti_count, mri_ranges, mri_count, ranges);
#endif
#if ESS_GRID
        int range = 0;
        int i = range_count > 0 ? ranges[0].x : 0;
        for (int guard = 0; range < range_count && guard < 1000000; ++guard) {
#else
        for (int i = first; i < last; ++i) {
#endif
            float t = t0 + (float(i) + jitter) * u_step_mm;
#if NEED_TENSOR
            vec3 dti_tex = dti_origin + dti_dir * t;
            bool in_dti = inside_unit_box(dti_tex);
#endif
#if COMPOSITE_MRI
            vec3 mri_tex = mri_origin + mri_dir * t;
            bool in_mri = inside_unit_box(mri_tex);
#endif
            vec4 dti = vec4(0.0), mri = vec4(0.0);  // (colour, opacity) of each layer
#if NEED_TENSOR
            TensorSample ts = sample_tensor_at(dti_tex, in_dti);
            float fa = ts.fa;
#else
            float fa = 0.0;
#endif
#if COMPOSITE_DTI
            if (in_dti) {
                dti = classify_dti(ts, lens, weights.x);
            }
#endif
#if COMPOSITE_MRI
            if (in_mri) {
                mri = classify_mri(mri_tex, fa, lens, weights.y, ray.direction);
            }
#endif
            if (composite(dti, mri, exponent, acc, alpha)) {
                break;
            }
#if ESS_GRID
            ++i;
            if (i >= ranges[range].y) {
                ++range;
                if (range < range_count) {
                    i = ranges[range].x;
                }
            }
#endif
        }
    }
    o_colour = finish(acc, alpha, pixel_index);
}
