#include "core/nifti_io.hpp"

#include <gtest/gtest.h>

#include <unistd.h>

#include <filesystem>
#include <fstream>

namespace tc {
namespace {

std::string temp(const std::string& name) {
    return (std::filesystem::temp_directory_path() /
            ("tensorcast_nifti_" + std::to_string(::getpid()) + "_" + name))
        .string();
}

TEST(NiftiIo, RoundTripsA4dFloatVolume) {
    NiftiVolume v;
    v.dims = {4, 3, 2, 5};
    v.data.resize(4 * 3 * 2 * 5);
    for (std::size_t i = 0; i < v.data.size(); ++i)
        v.data[i] = 0.5f * static_cast<float>(i) - 7.0f;
    for (const std::string ext : {".nii", ".nii.gz"}) {
        const std::string path = temp("rt" + ext);
        ASSERT_TRUE(write_nifti(path, v));
        auto back = read_nifti(path);
        ASSERT_TRUE(back) << back.error();
        EXPECT_EQ(back->dims, v.dims);
        EXPECT_EQ(back->data, v.data);
        EXPECT_EQ(back->voxels_per_volume(), 24u);
        std::filesystem::remove(path);
    }
}

TEST(NiftiIo, ErrorsNameTheFile) {
    auto missing = read_nifti("/nonexistent/dwi.nii.gz");
    ASSERT_FALSE(missing);
    EXPECT_NE(missing.error().find("/nonexistent/dwi.nii.gz"), std::string::npos);
    const std::string junk = temp("junk.nii");
    std::ofstream(junk) << "this is not a NIfTI file at all, not even close to 348 bytes";
    auto bad = read_nifti(junk);
    ASSERT_FALSE(bad);
    EXPECT_NE(bad.error().find(junk), std::string::npos) << bad.error();
    std::filesystem::remove(junk);
    NiftiVolume wrong;
    wrong.dims = {2, 2, 2, 1};
    wrong.data.resize(3);
    EXPECT_FALSE(write_nifti(temp("wrong.nii"), wrong));
}

TEST(NiftiIo, RealScanGeometry) {
    const std::string path = TENSORCAST_SHARED_DATA_DIR "/philips_dwi/dwi.nii.gz";
    if (!std::filesystem::exists(path))
        GTEST_SKIP() << path << " is absent";
    auto v = read_nifti(path);
    ASSERT_TRUE(v) << v.error();
    EXPECT_EQ(v->dims, (std::array<std::int64_t, 4>{112, 112, 32, 17}));
    EXPECT_NEAR(v->voxel_mm.x, 2.0, 1e-3);
    auto h = read_nifti_header(path, {});
    ASSERT_TRUE(h) << h.error();
    EXPECT_EQ(h->transform_source, "sform (scanner)");  // dcm2niix writes a scanner frame
    // The affine's columns have the voxel sizes as lengths.
    EXPECT_NEAR(glm::length(glm::dvec3(v->voxel_to_world[0])), 2.0, 1e-3);
}

}  // namespace
}  // namespace tc
