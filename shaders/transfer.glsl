// Opacity transfer functions; mirrors core/cpu_raycast.cpp (fa_ramp_opacity).

// ramp = (low, high, max_opacity)
float fa_ramp_opacity(float fa, vec3 ramp) {
    return clamp((fa - ramp.x) / (ramp.y - ramp.x), 0.0, 1.0) * ramp.z;
}
