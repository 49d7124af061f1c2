#include "core/datasets.hpp"

#include <gtest/gtest.h>

#include <filesystem>
#include <fstream>

namespace tc {
namespace {

std::string write_temp(const std::string& name, const std::string& text) {
    const auto path = std::filesystem::temp_directory_path() /
                      ("tensorcast_test_" + std::to_string(::getpid()) + "_" + name);
    std::ofstream(path) << text;
    return path.string();
}

TEST(Catalogue, ReadsPhantomEntries) {
    const auto path = write_temp("ok.json", R"({"datasets":[
        {"id":"coarse","title":"Coarse","kind":"phantom","dims":[20,24,18],"spacing_mm":8},
        {"id":"fine.1","kind":"phantom","mri_factor":1}]})");
    auto c = read_catalog(path);
    ASSERT_TRUE(c) << c.error();
    ASSERT_EQ(c->size(), 2u);
    EXPECT_EQ((*c)[0].id, "coarse");
    EXPECT_EQ((*c)[0].phantom.dims, glm::ivec3(20, 24, 18));
    EXPECT_EQ((*c)[0].phantom.spacing_mm, 8.0);
    EXPECT_EQ((*c)[1].title, "fine.1");
    EXPECT_EQ((*c)[1].phantom.mri_factor, 1);
    std::filesystem::remove(path);
}

TEST(Catalogue, ErrorsNameTheFileAndTheEntry) {
    struct Case {
        const char* text;
        const char* expect;
    };
    for (const Case& c : {
             Case{"{", "not valid JSON"},
             Case{R"({"sets":[]})", "\"datasets\""},
             Case{R"({"datasets":[{"kind":"phantom"}]})", "datasets[0]: \"id\""},
             Case{R"({"datasets":[{"id":"a b","kind":"phantom"}]})", "datasets[0]: \"id\""},
             Case{R"({"datasets":[{"id":"phantom","kind":"phantom"}]})", "used twice"},
             Case{R"({"datasets":[{"id":"a","kind":"phantom"},{"id":"a","kind":"phantom"}]})",
                  "datasets[1]: id \"a\" is used twice"},
             Case{R"({"datasets":[{"id":"a","kind":"nifti"}]})", "kind \"nifti\""},
             Case{R"({"datasets":[{"id":"a"}]})", "\"kind\" must be a string"},
             Case{R"({"datasets":[{"id":"a","kind":7}]})", "\"kind\" must be a string"},
             Case{R"({"datasets":[{"id":"a","kind":"phantom","title":[1]}]})", "\"title\""},
             Case{R"({"datasets":[{"id":"a","kind":"phantom","dims":[1,2,3]}]})", "\"dims\""},
             Case{R"({"datasets":[{"id":"a","kind":"phantom","spacing_mm":-1}]})", "spacing_mm"},
         }) {
        const auto path = write_temp("bad.json", c.text);
        auto r = read_catalog(path);
        ASSERT_FALSE(r) << c.text;
        EXPECT_NE(r.error().find(path), std::string::npos) << r.error();
        EXPECT_NE(r.error().find(c.expect), std::string::npos) << r.error();
        std::filesystem::remove(path);
    }
    auto missing = read_catalog("/nonexistent/catalog.json");
    ASSERT_FALSE(missing);
    EXPECT_NE(missing.error().find("/nonexistent/catalog.json"), std::string::npos);
}

TEST(Datasets, AnisotropicBoundsAreTheCellsOfTheAnisotropicVoxels) {
    TensorVolume v;
    v.grid = centred_grid({5, 6, 4}, 2.0);  // centres at x = -4..4, y = -5..5, z = -3..3
    v.components.assign(v.grid.voxel_count() * 6, 0.0f);
    for (std::size_t i = 0; i < v.grid.voxel_count(); ++i) {
        v.set(i, isotropic_tensor(1e-3f));  // isotropic everywhere: not content
    }
    glm::dvec3 lo, hi;
    EXPECT_FALSE(anisotropic_bounds(v, kContentFa, lo, hi));
    v.set(v.grid.index(1, 2, 3), prolate_tensor(glm::vec3(0, 0, 1), 1.7e-3f, 0.3e-3f));
    v.set(v.grid.index(3, 4, 3), prolate_tensor(glm::vec3(1, 0, 0), 1.7e-3f, 0.3e-3f));
    ASSERT_TRUE(anisotropic_bounds(v, kContentFa, lo, hi));
    EXPECT_EQ(lo, glm::dvec3(-3.0, -2.0, 2.0));  // cell of voxel (1, 2, 3)
    EXPECT_EQ(hi, glm::dvec3(3.0, 4.0, 4.0));    // cell of voxel (3, 4, 3)
}

TEST(Datasets, DefaultViewFramesThePhantomsBundles) {
    const auto d = build_dataset(builtin_phantom_entry());
    const PhantomGeometry g;
    EXPECT_LE(d->content_lo.z, g.cst_z0);
    EXPECT_GE(d->content_hi.z, g.cst_z1);
    EXPECT_LE(d->content_lo.x, -g.cst_x - g.cst_tube + 1.0);
    EXPECT_LE(d->content_lo.y, -g.cing_half);
    EXPECT_GE(d->content_hi.y, g.cing_half);
    // Much tighter than the grid: the bundles, not the empty head around them.
    EXPECT_LT(d->content_hi.x - d->content_lo.x, 0.6 * (d->bounds_hi.x - d->bounds_lo.x));
}

TEST(DatasetStore, OffersThePhantomAndBuildsOnFirstUse) {
    DatasetEntry small{"small", "Small", {}};
    small.phantom.dims = {12, 14, 10};
    small.phantom.spacing_mm = 12.0;
    DatasetStore store({small});
    const auto list = store.list();
    ASSERT_EQ(list.size(), 2u);
    EXPECT_EQ(list[0].id, "phantom");
    EXPECT_TRUE(store.contains("small"));
    auto a = store.get("small");
    ASSERT_TRUE(a);
    auto b = store.get("small");
    ASSERT_TRUE(b);
    EXPECT_EQ(a->get(), b->get());  // shared, built once
    EXPECT_EQ((*a)->phantom.dti.grid.dims, glm::ivec3(12, 14, 10));
    const auto info = (*a)->describe();
    EXPECT_EQ(info.dims, (std::array<int, 3>{12, 14, 10}));
    EXPECT_NEAR(info.bounds_max.x, 72.0f, 1e-4f);
    // The default view frames the anisotropic content, which lies inside the grid's box.
    for (int axis = 0; axis < 3; ++axis) {
        EXPECT_GE((*a)->content_lo[axis], (*a)->bounds_lo[axis]);
        EXPECT_LE((*a)->content_hi[axis], (*a)->bounds_hi[axis]);
    }
    auto none = store.get("nope");
    ASSERT_FALSE(none);
    EXPECT_EQ(none.error().code, protocol::ErrorCode::unknown_dataset);
}

}  // namespace
}  // namespace tc
