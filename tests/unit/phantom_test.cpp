// Invariants of the synthetic phantom: symmetry, ground truth, isotropic regions, the MRI.
#include "volume/phantom.hpp"

#include <gtest/gtest.h>

#include <map>

#include "raycast/tensor_math.hpp"
#include "raycast/tensor_solvers.hpp"

namespace tc {
namespace {

/// The default phantom is generated once for the suite (about half a million voxels).
const Phantom& phantom() {
    static const Phantom p = make_phantom();
    return p;
}

TEST(Phantom, DefaultGridsAreBrainLike) {
    const Phantom& p = phantom();
    EXPECT_EQ(p.dti.grid.dims, glm::ivec3(80, 96, 72));
    EXPECT_DOUBLE_EQ(p.dti.grid.spacing().x, 2.0);
    EXPECT_EQ(p.t1.grid.dims, glm::ivec3(160, 192, 144));
    EXPECT_DOUBLE_EQ(p.t1.grid.spacing().x, 1.0);
    glm::dvec3 lo1, hi1, lo2, hi2;
    p.dti.grid.world_bounds(lo1, hi1);
    p.t1.grid.world_bounds(lo2, hi2);
    for (int a = 0; a < 3; ++a) {  // same head: identical world extents
        EXPECT_NEAR(lo1[a], lo2[a], 1e-9);
        EXPECT_NEAR(hi1[a], hi2[a], 1e-9);
        EXPECT_NEAR(lo1[a], -hi1[a], 1e-9);  // centred on the origin
    }
}

TEST(Phantom, IsDeterministic) {
    PhantomParams small;
    small.dims = {20, 24, 18};
    small.spacing_mm = 8.0;
    const Phantom a = make_phantom(small), b = make_phantom(small);
    EXPECT_EQ(a.dti.components, b.dti.components);
    EXPECT_EQ(a.t1.values, b.t1.values);
}

TEST(Phantom, MirrorSymmetricAcrossTheMidSagittalPlane) {
    const Phantom& p = phantom();
    const auto& g = p.dti.grid;
    std::size_t checked = 0;
    for (int k = 0; k < g.dims.z; ++k) {
        for (int j = 0; j < g.dims.y; ++j) {
            for (int i = 0; i < g.dims.x / 2; ++i) {
                const auto a = p.dti.at(g.index(i, j, k));
                const auto b = p.dti.at(g.index(g.dims.x - 1 - i, j, k));
                // Reflection x -> -x: D' = M D M with M = diag(-1, 1, 1).
                ASSERT_EQ(a.xx, b.xx);
                ASSERT_EQ(a.yy, b.yy);
                ASSERT_EQ(a.zz, b.zz);
                ASSERT_EQ(a.yz, b.yz);
                ASSERT_EQ(a.xy, -b.xy);
                ASSERT_EQ(a.xz, -b.xz);
                ++checked;
            }
        }
    }
    EXPECT_EQ(checked, g.voxel_count() / 2);
    const auto& m = p.t1.grid;
    for (int k = 0; k < m.dims.z; k += 3) {
        for (int j = 0; j < m.dims.y; j += 3) {
            for (int i = 0; i < m.dims.x / 2; ++i) {
                ASSERT_EQ(p.t1.values[m.index(i, j, k)],
                          p.t1.values[m.index(m.dims.x - 1 - i, j, k)]);
            }
        }
    }
}

TEST(Phantom, GroundTruthDirectionsMatchTheTensors) {
    const Phantom& p = phantom();
    std::map<Bundle, int> pure;
    for (std::size_t v = 0; v < p.truth.size(); ++v) {
        const VoxelTruth& t = p.truth[v];
        if (t.label != TissueLabel::bundle || t.primary_weight < 0.99f)
            continue;
        const auto d = p.dti.at(v);
        const auto e = eigen_robust(Tensor6<double>{d.xx, d.xy, d.xz, d.yy, d.yz, d.zz});
        ASSERT_GT(std::abs(glm::dot(e.e1, glm::dvec3(t.primary_dir))), 0.9999)
            << "voxel " << v << " bundle " << static_cast<int>(t.primary);
        ASSERT_NEAR(fractional_anisotropy(d), 0.8, 0.01);  // (1.7, 0.3, 0.3)e-3 gives FA 0.8
        ++pure[t.primary];
    }
    // Every bundle is present, and the paired ones equally on both sides.
    for (Bundle b : {Bundle::corpus_callosum, Bundle::cst_left, Bundle::cst_right,
                     Bundle::cingulum_left, Bundle::cingulum_right}) {
        EXPECT_GT(pure[b], 100) << static_cast<int>(b);
    }
    EXPECT_EQ(pure[Bundle::cst_left], pure[Bundle::cst_right]);
    EXPECT_EQ(pure[Bundle::cingulum_left], pure[Bundle::cingulum_right]);
}

TEST(Phantom, ColoursFollowTheClinicalConvention) {
    // Corpus callosum at the midline runs left-right (red); CST superior-inferior (blue);
    // cingulum anterior-posterior (green).
    const PhantomGeometry g;
    auto e1_at = [&](glm::dvec3 p) { return eigen_robust(sample_phantom(g, p).tensor).e1; };
    const auto cc = glm::abs(e1_at({0.0, 0.0, g.cc_centre_z - g.cc_radius}));
    EXPECT_GT(cc.x, 0.999);
    const auto cst = glm::abs(e1_at({g.cst_x, g.cst_y, -20.0}));
    EXPECT_GT(cst.z, 0.999);
    const auto cing = glm::abs(e1_at({-g.cing_x, 0.0, g.cing_z}));
    EXPECT_GT(cing.y, 0.999);
}

TEST(Phantom, CrossingRegionsHoldTwoBundles) {
    const Phantom& p = phantom();
    int crossings[2] = {0, 0};
    for (std::size_t v = 0; v < p.truth.size(); ++v) {
        const VoxelTruth& t = p.truth[v];
        if (t.label != TissueLabel::crossing)
            continue;
        const bool cc_cst =
            (t.primary == Bundle::corpus_callosum &&
             (t.secondary == Bundle::cst_left || t.secondary == Bundle::cst_right)) ||
            (t.secondary == Bundle::corpus_callosum &&
             (t.primary == Bundle::cst_left || t.primary == Bundle::cst_right));
        ASSERT_TRUE(cc_cst) << "only the callosum crosses the corticospinal tracts";
        const bool left = t.primary == Bundle::cst_left || t.secondary == Bundle::cst_left;
        ++crossings[left ? 0 : 1];
        // The major eigenvector lies in the plane of the two fibre directions.
        const auto d = p.dti.at(v);
        const auto e = eigen_robust(Tensor6<double>{d.xx, d.xy, d.xz, d.yy, d.yz, d.zz});
        const glm::dvec3 n =
            glm::normalize(glm::cross(glm::dvec3(t.primary_dir), glm::dvec3(t.secondary_dir)));
        EXPECT_LT(std::abs(glm::dot(e.e1, n)), 1e-3);
        // The angle between the bundles is about 60 degrees.
        const double cosang = std::abs(glm::dot(t.primary_dir, t.secondary_dir));
        EXPECT_NEAR(cosang, 0.5, 0.15);
    }
    EXPECT_GT(crossings[0], 5);
    EXPECT_EQ(crossings[0], crossings[1]);
}

TEST(Phantom, VentriclesAndTissueAreIsotropicAndOutsideIsZero) {
    const Phantom& p = phantom();
    const PhantomGeometry& g = p.geometry;
    int ventricle = 0, outside = 0;
    for (std::size_t v = 0; v < p.truth.size(); ++v) {
        const VoxelTruth& t = p.truth[v];
        const auto d = p.dti.at(v);
        if (t.label == TissueLabel::outside) {
            ASSERT_EQ(d.xx, 0.0f);
            ASSERT_EQ(d.xy, 0.0f);
            ASSERT_EQ(d.zz, 0.0f);
            ++outside;
        } else if (t.label == TissueLabel::ventricle && t.primary == Bundle::none) {
            ASSERT_LT(fractional_anisotropy(d), 1e-6);
            ASSERT_GT(d.trace() / 3.0, 0.45 * (g.csf + g.tissue));  // fluid diffuses fast
            ++ventricle;
        } else if (t.label == TissueLabel::tissue && t.primary == Bundle::none) {
            ASSERT_LT(fractional_anisotropy(d), 1e-6);
        }
    }
    EXPECT_GT(ventricle, 50);
    EXPECT_GT(outside, static_cast<int>(p.truth.size() / 10));
    // The ventricle centre holds pure CSF.
    const auto centre = sample_phantom(g, {g.vent_x, 0.0, g.vent_z}).tensor;
    EXPECT_NEAR(centre.xx, g.csf, 1e-12);
    EXPECT_NEAR(centre.xy, 0.0, 1e-12);
}

TEST(Phantom, T1HasACortexBoundary) {
    const Phantom& p = phantom();
    const PhantomGeometry& g = p.geometry;
    const double a = g.brain_semi_axes.x;
    // Along +x from the centre outwards.
    auto t1 = [&](double x) { return sample_phantom_t1(g, {x, 0.0, 0.0}); };
    EXPECT_EQ(t1(a - g.cortex_thickness - 1.0), g.t1_white);
    EXPECT_EQ(t1(a - 1.0), g.t1_grey);
    EXPECT_EQ(t1(a + 1.0), g.t1_csf);
    EXPECT_EQ(t1(a + 3.5), g.t1_skull);
    EXPECT_EQ(t1(a + 6.5), g.t1_scalp);
    EXPECT_EQ(t1(a + 10.0), 0.0);
    EXPECT_EQ(sample_phantom_t1(g, {g.vent_x, 0.0, g.vent_z}), g.t1_csf);
    // The generated grid has the same boundary: white -> grey between voxel centres 61.5 and 63.5.
    const auto& m = p.t1.grid;
    const int j = m.dims.y / 2, k = m.dims.z / 2;  // centres at y, z = -0.5 mm
    int first_grey = -1;
    for (int i = m.dims.x / 2; i < m.dims.x; ++i) {
        if (p.t1.values[m.index(i, j, k)] == static_cast<float>(g.t1_grey)) {
            first_grey = i;
            break;
        }
    }
    ASSERT_GE(first_grey, 0);
    const double x = m.world({first_grey, j, k}).x;
    EXPECT_GT(x, a - g.cortex_thickness - 1.0);
    EXPECT_LT(x, a - g.cortex_thickness + 1.0);
}

TEST(Phantom, RejectsBadParameters) {
    PhantomParams bad;
    bad.dims = {1, 10, 10};
    EXPECT_THROW(make_phantom(bad), std::invalid_argument);
    bad.dims = {10, 10, 10};
    bad.spacing_mm = 0.0;
    EXPECT_THROW(make_phantom(bad), std::invalid_argument);
}

}  // namespace
}  // namespace tc
