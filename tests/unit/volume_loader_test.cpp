// From files to world tensors: NIfTI data types and scaling, transform precedence, the tensor
// frames (checked against hand-derived matrices), every tensor layout against one known field,
// DWI fitted on load, masks, and the refusals (each naming the file and saying why).
#include "volume/volume_loader.hpp"

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <iomanip>
#include <limits>
#include <mutex>
#include <numbers>
#include <sstream>
#include <string>
#include <utility>
#include <vector>

#include <glm/matrix.hpp>

#include "volume/nifti_io.hpp"

namespace tc {
namespace {

namespace fs = std::filesystem;
using ::testing::AllOf;
using ::testing::AnyOf;
using ::testing::HasSubstr;

// ---------------------------------------------------------------------------------------------
// Geometry helpers (glm is column-major: m[column][row]).

glm::dmat3 rot_x(double deg) {
    const double a = deg * std::numbers::pi / 180.0, c = std::cos(a), s = std::sin(a);
    return glm::dmat3(1, 0, 0, 0, c, s, 0, -s, c);
}
glm::dmat3 rot_y(double deg) {
    const double a = deg * std::numbers::pi / 180.0, c = std::cos(a), s = std::sin(a);
    return glm::dmat3(c, 0, -s, 0, 1, 0, s, 0, c);
}
glm::dmat3 rot_z(double deg) {
    const double a = deg * std::numbers::pi / 180.0, c = std::cos(a), s = std::sin(a);
    return glm::dmat3(c, s, 0, -s, c, 0, 0, 0, 1);
}
glm::dmat3 diag(double a, double b, double c) {
    return glm::dmat3(a, 0, 0, 0, b, 0, 0, 0, c);
}
glm::dmat4 affine(const glm::dmat3& linear, const glm::dvec3& origin) {
    glm::dmat4 m(linear);
    m[3] = glm::dvec4(origin, 1.0);
    return m;
}

double max_abs_diff(const glm::dmat3& a, const glm::dmat3& b) {
    double d = 0.0;
    for (int c = 0; c < 3; ++c) {
        for (int r = 0; r < 3; ++r)
            d = std::max(d, std::abs(a[c][r] - b[c][r]));
    }
    return d;
}
double max_abs_diff(const glm::dmat4& a, const glm::dmat4& b) {
    double d = 0.0;
    for (int c = 0; c < 4; ++c) {
        for (int r = 0; r < 4; ++r)
            d = std::max(d, std::abs(a[c][r] - b[c][r]));
    }
    return d;
}
std::string str(const glm::dmat3& m) {
    std::ostringstream s;
    s << std::setprecision(10);
    for (int r = 0; r < 3; ++r) {
        s << (r ? " | " : "");
        for (int c = 0; c < 3; ++c)
            s << m[c][r] << (c < 2 ? " " : "");
    }
    return s.str();
}

glm::dmat3 to_mat(const Tensor6<double>& t) {
    return glm::dmat3(t.xx, t.xy, t.xz, t.xy, t.yy, t.yz, t.xz, t.yz, t.zz);
}
Tensor6<double> to_tensor(const glm::dmat3& m) {
    return {m[0][0], m[1][0], m[2][0], m[1][1], m[2][1], m[2][2]};
}
/// The tensor as seen in a frame F (F maps that frame's vectors to world): F^T D F.
Tensor6<double> into_frame(const Tensor6<double>& world, const glm::dmat3& f) {
    return to_tensor(glm::transpose(f) * to_mat(world) * f);
}

/// A field of known world tensors: prolate tensors whose direction turns from voxel to voxel,
/// and every seventh voxel isotropic. Values of the size of brain diffusivity (mm^2/s).
std::vector<Tensor6<double>> tensor_field(const glm::ivec3& dims) {
    std::vector<Tensor6<double>> out;
    for (int k = 0; k < dims.z; ++k) {
        for (int j = 0; j < dims.y; ++j) {
            for (int i = 0; i < dims.x; ++i) {
                const std::size_t idx = out.size();
                if (idx % 7 == 3) {
                    out.push_back(isotropic_tensor(0.8e-3 + 0.02e-3 * k));
                    continue;
                }
                const double theta = 0.45 * i + 0.3 * j + 0.1, phi = 0.55 * k + 0.25 * i - 0.2 * j;
                const glm::dvec3 d(std::sin(theta) * std::cos(phi), std::sin(theta) * std::sin(phi),
                                   std::cos(theta));
                out.push_back(
                    prolate_tensor(glm::normalize(d), 1.7e-3 + 0.01e-3 * i, 0.3e-3 + 0.01e-3 * j));
            }
        }
    }
    return out;
}

double largest_component(const std::vector<Tensor6<double>>& field) {
    double m = 0.0;
    for (const auto& t : field) {
        m = std::max({m, std::abs(t.xx), std::abs(t.xy), std::abs(t.xz), std::abs(t.yy),
                      std::abs(t.yz), std::abs(t.zz)});
    }
    return m;
}

/// The largest component error of `got` against `truth`, and where (for the failure message).
std::pair<double, std::string> worst_error(const TensorVolume& got,
                                           const std::vector<Tensor6<double>>& truth) {
    double worst = 0.0;
    std::string where = "none";
    for (std::size_t i = 0; i < truth.size(); ++i) {
        const Tensor6<float> g = got.at(i);
        const Tensor6<double>& t = truth[i];
        const double e[6] = {g.xx - t.xx, g.xy - t.xy, g.xz - t.xz,
                             g.yy - t.yy, g.yz - t.yz, g.zz - t.zz};
        for (int c = 0; c < 6; ++c) {
            if (!(std::abs(e[c]) <= worst)) {
                worst = std::isnan(e[c]) ? std::numeric_limits<double>::infinity() : std::abs(e[c]);
                std::ostringstream s;
                s << "voxel " << i << " component " << c << " (got " << g.xx << " " << g.xy << " "
                  << g.xz << " " << g.yy << " " << g.yz << " " << g.zz << ", want " << t.xx << " "
                  << t.xy << " " << t.xz << " " << t.yy << " " << t.yz << " " << t.zz << ")";
                where = s.str();
            }
        }
    }
    return {worst, where};
}

#define EXPECT_TENSORS_NEAR(got, truth, tol)                       \
    do {                                                           \
        ASSERT_EQ((got).components.size(), (truth).size() * 6);    \
        const auto [worst_, where_] = worst_error((got), (truth)); \
        EXPECT_LE(worst_, (tol)) << "worst at " << where_;         \
    } while (0)

// ---------------------------------------------------------------------------------------------
// Files.

RawVolume raw_volume(const glm::ivec3& dims, std::int64_t components, const glm::dmat4& a,
                     std::vector<float> data) {
    RawVolume v;
    v.header.dims = {dims.x, dims.y, dims.z};
    v.header.components = components;
    v.header.voxel_to_world = a;
    v.data = std::move(data);
    return v;
}

/// Component-major data from a function of (component, voxel).
template <class F>
std::vector<float> component_major(std::size_t voxels, std::size_t components, F value) {
    std::vector<float> d(voxels * components);
    for (std::size_t c = 0; c < components; ++c) {
        for (std::size_t i = 0; i < voxels; ++i)
            d[c * voxels + i] = static_cast<float>(value(c, i));
    }
    return d;
}

std::vector<char> read_bytes(const std::string& path) {
    std::ifstream in(path, std::ios::binary);
    return std::vector<char>(std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>());
}
void write_bytes(const std::string& path, const std::vector<char>& bytes) {
    std::ofstream out(path, std::ios::binary | std::ios::trunc);
    out.write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
}
/// Overwrites a little-endian int16 of a NIfTI-1 header (the test machine is little-endian).
void patch_i16(const std::string& path, std::size_t offset, std::int16_t value) {
    auto b = read_bytes(path);
    ASSERT_GE(b.size(), offset + 2);
    std::memcpy(&b[offset], &value, 2);
    write_bytes(path, b);
}
void write_text(const std::string& path, const std::string& text) {
    std::ofstream(path, std::ios::trunc) << text;
}

class VolumeLoader : public ::testing::Test {
  protected:
    void SetUp() override {
        const auto* info = ::testing::UnitTest::GetInstance()->current_test_info();
        dir_ = fs::temp_directory_path() /
               ("tensorcast_loader_" + std::to_string(::getpid()) + "_" + info->name());
        fs::remove_all(dir_);
        fs::create_directories(dir_);
    }
    void TearDown() override {
        std::error_code ec;
        fs::remove_all(dir_, ec);
    }
    std::string file(const std::string& name) const { return (dir_ / name).string(); }

