// Symmetric 3x3 tensors; mirrors raycast/tensor_math.hpp and raycast/tensor_solvers.hpp.

struct Tensor {
    vec3 diag;  // xx yy zz
    vec3 off;   // xy xz yz
};

float tensor_trace(Tensor d) { return d.diag.x + d.diag.y + d.diag.z; }

// FA from the invariants, in [0, 1]; 0 for the zero tensor. For the ray caster's textures,
// which the renderer stores at unit scale (largest |component| of the volume = 1, non-finite
// voxels zeroed at upload), so no per-sample rescaling is needed: llvmpipe executes both sides
// of a branch, so a rare-case path would cost on every sample.
float tensor_fa(Tensor t) {
    float m = (t.diag.x + t.diag.y + t.diag.z) / 3.0;
    vec3 a = t.diag - vec3(m);
    float off2 = dot(t.off, t.off);
    float dev = dot(a, a) + 2.0 * off2;
    float norm = dot(t.diag, t.diag) + 2.0 * off2;
    if (!(norm > 0.0)) {
        return 0.0;
    }
    return clamp(sqrt(1.5 * dev / norm), 0.0, 1.0);
}

// ---- the robust solver; mirrors eigen_robust in raycast/tensor_solvers.hpp ----------------

// A unit vector orthogonal to unit n, from the axis least aligned with it.
vec3 tensor_any_orthogonal(vec3 n) {
    vec3 a = abs(n);
    vec3 axis = (a.x <= a.y && a.x <= a.z) ? vec3(1.0, 0.0, 0.0)
                : (a.y <= a.z)             ? vec3(0.0, 1.0, 0.0)
                                           : vec3(0.0, 0.0, 1.0);
    return normalize(cross(n, axis));
}

// The largest cross product of two rows of (A - l I), normalised; false when all vanish
// relative to p (l is then a repeated root).
bool tensor_null_vector(Tensor a, float l, float p, out vec3 v) {
    vec3 r0 = vec3(a.diag.x - l, a.off.x, a.off.y);
    vec3 r1 = vec3(a.off.x, a.diag.y - l, a.off.z);
    vec3 r2 = vec3(a.off.y, a.off.z, a.diag.z - l);
    vec3 c01 = cross(r0, r1), c02 = cross(r0, r2), c12 = cross(r1, r2);
    float n01 = dot(c01, c01), n02 = dot(c02, c02), n12 = dot(c12, c12);
    vec3 best = c01;
    float bn = n01;
    if (n02 > bn) {
        best = c02;
        bn = n02;
    }
    if (n12 > bn) {
        best = c12;
        bn = n12;
    }
    v = vec3(1.0, 0.0, 0.0);
    if (!(bn > 64.0 * 1.1920929e-7 * p * p * p * p)) {
        return false;
    }
    v = best * inversesqrt(bn);
    return true;
}

vec3 tensor_apply(Tensor d, vec3 v) {
    return vec3(d.diag.x * v.x + d.off.x * v.y + d.off.y * v.z,
                d.off.x * v.x + d.diag.y * v.y + d.off.z * v.z,
                d.off.y * v.x + d.off.z * v.y + d.diag.z * v.z);
}

