#include "core/cpu_raycast.hpp"

#include "core/tensor_solvers.hpp"

#include <algorithm>
#include <cmath>

namespace tc {

Tensor6<double> sample_tensor(const TensorVolume& v, const glm::dvec3& tex) {
    const glm::ivec3 n = v.grid.dims;
    const glm::dvec3 p = tex * glm::dvec3(n) - 0.5;
    const glm::dvec3 f = glm::floor(p);
    const glm::dvec3 w = p - f;
    const glm::ivec3 base(f);
    double acc[6] = {0, 0, 0, 0, 0, 0};
    for (int c = 0; c < 8; ++c) {
        const glm::ivec3 o{c & 1, (c >> 1) & 1, (c >> 2) & 1};
        const glm::ivec3 ijk = glm::clamp(base + o, glm::ivec3(0), n - 1);
        const double wt =
            (o.x ? w.x : 1.0 - w.x) * (o.y ? w.y : 1.0 - w.y) * (o.z ? w.z : 1.0 - w.z);
        const float* comp = &v.components[v.grid.index(ijk.x, ijk.y, ijk.z) * 6];
        for (int k = 0; k < 6; ++k)
            acc[k] += wt * comp[k];
    }
    return {acc[0], acc[1], acc[2], acc[3], acc[4], acc[5]};
}

double fa_ramp_opacity(double fa, const protocol::FaRamp& ramp) {
    const double t = std::clamp((fa - ramp.low) / (ramp.high - ramp.low), 0.0, 1.0);
    return t * ramp.max_opacity;
}

Image render_reference(const TensorVolume& volume, const protocol::Scene& scene,
                       const protocol::Camera& camera) {
    const int w = scene.viewport.width, h = scene.viewport.height;
    const CameraModel cam = make_camera(camera, w, h);
    const glm::dmat4 w2t = volume.grid.world_to_texture();
    const glm::dvec3 spacing = volume.grid.spacing();
    const double ref_step = std::min({spacing.x, spacing.y, spacing.z});
    const double step = ref_step / scene.samples_per_voxel;
    Image img;
    img.width = w;
    img.height = h;
    img.rgba.resize(static_cast<std::size_t>(w) * h * 4);
    const glm::dvec4 bg(scene.background[0], scene.background[1], scene.background[2],
                        scene.background[3]);
    for (int y = 0; y < h; ++y) {
        for (int x = 0; x < w; ++x) {
            const Ray ray = pixel_ray(cam, x, y);
            Ray tr{glm::dvec3(w2t * glm::dvec4(ray.origin, 1.0)),
                   glm::dvec3(w2t * glm::dvec4(ray.direction, 0.0))};
            glm::dvec3 acc(0.0);
            double alpha = 0.0;
            double t0, t1;
            if (intersect_box(tr, glm::dvec3(0.0), glm::dvec3(1.0), t0, t1)) {
                const int n = static_cast<int>(std::floor((t1 - t0) / step + 0.5));
                for (int i = 0; i < n; ++i) {
                    const double t = t0 + (i + 0.5) * step;
                    const Tensor6<double> d = sample_tensor(volume, tr.origin + tr.direction * t);
                    double a = fa_ramp_opacity(fractional_anisotropy(d), scene.fa_ramp);
                    if (a <= 0.0)
                        continue;
                    a = 1.0 - std::pow(1.0 - a, step / ref_step);
                    const glm::dvec3 colour = direction_colour(major_eigenvector(d));
                    acc += (1.0 - alpha) * a * colour;
                    alpha += (1.0 - alpha) * a;
                    if (alpha >= kEarlyTermination)
                        break;
                }
            }
            const glm::dvec3 premultiplied = acc + (1.0 - alpha) * bg.w * glm::dvec3(bg);
            const double out_alpha = alpha + (1.0 - alpha) * bg.w;
            const glm::dvec4 out(out_alpha > 0.0 ? premultiplied / out_alpha : glm::dvec3(0.0),
                                 out_alpha);
            std::uint8_t* px = &img.rgba[(static_cast<std::size_t>(y) * w + x) * 4];
            for (int c = 0; c < 4; ++c) {
                px[c] =
                    static_cast<std::uint8_t>(std::lround(std::clamp(out[c], 0.0, 1.0) * 255.0));
            }
        }
    }
    return img;
}

}  // namespace tc