    /// Writes a NIfTI; fails the test when the writer refuses.
    std::string nifti(const std::string& name, const RawVolume& v,
                      const NiftiWriteOptions& o = {}) const {
        const std::string path = file(name);
        auto ok = write_nifti_volume(path, v, o);
        EXPECT_TRUE(ok) << ok.error();
        return path;
    }

    /// A 4x4x4 float32 scalar volume of small positive values.
    std::string small_scalar(const std::string& name, glm::ivec3 dims = {4, 4, 4}) const {
        const std::size_t n = static_cast<std::size_t>(dims.x * dims.y * dims.z);
        return nifti(name, raw_volume(dims, 1, glm::dmat4(1.0),
                                      component_major(n, 1, [](std::size_t, std::size_t i) {
                                          return 1.0 + static_cast<double>(i);
                                      })));
    }

    /// A DWI series of `bvals.size()` volumes of constant positive signal, and gradient files
    /// with the given text (no fit is expected to succeed or fail from the signal).
    struct Dwi {
        std::string dwi, bval, bvec;
    };
    Dwi dwi_files(std::size_t volumes, const std::string& bval_text,
                  const std::string& bvec_text) const {
        Dwi d{file("dwi.nii.gz"), file("dwi.bval"), file("dwi.bvec")};
        const std::size_t n = 2 * 2 * 2;
        nifti("dwi.nii.gz",
              raw_volume({2, 2, 2}, static_cast<std::int64_t>(volumes), glm::dmat4(1.0),
                         component_major(n, volumes, [](std::size_t c, std::size_t) {
                             return c == 0 ? 1000.0 : 400.0;
                         })));
        write_text(d.bval, bval_text);
        write_text(d.bvec, bvec_text);
        return d;
    }

    std::expected<TensorVolume, std::string> load(const TensorSource& s,
                                                  const ReadLimits& limits = {}) {
        report_ = {};
        return load_tensor_volume(s, limits, {}, report_);
    }

