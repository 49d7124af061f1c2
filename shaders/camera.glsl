// Rays through pixel centres; mirrors raycast/camera.cpp (pixel_ray).

struct Ray {
    vec3 origin;
    vec3 direction;  // unit length, world millimetres
};

// `pixel` is the pixel centre counted from the top-left corner of the delivered image.
Ray camera_ray(mat4 inv_view_proj, vec3 eye, vec2 pixel, vec2 viewport) {
    vec2 ndc = vec2(pixel.x / viewport.x * 2.0 - 1.0, 1.0 - pixel.y / viewport.y * 2.0);
    vec4 far_point = inv_view_proj * vec4(ndc, 1.0, 1.0);
    Ray r;
    r.origin = eye;
    r.direction = normalize(far_point.xyz / far_point.w - eye);
    return r;
}

// Entry and exit distances of a ray with the unit box [0,1]^3; t_exit < t_entry when it misses.
vec2 intersect_unit_box(vec3 origin, vec3 direction) {
    // A zero component would give 0 * inf = NaN for an origin on a face plane: use a tiny one.
    vec3 safe = mix(direction, vec3(1e-20), lessThan(abs(direction), vec3(1e-20)));
    vec3 inv = 1.0 / safe;
    vec3 ta = (vec3(0.0) - origin) * inv;
    vec3 tb = (vec3(1.0) - origin) * inv;
    vec3 tmin = min(ta, tb);
    vec3 tmax = max(ta, tb);
    float t0 = max(max(tmin.x, tmin.y), max(tmin.z, 0.0));
    float t1 = min(min(tmax.x, tmax.y), tmax.z);
    return vec2(t0, t1);
}
