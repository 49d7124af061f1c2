#version 430 core
// Direct volume rendering of the tensor field: per sample, the six components are interpolated
// trilinearly as a tensor, FA gives opacity, the closed-form major eigenvector gives colour
// (tensor_major_vector, computed only where the sample is not transparent).

#include "camera.glsl"
#include "tensor.glsl"
#include "transfer.glsl"

layout(binding = 0) uniform sampler3D u_tensor_a;  // xx xy xz yy
layout(binding = 1) uniform sampler3D u_tensor_b;  // yz zz

uniform mat4 u_inv_view_proj;
uniform vec3 u_eye;
uniform mat4 u_world_to_tex;
uniform vec2 u_viewport;
uniform float u_step_mm;      // distance between samples
uniform float u_ref_step_mm;  // the length the FA ramp's opacity refers to (one voxel)
uniform vec3 u_fa_ramp;       // low, high, max opacity
uniform vec4 u_background;
uniform float u_termination;  // early ray termination threshold on accumulated opacity

out vec4 o_colour;

Tensor sample_tensor(vec3 tex) {
    vec4 a = texture(u_tensor_a, tex);
    vec2 b = texture(u_tensor_b, tex).xy;
    Tensor d;
    d.diag = vec3(a.x, a.w, b.y);
    d.off = vec3(a.y, a.z, b.x);
    return d;
}

void main() {
    // Framebuffer row r holds image row r (top row first), so readback needs no flip.
    vec2 pixel = gl_FragCoord.xy;
    Ray ray = camera_ray(u_inv_view_proj, u_eye, pixel, u_viewport);
    vec3 origin = (u_world_to_tex * vec4(ray.origin, 1.0)).xyz;
    vec3 dir = (u_world_to_tex * vec4(ray.direction, 0.0)).xyz;  // per world millimetre
    vec2 span = intersect_unit_box(origin, dir);

    vec3 acc = vec3(0.0);
    float alpha = 0.0;
    if (span.x < span.y) {
        int n = int(floor((span.y - span.x) / u_step_mm + 0.5));
        float exponent = u_step_mm / u_ref_step_mm;
        for (int i = 0; i < n; ++i) {
            float t = span.x + (float(i) + 0.5) * u_step_mm;
            Tensor d = sample_tensor(origin + dir * t);
            float a = fa_ramp_opacity(tensor_fa(d), u_fa_ramp);
            if (a <= 0.0) {
                continue;
            }
            a = 1.0 - pow(1.0 - a, exponent);
            vec3 e1 = tensor_major_vector(d);
            acc += (1.0 - alpha) * a * abs(e1);
            alpha += (1.0 - alpha) * a;
            if (alpha >= u_termination) {
                break;
            }
        }
    }
    // Over the background; the output has straight (unassociated) alpha, as PNG defines it.
    vec3 premultiplied = acc + (1.0 - alpha) * u_background.a * u_background.rgb;
    float out_alpha = alpha + (1.0 - alpha) * u_background.a;
    o_colour = vec4(out_alpha > 0.0 ? premultiplied / out_alpha : vec3(0.0), out_alpha);
}