    fs::path dir_;
    LoadReport report_;
};

// A world tensor field on an oblique grid, shared by the layout tests.
/// Tensors as MRtrix stores them: component-major D11 D22 D33 D12 D13 D23.
template <class T>
std::vector<float> mrtrix_order(const std::vector<Tensor6<T>>& truth) {
    const std::size_t n = truth.size();
    std::vector<float> out(n * 6);
    for (std::size_t i = 0; i < n; ++i) {
        const auto& t = truth[i];
        const double v[6] = {t.xx, t.yy, t.zz, t.xy, t.xz, t.yz};
        for (std::size_t c = 0; c < 6; ++c)
            out[c * n + i] = static_cast<float>(v[c]);
    }
    return out;
}

struct Field {
    glm::ivec3 dims{6, 5, 4};
    glm::dmat3 rotation = rot_z(30.0);
    glm::dmat4 a = affine(rot_z(30.0) * diag(2, 2, 3), {-12.5, 20.0, 7.25});
    std::vector<Tensor6<double>> truth = tensor_field({6, 5, 4});
    std::size_t voxels() const { return truth.size(); }
    double tol() const { return 1e-6 * largest_component(truth); }
};

// =============================================================================================
// 1. Scalar NIfTI data types and scaling.

struct TypeCase {
    int code;
    const char* name;
    std::size_t bytes;
    double lo, hi;  // stored values used (exact in float after slope 2.5, inter -3)
};

TEST_F(VolumeLoader, ScalarNiftiDataTypesApplySlopeAndIntercept) {
    const TypeCase cases[] = {
        {2, "uint8", 1, 0, 255},
        {256, "int8", 1, -128, 127},
        {4, "int16", 2, -32768, 32767},
        {512, "uint16", 2, 0, 65535},
        {8, "int32", 4, -1000000, 1000000},
        {768, "uint32", 4, 0, 2000000},
        {16, "float32", 4, -5000, 5000},
        {64, "float64", 8, -5000, 5000},
    };
    const glm::ivec3 dims{5, 4, 3};
    const std::size_t n = 60;
    for (const TypeCase& t : cases) {
        SCOPED_TRACE(t.name);
        // Stored integers: the two extremes, then a spread between them.
        std::vector<double> stored(n);
        for (std::size_t i = 0; i < n; ++i) {
            stored[i] = i == 0 ? t.lo
                        : i == 1
                            ? t.hi
                            : std::round(t.lo + (t.hi - t.lo) * static_cast<double>((i * 37) % n) /
                                                    static_cast<double>(n));
        }
        std::vector<float> values(n);
        for (std::size_t i = 0; i < n; ++i)
            values[i] = static_cast<float>(stored[i] * 2.5 - 3.0);
        NiftiWriteOptions o;
        o.datatype = t.code;
        o.scl_slope = 2.5;
        o.scl_inter = -3.0;
        const std::string path =
            nifti(std::string(t.name) + ".nii", raw_volume(dims, 1, glm::dmat4(1.0), values), o);
        auto v = read_volume(path);
        ASSERT_TRUE(v) << v.error();
        EXPECT_EQ(v->header.datatype, t.name);
        EXPECT_EQ(v->header.format, "NIfTI-1");
        EXPECT_EQ(v->header.data_bytes, n * t.bytes);  // stored at the type's width
        EXPECT_EQ(v->header.scl_slope, 2.5);
        EXPECT_EQ(v->header.scl_inter, -3.0);
        EXPECT_EQ(fs::file_size(path), 352u + n * t.bytes);
        ASSERT_EQ(v->data.size(), n);
        for (std::size_t i = 0; i < n; ++i) {
            EXPECT_EQ(v->data[i], static_cast<float>(stored[i] * 2.5 - 3.0))
                << "voxel " << i << " stored " << stored[i];
        }
    }
}

TEST_F(VolumeLoader, ScalarNiftiSlopeZeroMeansNoScaling) {
    // The standard: scl_slope 0 means the stored values are the values (the intercept too is
    // then ignored).
    const std::size_t n = 60;
    std::vector<float> values(n);
    for (std::size_t i = 0; i < n; ++i)
        values[i] = static_cast<float>(static_cast<int>(i) * 3 - 50);
    for (int code : {4, 16}) {
        SCOPED_TRACE(code);
        NiftiWriteOptions o;
        o.datatype = code;
        o.scl_slope = 0.0;
        o.scl_inter = 7.0;
        const std::string path = nifti("noscale" + std::to_string(code) + ".nii",
                                       raw_volume({5, 4, 3}, 1, glm::dmat4(1.0), values), o);
        auto v = read_volume(path);
        ASSERT_TRUE(v) << v.error();
        EXPECT_EQ(v->header.scl_slope, 1.0);
        EXPECT_EQ(v->header.scl_inter, 0.0);
        EXPECT_EQ(v->data, values);
    }
}

TEST_F(VolumeLoader, Nifti2AndGzipReadTheSame) {
    const std::size_t n = 60;
    std::vector<float> values(n);
    for (std::size_t i = 0; i < n; ++i)  // stored integers: exact through slope and intercept
        values[i] = static_cast<float>((static_cast<double>(i) - 30.0) * 2.5 - 3.0);
    const glm::dmat4 a = affine(rot_z(30.0) * diag(2, 2, 3), {1, 2, 3});
    struct Case {
        const char* name;
        bool nifti2;
        const char* format;
    };
    for (const Case c : {Case{"v2.nii", true, "NIfTI-2"}, Case{"v1.nii.gz", false, "NIfTI-1"},
                         Case{"v2.nii.gz", true, "NIfTI-2"}}) {
        SCOPED_TRACE(c.name);
        NiftiWriteOptions o;
        o.nifti2 = c.nifti2;
        o.datatype = 16;
        o.scl_slope = 2.5;
        o.scl_inter = -3.0;
        const std::string path = nifti(c.name, raw_volume({5, 4, 3}, 1, a, values), o);
        auto v = read_volume(path);
        ASSERT_TRUE(v) << v.error();
        EXPECT_EQ(v->header.format, c.format);
        EXPECT_EQ(v->header.datatype, "float32");
        EXPECT_EQ(v->header.dims, (std::array<std::int64_t, 3>{5, 4, 3}));
        EXPECT_EQ(v->data, values);
        // NIfTI-2 keeps the sform in double; NIfTI-1 in float.
        EXPECT_LT(max_abs_diff(v->header.voxel_to_world, a), c.nifti2 ? 1e-12 : 1e-5);
    }
}

// =============================================================================================
// 2. Transform precedence and voxel sizes.

TEST_F(VolumeLoader, QformIsUsedWhenThereIsNoSform) {
    const glm::dmat4 s = affine(rot_z(30.0) * diag(2, 2, 3), {-12.5, 20.0, 7.25});
    const glm::dmat4 q = affine(rot_x(-20.0) * diag(1.5, 2.5, 3.5), {4.0, -5.0, 6.0});
    NiftiWriteOptions o;
    o.sform_code = 0;
    o.qform_code = 1;
    o.qform_to_world = q;
    const std::string path = nifti("q.nii", raw_volume({5, 4, 3}, 1, s, std::vector<float>(60)), o);
    auto h = read_volume_header(path);
    ASSERT_TRUE(h) << h.error();
    // The quaternion is stored in float: 1e-5 of the 3.5 mm columns.
    EXPECT_LT(max_abs_diff(h->voxel_to_world, q), 1e-5) << h->transform_source;
    EXPECT_TRUE(h->transform_source.starts_with("qform")) << h->transform_source;
    EXPECT_NEAR(h->voxel_mm.x, 1.5, 1e-6);
    EXPECT_NEAR(h->voxel_mm.y, 2.5, 1e-6);
    EXPECT_NEAR(h->voxel_mm.z, 3.5, 1e-6);

    // The same with the qform taken from the volume's own affine.
    NiftiWriteOptions own;
    own.sform_code = 0;
    const std::string path2 =
        nifti("q2.nii", raw_volume({5, 4, 3}, 1, s, std::vector<float>(60)), own);
    auto h2 = read_volume_header(path2);
    ASSERT_TRUE(h2) << h2.error();
    EXPECT_LT(max_abs_diff(h2->voxel_to_world, s), 1e-5);
    EXPECT_TRUE(h2->transform_source.starts_with("qform")) << h2->transform_source;
}

TEST_F(VolumeLoader, SformWinsOverADifferentQform) {
    const glm::dmat4 s = affine(rot_z(30.0) * diag(2, 2, 3), {-12.5, 20.0, 7.25});
    const glm::dmat4 q = affine(rot_y(45.0) * diag(2, 2, 3), {0.0, 0.0, 0.0});
    NiftiWriteOptions o;
    o.sform_code = 1;
    o.qform_code = 1;
    o.qform_to_world = q;
    const std::string path = nifti("s.nii", raw_volume({5, 4, 3}, 1, s, std::vector<float>(60)), o);
    auto h = read_volume_header(path);
    ASSERT_TRUE(h) << h.error();
    EXPECT_LT(max_abs_diff(h->voxel_to_world, s), 1e-5);
    EXPECT_GT(max_abs_diff(h->voxel_to_world, q), 1.0);
    EXPECT_TRUE(h->transform_source.starts_with("sform")) << h->transform_source;
    EXPECT_EQ(h->transform_source, "sform (scanner)");
}

TEST_F(VolumeLoader, NoTransformCodesMeanVoxelSizesOnly) {
    const glm::dmat4 s = affine(rot_z(30.0) * diag(2, 2, 3), {-12.5, 20.0, 7.25});
    NiftiWriteOptions o;
    o.sform_code = 0;
    o.qform_code = 0;
    const std::string path = nifti("n.nii", raw_volume({5, 4, 3}, 1, s, std::vector<float>(60)), o);
    auto h = read_volume_header(path);
    ASSERT_TRUE(h) << h.error();
    const glm::dmat4 want = affine(diag(2, 2, 3), {0, 0, 0});
    EXPECT_LT(max_abs_diff(h->voxel_to_world, want), 1e-6) << h->transform_source;
    EXPECT_THAT(h->transform_source, HasSubstr("voxel sizes only"));
}

TEST_F(VolumeLoader, AnisotropicVoxelSpacingReadsBack) {
    const glm::dmat4 a = affine(diag(1, 1, 5), {-3, -2, -10});
    const std::string path =
        nifti("aniso.nii", raw_volume({5, 4, 3}, 1, a, std::vector<float>(60)));
    auto h = read_volume_header(path);
    ASSERT_TRUE(h) << h.error();
    EXPECT_NEAR(h->voxel_mm.x, 1.0, 1e-9);
    EXPECT_NEAR(h->voxel_mm.y, 1.0, 1e-9);
    EXPECT_NEAR(h->voxel_mm.z, 5.0, 1e-9);
    LoadReport report;
    auto v = load_scalar_volume(path, {}, {}, report);
    ASSERT_TRUE(v) << v.error();
    const glm::dvec3 sp = v->grid.spacing();
    EXPECT_NEAR(sp.x, 1.0, 1e-9);
    EXPECT_NEAR(sp.y, 1.0, 1e-9);
    EXPECT_NEAR(sp.z, 5.0, 1e-9);
    EXPECT_EQ(v->grid.dims, glm::ivec3(5, 4, 3));
    EXPECT_NEAR(v->grid.world({0, 0, 2}).z, 0.0, 1e-9);  // -10 + 2 * 5
}

// =============================================================================================
// 3. Frames, against matrices derived by hand.

TEST(Frames, FslFrameOfARasGridFlipsX) {
    // diag(2,2,2): voxel i points to +x (RAS, det > 0); FSL's frame negates x.
    const glm::dmat3 m = frame_to_world(affine(diag(2, 2, 2), {5, 6, 7}), TensorFrame::fsl);
    EXPECT_LT(max_abs_diff(m, diag(-1, 1, 1)), 1e-12) << str(m);
}

TEST(Frames, FslFrameOfALasGridIsTheVoxelFrame) {
    // diag(-2,2,2): voxel i points to -x (LAS, det < 0); FSL does not flip, so the FSL x axis is
    // still world -x.
    const glm::dmat3 m = frame_to_world(affine(diag(-2, 2, 2), {5, 6, 7}), TensorFrame::fsl);
    EXPECT_LT(max_abs_diff(m, diag(-1, 1, 1)), 1e-12) << str(m);
    const glm::dmat3 v = frame_to_world(affine(diag(-2, 2, 2), {5, 6, 7}), TensorFrame::voxel);
    EXPECT_LT(max_abs_diff(v, diag(-1, 1, 1)), 1e-12) << str(v);
}

TEST(Frames, VoxelFrameOfAnObliqueGridIsItsRotation) {
    const glm::dmat3 r = rot_z(30.0);
    const glm::dmat4 a = affine(r * diag(1, 1, 5), {-40, 12, 3});
    const glm::dmat3 v = frame_to_world(a, TensorFrame::voxel);
    EXPECT_LT(max_abs_diff(v, r), 1e-12) << str(v);
    // det > 0: the FSL frame is the rotation with x negated.
    const glm::dmat3 f = frame_to_world(a, TensorFrame::fsl);
    EXPECT_LT(max_abs_diff(f, r * diag(-1, 1, 1)), 1e-12) << str(f);
    // World is the identity; measurement is what is given.
    EXPECT_EQ(frame_to_world(a, TensorFrame::world), glm::dmat3(1.0));
    const glm::dmat3 q = rot_x(40.0) * rot_z(-25.0);
    EXPECT_EQ(frame_to_world(a, TensorFrame::measurement, q), q);
}

TEST(Frames, OrthogonalPartOfRotationTimesPositiveDiagonalIsTheRotation) {
    const glm::dmat3 r = rot_z(30.0) * rot_x(20.0) * rot_y(-45.0);
    for (const glm::dmat3& d : {diag(0.7, 2.0, 5.0), diag(1, 1, 1), diag(3, 3, 0.25)}) {
        const glm::dmat3 o = orthogonal_part(r * d);
        EXPECT_LT(max_abs_diff(o, r), 1e-12) << str(o);
        EXPECT_LT(max_abs_diff(glm::transpose(o) * o, glm::dmat3(1.0)), 1e-12);
    }
}

// =============================================================================================
// 4. Every layout gives the same world tensors.

TEST_F(VolumeLoader, AllLayoutsGiveTheSameWorldTensors) {
    const Field f;
    const std::size_t n = f.voxels();

    // (a) MRtrix: D11 D22 D33 D12 D13 D23 in world, recognised from the description.
    {
        NiftiWriteOptions o;
        o.description = "MRtrix version: 3.0.4";
        const std::string path =
            nifti("mrtrix.nii.gz", raw_volume(f.dims, 6, f.a, mrtrix_order(f.truth)), o);
        TensorSource s;
        s.tensor = path;
        auto v = load(s);
        ASSERT_TRUE(v) << v.error();
        EXPECT_EQ(v->grid.dims, f.dims);
        EXPECT_LT(max_abs_diff(v->grid.voxel_to_world, f.a), 1e-5);
        EXPECT_TENSORS_NEAR(*v, f.truth, f.tol());
        ASSERT_FALSE(report_.notes.empty());
        EXPECT_THAT(report_.notes[0], AllOf(HasSubstr("mrtrix"), HasSubstr("frame world")));
    }

    // (b) FSL: xx xy xz yy yz zz in the FSL frame. A = R diag(2,2,3), det > 0, so the FSL frame
    // is M = R diag(-1,1,1) (derived by hand, not from frame_to_world); the file holds M^T D M.
    {
        const glm::dmat3 m = f.rotation * diag(-1, 1, 1);
        const std::string path = nifti(
            "fsl.nii.gz",
            raw_volume(f.dims, 6, f.a, component_major(n, 6, [&](std::size_t c, std::size_t i) {
                           const auto t = into_frame(f.truth[i], m);
                           const double v[6] = {t.xx, t.xy, t.xz, t.yy, t.yz, t.zz};
                           return v[c];
                       })));
        TensorSource s;
        s.tensor = path;
        s.layout = TensorLayout::fsl;
        auto v = load(s);
        ASSERT_TRUE(v) << v.error();
        EXPECT_TENSORS_NEAR(*v, f.truth, f.tol());
        EXPECT_THAT(report_.notes.at(0), HasSubstr("frame fsl"));
    }

    // (c) NIfTI SYMMATRIX: 5-D, lower triangle xx yx yy zx zy zz, world frame.
    {
        NiftiWriteOptions o;
        o.intent_code = 1005;
        o.components_on_5th_axis = true;
        const std::string path = nifti(
            "symmatrix.nii",
            raw_volume(f.dims, 6, f.a,
                       component_major(n, 6,
                                       [&](std::size_t c, std::size_t i) {
                                           const auto& t = f.truth[i];
                                           const double v[6] = {t.xx, t.xy, t.yy, t.xz, t.yz, t.zz};
                                           return v[c];
                                       })),
            o);
        auto h = read_volume_header(path);
        ASSERT_TRUE(h) << h.error();
        EXPECT_EQ(h->intent_code, 1005);
        EXPECT_EQ(h->components, 6);
        TensorSource s;
        s.tensor = path;
        auto v = load(s);
        ASSERT_TRUE(v) << v.error();
        EXPECT_TENSORS_NEAR(*v, f.truth, f.tol());
        EXPECT_THAT(report_.notes.at(0), HasSubstr("symmatrix"));
    }

    // (d) Teem NRRD: confidence then xx xy xz yy yz zz in a measurement frame Q (the file holds
    // Q^T D Q); one voxel has confidence 0 and must come back as the zero tensor.
    {
        const glm::dmat3 q = rot_x(40.0) * rot_z(-25.0);
        const std::size_t masked = 17;
        RawVolume r =
            raw_volume(f.dims, 7, f.a, component_major(n, 7, [&](std::size_t c, std::size_t i) {
                           if (c == 0)
                               return i == masked ? 0.0 : 1.0;
                           const auto t = into_frame(f.truth[i], q);
                           const double v[6] = {t.xx, t.xy, t.xz, t.yy, t.yz, t.zz};
                           return v[c - 1];
                       }));
        r.header.measurement_frame = q;
        const std::string path = file("teem.nrrd");
        auto ok = write_nrrd(path, r);
        ASSERT_TRUE(ok) << ok.error();
        TensorSource s;
        s.tensor = path;
        auto v = load(s);
        ASSERT_TRUE(v) << v.error();
        auto want = f.truth;
        want[masked] = {};
        EXPECT_TENSORS_NEAR(*v, want, f.tol());
        const Tensor6<float> z = v->at(masked);
        EXPECT_EQ(z.xx, 0.0f);
        EXPECT_EQ(z.xy, 0.0f);
        EXPECT_EQ(z.zz, 0.0f);
        EXPECT_LT(max_abs_diff(v->grid.voxel_to_world, f.a), 1e-5);
        EXPECT_THAT(report_.notes.at(0), AllOf(HasSubstr("nrrd"), HasSubstr("measurement")));
    }
}

TEST_F(VolumeLoader, FslLayoutOnARadiologicalGrid) {
    // A = R diag(-2,2,3): det < 0, voxel i points along -R x. FSL does not flip: its frame is
    // the voxel frame, M = R diag(-1,1,1).
    Field f;
    f.a = affine(f.rotation * diag(-2, 2, 3), {30, -4, 2});
    const glm::dmat3 m = f.rotation * diag(-1, 1, 1);
    const std::size_t n = f.voxels();
    const std::string path =
        nifti("fsl_las.nii",
              raw_volume(f.dims, 6, f.a, component_major(n, 6, [&](std::size_t c, std::size_t i) {
                             const auto t = into_frame(f.truth[i], m);
                             const double v[6] = {t.xx, t.xy, t.xz, t.yy, t.yz, t.zz};
                             return v[c];
                         })));
    TensorSource s;
    s.tensor = path;
    s.layout = TensorLayout::fsl;
    auto v = load(s);
    ASSERT_TRUE(v) << v.error();
    EXPECT_TENSORS_NEAR(*v, f.truth, f.tol());
}

TEST_F(VolumeLoader, HandWrittenNrrdFollowsTheSpecMeasurementFrame) {
    // An attached NRRD header written by hand, in LPS, so the reader's conversion to RAS and the
    // spec's reading of "measurement frame" (each vector is a column: measurement -> world) are
    // checked independently of write_nrrd.
    const Field f;
    const std::size_t n = f.voxels();
    const glm::dmat3 q = rot_y(35.0) * rot_z(50.0);  // measurement frame -> RAS world
    const glm::dmat3 lps = diag(-1, -1, 1);
    const glm::dmat3 q_lps = lps * q;
    const glm::dmat3 a_lps = lps * glm::dmat3(f.a);
    const glm::dvec3 o_lps = lps * glm::dvec3(f.a[3]);
    std::ostringstream h;
    h << std::setprecision(17);
    auto vec = [&](const glm::dvec3& v) {
        std::ostringstream s;
        s << std::setprecision(17) << "(" << v.x << "," << v.y << "," << v.z << ")";
        return s.str();
    };
    h << "NRRD0004\n"
      << "type: float\n"
      << "dimension: 4\n"
      << "sizes: 7 " << f.dims.x << " " << f.dims.y << " " << f.dims.z << "\n"
      << "kinds: 3D-masked-symmetric-matrix space space space\n"
      << "space: left-posterior-superior\n"
      << "space directions: none " << vec(a_lps[0]) << " " << vec(a_lps[1]) << " " << vec(a_lps[2])
      << "\n"
      << "space origin: " << vec(o_lps) << "\n"
      << "measurement frame: " << vec(q_lps[0]) << " " << vec(q_lps[1]) << " " << vec(q_lps[2])
      << "\n"
      << "endian: little\n"
      << "encoding: raw\n\n";
    std::string bytes = h.str();
    for (std::size_t i = 0; i < n; ++i) {
        const auto t = into_frame(f.truth[i], q);
        const float v[7] = {1.0f,
                            static_cast<float>(t.xx),
                            static_cast<float>(t.xy),
                            static_cast<float>(t.xz),
                            static_cast<float>(t.yy),
                            static_cast<float>(t.yz),
                            static_cast<float>(t.zz)};
        bytes.append(reinterpret_cast<const char*>(v), sizeof v);
    }
    const std::string path = file("hand.nrrd");
    write_bytes(path, std::vector<char>(bytes.begin(), bytes.end()));
    TensorSource s;
    s.tensor = path;
    auto v = load(s);
    ASSERT_TRUE(v) << v.error();
    EXPECT_LT(max_abs_diff(v->grid.voxel_to_world, f.a), 1e-9);
    EXPECT_TENSORS_NEAR(*v, f.truth, f.tol());
}

TEST_F(VolumeLoader, PlainSixVolumeNiftiNeedsALayout) {
    const Field f;
    const std::string path =
        nifti("plain6.nii", raw_volume(f.dims, 6, f.a, std::vector<float>(f.voxels() * 6, 1e-3f)));
    TensorSource s;
    s.tensor = path;
    auto v = load(s);
    ASSERT_FALSE(v);
    EXPECT_THAT(v.error(), AllOf(HasSubstr(path), HasSubstr("\"fsl\""), HasSubstr("\"mrtrix\"")));
}

// =============================================================================================
// 5. DWI fitted on load.

TEST_F(VolumeLoader, DwiIsFittedOnLoadInTheWorldFrame) {
    const glm::dmat3 r = rot_z(30.0) * rot_y(20.0) * rot_x(-10.0);
    // RAS-like (det > 0) and LAS-like (det < 0) storage of the same rotation: in both the FSL
    // frame is M = R diag(-1,1,1) (see the Frames tests).
    for (const double sx : {2.0, -2.0}) {
        SCOPED_TRACE(sx);
        const glm::ivec3 dims{4, 4, 3};
        const glm::dmat4 a = affine(r * diag(sx, 2.0, 2.5), {-20, 15, 8});
        const glm::dmat3 m = r * diag(-1, 1, 1);
        const auto truth = tensor_field(dims);
        const std::size_t n = truth.size();

        // Two b0 (one with the small non-zero b scanners write) and 24 directions at b = 1000
        // on a Fibonacci sphere (world frame).
        std::vector<double> bvals{0.0, 5.0};
        std::vector<glm::dvec3> g_world{glm::dvec3(0.0), glm::dvec3(0.0)};
        const int dirs = 24;
        for (int k = 0; k < dirs; ++k) {
            const double z = 1.0 - (2.0 * k + 1.0) / dirs, rr = std::sqrt(1.0 - z * z);
            const double phi = k * std::numbers::pi * (3.0 - std::sqrt(5.0));
            bvals.push_back(1000.0);
            g_world.push_back({rr * std::cos(phi), rr * std::sin(phi), z});
        }
        const std::size_t vols = bvals.size();
        const auto signal = component_major(n, vols, [&](std::size_t v, std::size_t i) {
            const glm::dvec3& g = g_world[v];
            return 1000.0 * std::exp(-bvals[v] * glm::dot(g, to_mat(truth[i]) * g));
        });
        const std::string dwi = nifti("dwi" + std::to_string(sx > 0) + ".nii.gz",
                                      raw_volume(dims, static_cast<std::int64_t>(vols), a, signal));
        std::ostringstream bval, bvec[3];
        for (std::size_t v = 0; v < vols; ++v) {
            const glm::dvec3 g = glm::transpose(m) * g_world[v];  // into the FSL frame
            bval << (v ? " " : "") << bvals[v];
            for (int c = 0; c < 3; ++c)
                bvec[c] << (v ? " " : "") << std::setprecision(17) << g[c];
        }
        TensorSource s;
        s.dwi = dwi;
        s.bval = file("dwi.bval");
        s.bvec = file("dwi.bvec");
        write_text(s.bval, bval.str() + "\n");
        write_text(s.bvec, bvec[0].str() + "\n" + bvec[1].str() + "\n" + bvec[2].str() + "\n");

        std::mutex mu;
        std::vector<std::pair<std::string, double>> events;
        LoadReport report;
        auto v = load_tensor_volume(
            s, {},
            [&](std::string_view stage, double fr) {
                std::lock_guard lock(mu);
                events.emplace_back(std::string(stage), fr);
            },
            report);
        ASSERT_TRUE(v) << v.error();
        EXPECT_EQ(v->grid.dims, dims);
        EXPECT_LT(max_abs_diff(v->grid.voxel_to_world, a), 1e-5);
        EXPECT_TENSORS_NEAR(*v, truth, 1e-4 * largest_component(truth));
        EXPECT_EQ(report.non_finite_voxels, 0u);

        for (const char* stage : {"read", "fit"}) {
            SCOPED_TRACE(stage);
            std::vector<double> fr;
            for (const auto& [st, x] : events) {
                if (st == stage)
                    fr.push_back(x);
            }
            ASSERT_FALSE(fr.empty());
            for (double x : fr) {
                EXPECT_GE(x, 0.0);
                EXPECT_LE(x, 1.0);
            }
            EXPECT_TRUE(std::is_sorted(fr.begin(), fr.end()));
            EXPECT_EQ(fr.back(), 1.0);
        }
        for (const auto& [st, x] : events)
            EXPECT_TRUE(st == "read" || st == "fit") << st;

        // With a mask: voxels outside are not fitted (zero), those inside are as before.
        std::vector<float> inside(n);
        for (std::size_t i = 0; i < n; ++i)
            inside[i] = (i % 3 == 0) ? 0.0f : 1.0f;
        s.mask =
            nifti("dwi_mask" + std::to_string(sx > 0) + ".nii", raw_volume(dims, 1, a, inside));
        LoadReport masked_report;
        auto masked = load_tensor_volume(s, {}, {}, masked_report);
        ASSERT_TRUE(masked) << masked.error();
        for (std::size_t i = 0; i < n; ++i) {
            const Tensor6<float> t = masked->at(i), u = v->at(i);
            if (inside[i] == 0.0f) {
                EXPECT_TRUE(t.xx == 0 && t.xy == 0 && t.xz == 0 && t.yy == 0 && t.yz == 0 &&
                            t.zz == 0)
                    << i;
            } else {
                EXPECT_EQ(t.xx, u.xx) << i;
                EXPECT_EQ(t.yz, u.yz) << i;
            }
        }
    }
}

// =============================================================================================
// 6. Masks.

TEST_F(VolumeLoader, MaskZeroesTensorsOutside) {
    const Field f;
    const std::size_t n = f.voxels();
    NiftiWriteOptions mo;
    mo.description = "MRtrix version: 3.0.4";
    const std::string tensors =
        nifti("t.nii", raw_volume(f.dims, 6, f.a, mrtrix_order(f.truth)), mo);
    NiftiWriteOptions u8;
    u8.datatype = 2;
    const auto inside = [](std::size_t i) { return i % 3 != 0; };
    const std::string mask = nifti(
        "mask.nii.gz",
        raw_volume(f.dims, 1, f.a,
                   component_major(
                       n, 1, [&](std::size_t, std::size_t i) { return inside(i) ? 1.0 : 0.0; })),
        u8);
    TensorSource s;
    s.tensor = tensors;
    s.mask = mask;
    auto v = load(s);
    ASSERT_TRUE(v) << v.error();
    auto want = f.truth;
    std::size_t count = 0;
    for (std::size_t i = 0; i < n; ++i) {
        if (!inside(i))
            want[i] = {};
        else
            ++count;
    }
    EXPECT_TENSORS_NEAR(*v, want, f.tol());
    for (std::size_t i = 0; i < n; ++i) {
        if (!inside(i)) {
            const auto t = v->at(i);
            EXPECT_TRUE(t.xx == 0 && t.xy == 0 && t.xz == 0 && t.yy == 0 && t.yz == 0 && t.zz == 0)
                << "voxel " << i;
        }
    }
    EXPECT_TRUE(report_.warnings.empty());
    const std::string note = "mask " + mask + ": " + std::to_string(count) + " of " +
                             std::to_string(n) + " voxels inside";
    EXPECT_THAT(report_.notes, ::testing::Contains(note));

    // A mask on another grid is refused, naming the mask.
    const std::string wrong =
        nifti("mask_wrong.nii", raw_volume({6, 5, 3}, 1, f.a, std::vector<float>(90, 1.0f)), u8);
    s.mask = wrong;
    auto bad = load(s);
    ASSERT_FALSE(bad);
    EXPECT_THAT(bad.error(), AllOf(HasSubstr(wrong), HasSubstr("6x5x3"), HasSubstr("6x5x4")));
}

// =============================================================================================
// 7. Bad input: every error names the file and says what is wrong.

TEST_F(VolumeLoader, TruncatedGzipIsRefused) {
    // Incompressible data so that 60% of the file cuts into the image, not only the header.
    const std::size_t n = 16 * 16 * 16;
    std::uint32_t state = 12345;
    const std::string path =
        nifti("cut.nii.gz", raw_volume({16, 16, 16}, 1, glm::dmat4(1.0),
                                       component_major(n, 1, [&](std::size_t, std::size_t) {
                                           state = state * 1664525u + 1013904223u;
                                           return static_cast<double>(state >> 8);
                                       })));
    auto whole = read_volume(path);
    ASSERT_TRUE(whole) << whole.error();
    auto bytes = read_bytes(path);
    ASSERT_GT(bytes.size(), 1000u);
    bytes.resize(bytes.size() * 6 / 10);
    write_bytes(path, bytes);
    // The header (at the start of the stream) still reads; the data cannot.
    auto h = read_volume_header(path);
    EXPECT_TRUE(h) << h.error();
    auto v = read_volume(path);
    ASSERT_FALSE(v);
    // Either the data read fails ("...is truncated or its compressed data is corrupt") or
    // nifticlib fails at the header ("...a corrupt or truncated file...").
    EXPECT_THAT(v.error(), AllOf(HasSubstr(path), HasSubstr("truncated")));
    TensorSource s;
    s.tensor = path;
    s.layout = TensorLayout::fsl;
    auto t = load(s);
    ASSERT_FALSE(t);
    EXPECT_THAT(t.error(), HasSubstr(path));
}

TEST_F(VolumeLoader, NiftiFileSizeMustMatchTheHeader) {
    for (const int delta : {10, -10, -4}) {
        SCOPED_TRACE(delta);
        const std::string path = small_scalar("size" + std::to_string(delta + 100) + ".nii");
        auto bytes = read_bytes(path);
        ASSERT_EQ(bytes.size(), 352u + 64u * 4u);
        if (delta > 0)
            bytes.insert(bytes.end(), static_cast<std::size_t>(delta), '\0');
        else
            bytes.resize(bytes.size() - static_cast<std::size_t>(-delta));
        write_bytes(path, bytes);
        auto h = read_volume_header(path);
        ASSERT_FALSE(h);
        EXPECT_THAT(h.error(), AllOf(HasSubstr(path), HasSubstr("bytes"), HasSubstr("256")));
        auto v = read_volume(path);
        ASSERT_FALSE(v);
        EXPECT_THAT(v.error(), AllOf(HasSubstr(path), HasSubstr("bytes")));
    }
}

TEST_F(VolumeLoader, ZeroAndNegativeDimensionsAreRefused) {
    struct Case {
        std::size_t offset;
        std::int16_t value;
    };
    for (const Case c : {Case{42, 0}, Case{44, -3}, Case{46, 0}, Case{42, -1}}) {
        SCOPED_TRACE(std::to_string(c.offset) + " " + std::to_string(c.value));
        const std::string path = small_scalar("dim" + std::to_string(c.offset) + "_" +
                                              std::to_string(c.value + 10) + ".nii");
        patch_i16(path, c.offset, c.value);
        auto h = read_volume_header(path);
        ASSERT_FALSE(h);
        EXPECT_THAT(h.error(), HasSubstr(path));
        EXPECT_THAT(h.error(), AnyOf(HasSubstr("dimension"), HasSubstr("invalid dimensions")));
        LoadReport report;
        auto v = load_scalar_volume(path, {}, {}, report);
        ASSERT_FALSE(v);
        EXPECT_THAT(v.error(), HasSubstr(path));
    }
}

TEST_F(VolumeLoader, AbsurdDimensionsAreRefusedBeforeReading) {
    // 30000^3 float32 (108 TB) promised by a header-only file.
    const std::string path = small_scalar("huge.nii", {2, 2, 2});
    patch_i16(path, 42, 30000);
    patch_i16(path, 44, 30000);
    patch_i16(path, 46, 30000);
    auto bytes = read_bytes(path);
    bytes.resize(352);
    write_bytes(path, bytes);
    auto h = read_volume_header(path);
    ASSERT_FALSE(h);
    EXPECT_THAT(h.error(), AllOf(HasSubstr(path), HasSubstr("limit")));
    // With the axis limit raised, the value cap still refuses it.
    ReadLimits wide;
    wide.max_axis = 100000;
    auto h2 = read_volume_header(path, wide);
    ASSERT_FALSE(h2);
    EXPECT_THAT(h2.error(), AllOf(HasSubstr(path), HasSubstr("limit"), HasSubstr("values")));
    LoadReport report;
    auto v = load_scalar_volume(path, wide, {}, report);
    ASSERT_FALSE(v);
    EXPECT_THAT(v.error(), AllOf(HasSubstr(path), HasSubstr("limit")));
}

TEST_F(VolumeLoader, SmallValueLimitRefusesAModerateFile) {
    const std::string path = small_scalar("moderate.nii", {10, 10, 10});
    ReadLimits small;
    small.max_values = 999;
    auto v = read_volume(path, small);
    ASSERT_FALSE(v);
    EXPECT_THAT(v.error(), AllOf(HasSubstr(path), HasSubstr("limit"), HasSubstr("999")));
    small.max_values = 1000;
    auto ok = read_volume(path, small);
    EXPECT_TRUE(ok) << ok.error();
    // The same for a tensor file: 6 components count.
    const Field f;
    NiftiWriteOptions o;
    o.description = "MRtrix version: 3.0.4";
    const std::string t =
        nifti("t.nii", raw_volume(f.dims, 6, f.a, std::vector<float>(f.voxels() * 6, 1e-3f)), o);
    ReadLimits tl;
    tl.max_values = f.voxels() * 6 - 1;
    TensorSource s;
    s.tensor = t;
    auto tv = load(s, tl);
    ASSERT_FALSE(tv);
    EXPECT_THAT(tv.error(), AllOf(HasSubstr(t), HasSubstr("limit")));
}

TEST_F(VolumeLoader, UnsupportedDataTypeIsRefused) {
    const std::string path = small_scalar("complex.nii", {2, 2, 2});
    patch_i16(path, 70, 32);  // DT_COMPLEX64
    patch_i16(path, 72, 64);
    auto h = read_volume_header(path);
    ASSERT_FALSE(h);
    EXPECT_THAT(h.error(), AllOf(HasSubstr(path), HasSubstr("not supported"), HasSubstr("32")));
}

TEST_F(VolumeLoader, UnknownIntentCodeIsRefused) {
    const std::string path = small_scalar("intent.nii", {2, 2, 2});
    patch_i16(path, 68, 9999);
    auto h = read_volume_header(path);
    ASSERT_FALSE(h);
    EXPECT_THAT(h.error(), AllOf(HasSubstr(path), HasSubstr("intent"), HasSubstr("9999")));
}

TEST_F(VolumeLoader, TensorFileWithFiveVolumesIsRefused) {
    const std::string path =
        nifti("five.nii", raw_volume({3, 3, 3}, 5, glm::dmat4(1.0), std::vector<float>(27 * 5)));
    for (const TensorLayout layout :
         {TensorLayout::automatic, TensorLayout::fsl, TensorLayout::mrtrix}) {
        SCOPED_TRACE(std::string(to_string(layout)));
        TensorSource s;
        s.tensor = path;
        s.layout = layout;
        auto v = load(s);
        ASSERT_FALSE(v);
        EXPECT_THAT(v.error(), AllOf(HasSubstr(path), HasSubstr("6"), HasSubstr("5")));
    }
}

TEST_F(VolumeLoader, HeaderWarningsReachTheLoadReport) {
    // No orientation: qform_code and sform_code 0. Loadable, but the load says so.
    NiftiWriteOptions none;
    none.sform_code = 0;
    none.qform_code = 0;
    const std::string mri = nifti(
        "mri.nii", raw_volume({5, 4, 3}, 1, glm::dmat4(1.0), std::vector<float>(60, 1)), none);
    LoadReport report;
    auto v = load_scalar_volume(mri, {}, {}, report);
    ASSERT_TRUE(v) << v.error();
    ASSERT_EQ(report.warnings.size(), 1u);
    EXPECT_THAT(report.warnings[0], AllOf(HasSubstr(mri + ": "), HasSubstr("no orientation"),
                                          HasSubstr("qform_code and sform_code are both 0")));

    // Tensors in an ANALYZE 7.5 pair, with an unoriented mask.
    const Field f;
    NiftiWriteOptions analyze;
    analyze.analyze = true;
    const std::string tensors =
        nifti("dt.hdr", raw_volume(f.dims, 6, f.a, mrtrix_order(f.truth)), analyze);
    const std::string mask =
        nifti("mask.nii", raw_volume(f.dims, 1, f.a, std::vector<float>(f.voxels(), 1.0f)), none);
    TensorSource s;
    s.tensor = tensors;
    s.layout = TensorLayout::mrtrix;
    s.mask = mask;
    auto t = load(s);
    ASSERT_TRUE(t) << t.error();
    EXPECT_THAT(report_.warnings,
                ::testing::Contains(AllOf(HasSubstr(tensors + ": "), HasSubstr("ANALYZE 7.5"),
                                          HasSubstr("no orientation"))));
    EXPECT_THAT(report_.warnings,
                ::testing::Contains(AllOf(HasSubstr(mask + ": "), HasSubstr("both 0"))));

    // A corrupted magic is no warning but a refusal, through the loader too.
    const std::string flipped = small_scalar("flipped.nii");
    auto bytes = read_bytes(flipped);
    std::memcpy(&bytes[344], "n+\0\0", 4);
    write_bytes(flipped, bytes);
    LoadReport r2;
    auto bad = load_scalar_volume(flipped, {}, {}, r2);
    ASSERT_FALSE(bad);
    EXPECT_THAT(bad.error(), AllOf(HasSubstr(flipped), HasSubstr("magic \"n+\\x00\\x00\"")));
}

TEST_F(VolumeLoader, NonFiniteTensorVoxelsBecomeZeroAndAreCounted) {
    const Field f;
    const std::size_t n = f.voxels();
    const float nan = std::numeric_limits<float>::quiet_NaN();
    const float inf = std::numeric_limits<float>::infinity();
    auto data = mrtrix_order(f.truth);
    data[3 * n + 2] = nan;    // voxel 2, D12
    data[2 * n + 9] = inf;    // voxel 9, D33
    data[0 * n + 10] = -inf;  // voxel 10, D11
    data[5 * n + 10] = nan;   // voxel 10 again: counted once
    NiftiWriteOptions o;
    o.description = "MRtrix version: 3.0.4";
    TensorSource s;
    s.tensor = nifti("nan.nii", raw_volume(f.dims, 6, f.a, data), o);
    auto v = load(s);
    ASSERT_TRUE(v) << v.error();
    EXPECT_EQ(report_.non_finite_voxels, 3u);
    auto want = f.truth;
    for (std::size_t i : {2u, 9u, 10u})
        want[i] = {};
    EXPECT_TENSORS_NEAR(*v, want, f.tol());
    for (std::size_t i : {2u, 9u, 10u}) {
        const auto t = v->at(i);
        EXPECT_TRUE(t.xx == 0 && t.xy == 0 && t.xz == 0 && t.yy == 0 && t.yz == 0 && t.zz == 0)
            << "voxel " << i;
    }
}

TEST_F(VolumeLoader, NonFiniteMriVoxelsBecomeZeroAndAreCounted) {
    const std::size_t n = 60;
    std::vector<float> values(n);
    for (std::size_t i = 0; i < n; ++i)
        values[i] = 10.0f + static_cast<float>(i);
    values[2] = std::numeric_limits<float>::quiet_NaN();
    values[5] = std::numeric_limits<float>::infinity();
    values[59] = -std::numeric_limits<float>::infinity();
    const std::string path = nifti("mri.nii", raw_volume({5, 4, 3}, 1, glm::dmat4(1.0), values));
    LoadReport report;
    std::vector<std::pair<std::string, double>> events;
    auto v = load_scalar_volume(
        path, {}, [&](std::string_view st, double fr) { events.emplace_back(std::string(st), fr); },
        report);
    ASSERT_TRUE(v) << v.error();
    EXPECT_EQ(report.non_finite_voxels, 3u);
    ASSERT_EQ(v->values.size(), n);
    for (std::size_t i = 0; i < n; ++i) {
        const float want = (i == 2 || i == 5 || i == 59) ? 0.0f : 10.0f + static_cast<float>(i);
        EXPECT_EQ(v->values[i], want) << "voxel " << i;
    }
    ASSERT_FALSE(events.empty());
    EXPECT_EQ(events.back(), (std::pair<std::string, double>{"read", 1.0}));
}

TEST_F(VolumeLoader, NonFiniteVoxelsInNrrdAreCountedAndZeroed) {
    // The same checks through NRRD (Teem passes non-finite values through), for contrast with
    // the NIfTI tests above.
    const Field f;
    const std::size_t n = f.voxels();
    auto data = component_major(n, 6, [&](std::size_t c, std::size_t i) {
        const auto& t = f.truth[i];
        const double v[6] = {t.xx, t.xy, t.xz, t.yy, t.yz, t.zz};
        return v[c];
    });
    data[1 * n + 2] = std::numeric_limits<float>::quiet_NaN();
    data[5 * n + 9] = std::numeric_limits<float>::infinity();
    const std::string path = file("nan.nrrd");
    auto ok = write_nrrd(path, raw_volume(f.dims, 6, f.a, data));
    ASSERT_TRUE(ok) << ok.error();
    TensorSource s;
    s.tensor = path;
    auto v = load(s);
    ASSERT_TRUE(v) << v.error();
    EXPECT_EQ(report_.non_finite_voxels, 2u);
    auto want = f.truth;
    want[2] = {};
    want[9] = {};
    EXPECT_TENSORS_NEAR(*v, want, f.tol());

    std::vector<float> values(60, 3.0f);
    values[7] = std::numeric_limits<float>::quiet_NaN();
    const std::string mri = file("mri.nrrd");
    ok = write_nrrd(mri, raw_volume({5, 4, 3}, 1, glm::dmat4(1.0), values));
    ASSERT_TRUE(ok) << ok.error();
    LoadReport report;
    auto m = load_scalar_volume(mri, {}, {}, report);
    ASSERT_TRUE(m) << m.error();
    EXPECT_EQ(report.non_finite_voxels, 1u);
    EXPECT_EQ(m->values[7], 0.0f);
    EXPECT_EQ(m->values[8], 3.0f);
}

TEST_F(VolumeLoader, FourDimensionalFileIsNotAnMri) {
    const std::string path =
        nifti("series.nii", raw_volume({3, 3, 3}, 4, glm::dmat4(1.0), std::vector<float>(27 * 4)));
    LoadReport report;
    auto v = load_scalar_volume(path, {}, {}, report);
    ASSERT_FALSE(v);
    EXPECT_THAT(v.error(), AllOf(HasSubstr(path), HasSubstr("3-D"), HasSubstr("4 volumes")));
}

TEST_F(VolumeLoader, GradientCountMustMatchTheDwiVolumes) {
    const auto d = dwi_files(8, "0 1000 1000 1000 1000 1000 1000\n",
                             "0 1 0 0 0.6 0.8 0\n0 0 1 0 0.8 0 0.6\n0 0 0 1 0 0.6 0.8\n");
    TensorSource s;
    s.dwi = d.dwi;
    s.bval = d.bval;
    s.bvec = d.bvec;
    auto v = load(s);
    ASSERT_FALSE(v);
    EXPECT_THAT(v.error(),
                AllOf(HasSubstr(d.dwi), HasSubstr("8 volumes"), HasSubstr("7 gradients")));
}

TEST_F(VolumeLoader, GradientTableErrors) {
    // 7 volumes: b0 + 6 directions (enough for a tensor when the table is right).
    const std::string bval7 = "0 1000 1000 1000 1000 1000 1000\n";
    const std::string good_rows[3] = {"0 1 0 0 0.6 0.8 0", "0 0 1 0 0.8 0 0.6",
                                      "0 0 0 1 0 0.6 0.8"};
    auto bvec_text = [](const std::string& x, const std::string& y, const std::string& z) {
        return x + "\n" + y + "\n" + z + "\n";
    };
    struct Case {
        const char* what;
        std::string bval, bvec, phrase;
    };
    const Case cases[] = {
        {"the table is fine", bval7, bvec_text(good_rows[0], good_rows[1], good_rows[2]), ""},
        {"zero direction at b=1000", bval7,
         bvec_text("0 1 0 0 0.6 0.8 0", "0 0 1 0 0.8 0 0.6", "0 0 0 0 0 0.6 0.8"), "zero"},
        {"length 0.8", bval7,
         bvec_text("0 1 0 0 0.48 0.8 0", "0 0 1 0 0.64 0 0.6", "0 0 0 1 0 0.6 0.8"), "length"},
        {"no b0", "1000 1000 1000 1000 1000 1000 1000\n",
         bvec_text("0.6 1 0 0 0.6 0.8 0", "0.8 0 1 0 0.8 0 0.6", "0 0 0 1 0 0.6 0.8"), "no b0"},
        {"garbage bval", "0 1000 abc 1000 1000 1000 1000\n",
         bvec_text(good_rows[0], good_rows[1], good_rows[2]), "not a finite number"},
        {"garbage bval, short", "1000 abc\n", bvec_text("1 0", "0 1", "0 0"),
         "not a finite number"},
    };
    for (const Case& c : cases) {
        SCOPED_TRACE(c.what);
        const auto d = dwi_files(7, c.bval, c.bvec);
        TensorSource s;
        s.dwi = d.dwi;
        s.bval = d.bval;
        s.bvec = d.bvec;
        auto v = load(s);
        if (c.phrase.empty()) {
            EXPECT_TRUE(v) << v.error();
            continue;
        }
        ASSERT_FALSE(v);
        EXPECT_THAT(v.error(), AllOf(HasSubstr(d.bval), HasSubstr(c.phrase)));
    }
}

TEST_F(VolumeLoader, MissingFilesAreNamed) {
    LoadReport report;
    for (const char* name : {"missing.nii.gz", "missing.nii"}) {
        const std::string path = file(name);
        TensorSource s;
        s.tensor = path;
        auto v = load(s);
        ASSERT_FALSE(v);
        EXPECT_THAT(v.error(), AllOf(HasSubstr(path), HasSubstr("no such file")));
        auto m = load_scalar_volume(path, {}, {}, report);
        ASSERT_FALSE(m);
        EXPECT_THAT(m.error(), AllOf(HasSubstr(path), HasSubstr("no such file")));
    }
    // NRRD words it differently; the path is there.
    const std::string nrrd = file("missing.nrrd");
    auto h = read_volume_header(nrrd);
    ASSERT_FALSE(h);
    EXPECT_THAT(h.error(), AllOf(HasSubstr(nrrd),
                                 AnyOf(HasSubstr("no such file"), HasSubstr("does not exist"))));
    // Gradient files.
    const auto d = dwi_files(7, "0 1000 1000 1000 1000 1000 1000\n",
                             "0 1 0 0 0.6 0.8 0\n0 0 1 0 0.8 0 0.6\n0 0 0 1 0 0.6 0.8\n");
    TensorSource s;
    s.dwi = d.dwi;
    s.bval = file("missing.bval");
    s.bvec = d.bvec;
    auto v = load(s);
    ASSERT_FALSE(v);
    EXPECT_THAT(v.error(), AllOf(HasSubstr(s.bval), HasSubstr("no such file")));
    s.bval = d.bval;
    s.bvec = file("missing.bvec");
    v = load(s);
    ASSERT_FALSE(v);
    EXPECT_THAT(v.error(), AllOf(HasSubstr(s.bvec), HasSubstr("no such file")));
    // A missing mask.
    s.bvec = d.bvec;
    s.mask = file("missing_mask.nii.gz");
    v = load(s);
    ASSERT_FALSE(v);
    EXPECT_THAT(v.error(), AllOf(HasSubstr(s.mask), HasSubstr("no such file")));
}

TEST_F(VolumeLoader, UnknownExtensionIsRefused) {
    const std::string path = file("tensors.txt");
    write_text(path, "1 2 3\n");
    auto h = read_volume_header(path);
    ASSERT_FALSE(h);
    EXPECT_THAT(h.error(), AllOf(HasSubstr(path), HasSubstr("unknown volume format")));
    TensorSource s;
    s.tensor = path;
    auto v = load(s);
    ASSERT_FALSE(v);
    EXPECT_THAT(v.error(), AllOf(HasSubstr(path), HasSubstr("unknown volume format")));
    LoadReport report;
    auto m = load_scalar_volume(path, {}, {}, report);
    ASSERT_FALSE(m);
    EXPECT_THAT(m.error(), AllOf(HasSubstr(path), HasSubstr("unknown volume format")));
}

}  // namespace
TEST_F(VolumeLoader, NrrdTensorsWithoutAMeasurementFrameAreInTheSpacesCoordinates) {
    // One voxel, LPS space, no measurement frame: the components are LPS coordinates (the NRRD
    // spec), so in RAS the xz and yz components change sign and xy does not.
    const float comps[7] = {1.0f, 1.0f, 0.1f, 0.2f, 2.0f, 0.3f, 3.0f};
    const std::string path = file("lps.nrrd");
    {
        std::ofstream out(path, std::ios::binary);
        out << "NRRD0004\ntype: float\ndimension: 4\nsizes: 7 1 1 1\nendian: little\n"
               "encoding: raw\nspace: left-posterior-superior\n"
               "space directions: none (1,0,0) (0,1,0) (0,0,1)\n"
               "kinds: 3D-masked-symmetric-matrix domain domain domain\n\n";
        out.write(reinterpret_cast<const char*>(comps), sizeof comps);
    }
    TensorSource s;
    s.tensor = path;
    LoadReport report;
    auto v = load_tensor_volume(s, {}, {}, report);
    ASSERT_TRUE(v) << v.error();
    const Tensor6<float> t = v->at(0);
    EXPECT_FLOAT_EQ(t.xx, 1.0f);
    EXPECT_FLOAT_EQ(t.xy, 0.1f);
    EXPECT_FLOAT_EQ(t.xz, -0.2f);
    EXPECT_FLOAT_EQ(t.yy, 2.0f);
    EXPECT_FLOAT_EQ(t.yz, -0.3f);
    EXPECT_FLOAT_EQ(t.zz, 3.0f);
    // A zero space direction is a singular grid: refused, naming the file.
    const std::string bad = file("singular.nrrd");
    {
        std::ofstream out(bad, std::ios::binary);
        out << "NRRD0004\ntype: float\ndimension: 3\nsizes: 1 1 1\nendian: little\n"
               "encoding: raw\nspace: right-anterior-superior\n"
               "space directions: (1,0,0) (0,0,0) (0,0,1)\n\n";
        const float x = 1.0f;
        out.write(reinterpret_cast<const char*>(&x), sizeof x);
    }
    auto h = read_volume_header(bad);
    ASSERT_FALSE(h);
    EXPECT_THAT(h.error(), AllOf(HasSubstr(bad), HasSubstr("singular")));
}

}  // namespace tc
