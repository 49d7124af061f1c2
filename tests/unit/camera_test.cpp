#include "raycast/camera.hpp"

#include <gtest/gtest.h>

namespace tc {
namespace {

TEST(Camera, CentrePixelLooksAtTheTarget) {
    protocol::Camera c;
    c.eye = {10, 20, 300};
    c.target = {10, 20, 0};
    c.up = {0, 1, 0};
    const auto cam = make_camera(c, 101, 51);
    const Ray r = pixel_ray(cam, 50, 25);  // the exact centre of an odd-sized image
    EXPECT_NEAR(r.direction.z, -1.0, 1e-9);
    EXPECT_NEAR(r.origin.z, 300.0, 1e-9);
    // Right of the image is +x (up = +y, looking down -z); top of the image is +y.
    EXPECT_GT(pixel_ray(cam, 100, 25).direction.x, 0.0);
    EXPECT_GT(pixel_ray(cam, 50, 0).direction.y, 0.0);
}

TEST(Camera, FrameBoxKeepsEveryCornerInView) {
    const glm::dvec3 lo{-80, -96, -72}, hi{80, 96, 72};
    for (auto [w, h] : {std::pair{640, 480}, std::pair{200, 600}, std::pair{512, 512}}) {
        const protocol::Camera c = frame_box(lo, hi, static_cast<double>(w) / h);
        const auto cam = make_camera(c, w, h);
        for (int k = 0; k < 8; ++k) {
            const glm::dvec3 p{(k & 1) ? hi.x : lo.x, (k & 2) ? hi.y : lo.y, (k & 4) ? hi.z : lo.z};
            glm::dvec4 clip = cam.projection * cam.view * glm::dvec4(p, 1.0);
            clip /= clip.w;
            EXPECT_LE(std::abs(clip.x), 1.0);
            EXPECT_LE(std::abs(clip.y), 1.0);
        }
    }
}

TEST(Camera, BoxIntersection) {
    double t0, t1;
    EXPECT_TRUE(intersect_box({{0, 0, 10}, {0, 0, -1}}, {-1, -1, -1}, {1, 1, 1}, t0, t1));
    EXPECT_DOUBLE_EQ(t0, 9.0);
    EXPECT_DOUBLE_EQ(t1, 11.0);
    EXPECT_FALSE(intersect_box({{5, 0, 10}, {0, 0, -1}}, {-1, -1, -1}, {1, 1, 1}, t0, t1));
    EXPECT_FALSE(intersect_box({{0, 0, 10}, {0, 0, 1}}, {-1, -1, -1}, {1, 1, 1}, t0, t1));
}

}  // namespace
}  // namespace tc