// Eigenvalues (descending) in .xyz, the major eigenvector in e1; valid is false for
// non-finite input (then the values are 0 and e1 = +x). Never NaN for finite input.
vec3 tensor_eigen_robust(Tensor d, out vec3 e1, out bool valid) {
    const float kEps = 1.1920929e-7;
    const float kTwoThirdsPi = 2.0943951023931957;
    e1 = vec3(1.0, 0.0, 0.0);
    valid = !(any(isnan(d.diag)) || any(isnan(d.off)) || any(isinf(d.diag)) || any(isinf(d.off)));
    if (!valid) {
        return vec3(0.0);
    }
    vec3 ad = abs(d.diag), ao = abs(d.off);
    float scale = max(max(max(ad.x, ad.y), max(ad.z, ao.x)), max(ao.y, ao.z));
    if (!(scale > 0.0)) {
        return vec3(0.0);
    }
    Tensor a;
    a.diag = d.diag / scale;
    a.off = d.off / scale;
    float m = (a.diag.x + a.diag.y + a.diag.z) / 3.0;
    vec3 b = a.diag - vec3(m);
    float p = sqrt((dot(b, b) + 2.0 * dot(a.off, a.off)) / 6.0);
    if (!(p > 8.0 * kEps)) {
        return vec3(m * scale);
    }
    vec3 c = b / p;
    vec3 co = a.off / p;  // xy xz yz
    float det = c.x * (c.y * c.z - co.z * co.z) - co.x * (co.x * c.z - co.z * co.y) +
                co.y * (co.x * co.z - c.y * co.y);
    float q = clamp(det * 0.5, -1.0, 1.0);
    float phi = acos(q) / 3.0;
    bool simple_is_major = q >= 0.0;
    // One Newton step on x^3 - 3x - 2q (f' >= 6 at the separated root) removes the error of
    // the GPU's approximate acos/cos.
    float x = simple_is_major ? 2.0 * cos(phi) : 2.0 * cos(phi + kTwoThirdsPi);
    x -= (x * x * x - 3.0 * x - det) / (3.0 * x * x - 3.0);
    float ls = m + p * x;
    vec3 vs;  // +x if the row cross products vanish (cannot happen for the separated root)
    tensor_null_vector(a, ls, p, vs);
    vec3 u = tensor_any_orthogonal(vs);
    vec3 w = cross(vs, u);
    float muu = dot(u, tensor_apply(a, u));
    float mww = dot(w, tensor_apply(a, w));
    float muw = dot(u, tensor_apply(a, w));
    float mean = 0.5 * (muu + mww);
    float hx = 0.5 * (muu - mww);
    float half_gap = sqrt(hx * hx + muw * muw);  // |values| <= ~2 here: no overflow
    float hi = mean + half_gap, lo = mean - half_gap;
    // atan(y, x) is undefined at (0, 0): a degenerate pair takes theta = 0 (e1 = u).
    float theta = (abs(muw) > 0.0 || abs(hx) > 0.0) ? 0.5 * atan(2.0 * muw, muu - mww) : 0.0;
    if (simple_is_major) {
        e1 = vs;
        return vec3(ls, min(hi, ls), min(lo, ls)) * scale;
    }
    e1 = normalize(cos(theta) * u + sin(theta) * w);
    return vec3(max(hi, ls), max(lo, ls), ls) * scale;
}

// ---- the renderer's major eigenvector; mirrors major_eigenvector in tensor_solvers.hpp ----


// Only the major eigenvector, for colour, of a unit-scale tensor (see tensor_fa): +x for
// isotropic and zero input; for a repeated major root (oblate), a unit vector orthogonal to
// the separated minor eigenvector.
vec3 tensor_major_vector(Tensor a) {
    const float kTwoThirdsPi = 2.0943951023931957;
    const float kEps = 1.1920929e-7;
    float m = (a.diag.x + a.diag.y + a.diag.z) / 3.0;
    vec3 b = a.diag - vec3(m);
    float p = sqrt((dot(b, b) + 2.0 * dot(a.off, a.off)) / 6.0);
    if (!(p > 8.0 * kEps * max(abs(m), p))) {
        return vec3(1.0, 0.0, 0.0);  // isotropic to working precision, or zero
    }
    vec3 c = b / p;
    vec3 co = a.off / p;
    float det = c.x * (c.y * c.z - co.z * co.z) - co.x * (co.x * c.z - co.z * co.y) +
                co.y * (co.x * co.z - c.y * co.y);
    float phi = acos(clamp(det * 0.5, -1.0, 1.0)) / 3.0;
    vec3 e;
    if (tensor_null_vector(a, m + 2.0 * p * cos(phi), p, e)) {
        return e;
    }
    if (tensor_null_vector(a, m + 2.0 * p * cos(phi + kTwoThirdsPi), p, e)) {
        return tensor_any_orthogonal(e);
    }
    return vec3(1.0, 0.0, 0.0);
}

