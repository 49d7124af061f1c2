// Symmetric 3x3 tensors; mirrors core/tensor_math.hpp.

struct Tensor {
    vec3 diag;  // xx yy zz
    vec3 off;   // xy xz yz
};

float tensor_trace(Tensor d) { return d.diag.x + d.diag.y + d.diag.z; }

// FA from the invariants, in [0, 1]; 0 for the zero tensor (and for non-finite input).
float tensor_fa(Tensor d) {
    float m = tensor_trace(d) / 3.0;
    vec3 a = d.diag - vec3(m);
    float off2 = dot(d.off, d.off);
    float dev = dot(a, a) + 2.0 * off2;
    float norm = dot(d.diag, d.diag) + 2.0 * off2;
    if (!(norm > 0.0)) {
        return 0.0;
    }
    return clamp(sqrt(1.5 * dev / norm), 0.0, 1.0);
}

// Closed-form eigenvalues (descending) in .xyz; the major eigenvector in `e1`.
vec3 tensor_eigen(Tensor d, out vec3 e1) {
    const float kTwoThirdsPi = 2.0943951023931957;
    float m = tensor_trace(d) / 3.0;
    vec3 a = d.diag - vec3(m);
    float p1 = dot(d.off, d.off);
    float p = sqrt((dot(a, a) + 2.0 * p1) / 6.0);
    vec3 ad = abs(d.diag), ao = abs(d.off);
    float scale = max(max(max(ad.x, ad.y), max(ad.z, ao.x)), max(ao.y, ao.z));
    e1 = vec3(1.0, 0.0, 0.0);
    if (!(p > scale * 1e-6)) {
        return vec3(m);
    }
    float ip = 1.0 / p;
    vec3 b = a * ip;
    vec3 bo = d.off * ip;  // xy xz yz
    float det = b.x * (b.y * b.z - bo.z * bo.z) - bo.x * (bo.x * b.z - bo.z * bo.y) +
                bo.y * (bo.x * bo.z - b.y * bo.y);
    float phi = acos(clamp(det * 0.5, -1.0, 1.0)) / 3.0;
    float l1 = m + 2.0 * p * cos(phi);
    float l3 = m + 2.0 * p * cos(phi + kTwoThirdsPi);
    float l2 = 3.0 * m - l1 - l3;
    vec3 r0 = vec3(d.diag.x - l1, d.off.x, d.off.y);
    vec3 r1 = vec3(d.off.x, d.diag.y - l1, d.off.z);
    vec3 r2 = vec3(d.off.y, d.off.z, d.diag.z - l1);
    vec3 c01 = cross(r0, r1);
    vec3 c02 = cross(r0, r2);
    vec3 c12 = cross(r1, r2);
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
    if (bn > 0.0) {
        e1 = best * inversesqrt(bn);
    }
    return vec3(l1, l2, l3);
}