// ---- Hasan et al. 2001, as the paper uses it; mirrors eigen_hasan (kept for comparison) ----

vec3 tensor_eigen_hasan(Tensor d, out vec3 e1, out bool valid) {
    float xx = d.diag.x, yy = d.diag.y, zz = d.diag.z;
    float xy = d.off.x, xz = d.off.y, yz = d.off.z;
    float i1 = xx + yy + zz;
    float i2 = xx * yy + xx * zz + yy * zz - (xy * xy + xz * xz + yz * yz);
    float i3 = xx * yy * zz + 2.0 * xy * xz * yz - (zz * xy * xy + yy * xz * xz + xx * yz * yz);
    float v = (i1 / 3.0) * (i1 / 3.0) - i2 / 3.0;
    float s = (i1 / 3.0) * (i1 / 3.0) * (i1 / 3.0) - i1 * i2 / 6.0 + i3 / 2.0;
    float phi = acos((s / v) * sqrt(1.0 / v)) / 3.0;
    float sv = 2.0 * sqrt(v);
    const float kThirdPi = 1.0471975511965976;
    vec3 l = vec3(i1 / 3.0 + sv * cos(phi), i1 / 3.0 - sv * cos(kThirdPi + phi),
                  i1 / 3.0 - sv * cos(kThirdPi - phi));
    float a = xx - l.x, b = yy - l.x, c = zz - l.x;
    vec3 e = vec3((xy * yz - b * xz) * (xz * yz - c * xy), (xz * yz - c * xy) * (xz * xy - a * yz),
                  (xy * yz - b * xz) * (xz * xy - a * yz));
    e1 = e / length(e);
    valid = !(any(isnan(l)) || any(isinf(l)) || any(isnan(e1)) || any(isinf(e1)));
    return l;
}

// ---- measures, smooth steps, the directional filter; mirror raycast/tensor_solvers.hpp ----

struct Anisotropy {
    float fa, ra, cl, cp, cs, md;
};

// From eigenvalues (descending); negative values clamped to 0 except in MD; RA after Basser &
// Pierpaoli; Westin's measures normalised by the trace.
Anisotropy tensor_anisotropy(vec3 values) {
    Anisotropy o = Anisotropy(0.0, 0.0, 0.0, 0.0, 0.0, (values.x + values.y + values.z) / 3.0);
    vec3 l = max(values, vec3(0.0));
    float s = max(l.x, max(l.y, l.z));
    if (!(s > 0.0) || isinf(s)) {
        return o;
    }
    vec3 n = l / s;
    float mean = (n.x + n.y + n.z) / 3.0;
    float devn = length(n - vec3(mean));
    o.fa = clamp(sqrt(1.5) * devn / length(n), 0.0, 1.0);
    o.ra = mean > 0.0 ? devn / (sqrt(3.0) * mean) : 0.0;
    float tr = n.x + n.y + n.z;
    o.cl = (n.x - n.y) / tr;
    o.cp = 2.0 * (n.y - n.z) / tr;
    o.cs = 3.0 * n.z / tr;
    return o;
}

float smoothstep_9(float x) {
    x = clamp(x, 0.0, 1.0);
    float x5 = x * x * x * x * x;
    return x5 * (126.0 + x * (-420.0 + x * (540.0 + x * (-315.0 + x * 70.0))));
}

// f(|<e1, v>|): 1 along v, 0 beyond cutoff_deg; `sharpness` is the fraction of the cone over
// which it falls; degree9 selects the degree-9 step over the cubic.
float direction_weight(vec3 e1, vec3 v, float cutoff_deg, float sharpness, bool degree9) {
    float c = clamp(abs(dot(e1, v)), 0.0, 1.0);
    float cut = cos(radians(cutoff_deg));
    float x = (c - cut) / (max(sharpness, 1e-6) * (1.0 - cut));
    return degree9 ? smoothstep_9(x) : smoothstep(0.0, 1.0, x);
}

vec3 mirror_sagittal(vec3 v) { return vec3(-v.x, v.y, v.z); }
