#include "volume/nifti_io.hpp"

#include <fmt/format.h>
#include <gtest/gtest.h>

#include <unistd.h>

#include <array>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <limits>
#include <string>
#include <vector>

#include <glm/geometric.hpp>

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

// ---------------------------------------------------------------------------------------------
// Corrupted headers (issue 15): nothing nifticlib would quietly reinterpret is read silently.
// Offsets in a NIfTI-1 header: pixdim 76 (float[8]), qform_code 252, sform_code 254 (int16),
// magic 344 (4 bytes); NIfTI-2: magic 4 (8 bytes), pixdim 104 (double[8]). The test machine is
// little-endian, like the files nifticlib writes on it.

class NiftiHeader : public ::testing::Test {
  protected:
    void SetUp() override {
        const auto* info = ::testing::UnitTest::GetInstance()->current_test_info();
        dir_ = std::filesystem::temp_directory_path() /
               ("tensorcast_nifti_" + std::to_string(::getpid()) + "_" + info->name());
        std::filesystem::remove_all(dir_);
        std::filesystem::create_directories(dir_);
    }
    void TearDown() override {
        std::error_code ec;
        std::filesystem::remove_all(dir_, ec);
    }
    std::string file(const std::string& name) const { return (dir_ / name).string(); }

    /// A 4x3x2 float32 volume placed by an oblique affine with 2 x 2 x 3 mm voxels.
    static RawVolume volume() {
        RawVolume v;
        v.header.dims = {4, 3, 2};
        const double c = std::cos(0.5), s = std::sin(0.5);
        v.header.voxel_to_world = glm::dmat4(1.0);
        v.header.voxel_to_world[0] = glm::dvec4(2 * c, 2 * s, 0, 0);
        v.header.voxel_to_world[1] = glm::dvec4(-2 * s, 2 * c, 0, 0);
        v.header.voxel_to_world[2] = glm::dvec4(0, 0, 3, 0);
        v.header.voxel_to_world[3] = glm::dvec4(-10, 20, -30, 1);
        v.data.resize(24);
        for (std::size_t i = 0; i < v.data.size(); ++i)
            v.data[i] = static_cast<float>(i);
        return v;
    }
    std::string write(const std::string& name, const NiftiWriteOptions& o = {}) const {
        const std::string path = file(name);
        auto ok = write_nifti_volume(path, volume(), o);
        EXPECT_TRUE(ok) << ok.error();
        return path;
    }
    static std::vector<char> bytes(const std::string& path) {
        std::ifstream in(path, std::ios::binary);
        return {std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>()};
    }
    static void put(const std::string& path, const std::vector<char>& b) {
        std::ofstream out(path, std::ios::binary | std::ios::trunc);
        out.write(b.data(), static_cast<std::streamsize>(b.size()));
    }
    template <class T>
    static void patch(const std::string& path, std::size_t offset, T value) {
        auto b = bytes(path);
        ASSERT_GE(b.size(), offset + sizeof value);
        std::memcpy(&b[offset], &value, sizeof value);
        put(path, b);
    }
    static void patch_bytes(const std::string& path, std::size_t offset, const std::string& with) {
        auto b = bytes(path);
        ASSERT_GE(b.size(), offset + with.size());
        std::memcpy(&b[offset], with.data(), with.size());
        put(path, b);
    }
    /// `data` as a gzip file of stored (uncompressed) deflate blocks: a valid .gz by hand.
    static void write_gzip(const std::string& path, const std::vector<char>& data) {
        std::vector<char> out = {'\x1f', '\x8b', 8, 0, 0, 0, 0, 0, 0, 3};
        std::size_t at = 0;
        do {
            const std::size_t n = std::min<std::size_t>(65535, data.size() - at);
            const bool last = at + n == data.size();
            out.push_back(last ? 1 : 0);
            const auto len = static_cast<std::uint16_t>(n), nlen = static_cast<std::uint16_t>(~n);
            for (const std::uint16_t v : {len, nlen}) {
                out.push_back(static_cast<char>(v & 0xff));
                out.push_back(static_cast<char>(v >> 8));
            }
            out.insert(out.end(), data.begin() + static_cast<std::ptrdiff_t>(at),
                       data.begin() + static_cast<std::ptrdiff_t>(at + n));
            at += n;
        } while (at < data.size());
        std::uint32_t crc = 0xffffffffu;
        for (const char ch : data) {
            crc ^= static_cast<unsigned char>(ch);
            for (int k = 0; k < 8; ++k)
                crc = (crc >> 1) ^ (0xedb88320u & (0u - (crc & 1u)));
        }
        crc = ~crc;
        const auto size = static_cast<std::uint32_t>(data.size());
        for (const std::uint32_t v : {crc, size}) {
            for (int k = 0; k < 4; ++k)
                out.push_back(static_cast<char>((v >> (8 * k)) & 0xff));
        }
        put(path, out);
    }

    std::filesystem::path dir_;
};

bool has(const std::string& text, const std::string& part) {
    return text.find(part) != std::string::npos;
}
#define EXPECT_HAS(text, part) EXPECT_TRUE(has((text), (part))) << (text)

/// The warning among `w` that contains `part`, or "".
std::string warning_with(const std::vector<std::string>& w, const std::string& part) {
    for (const auto& x : w) {
        if (has(x, part))
            return x;
    }
    return {};
}

TEST_F(NiftiHeader, CorruptMagicInASingleFileIsRefusedNotReadAsAnalyze) {
    struct Case {
        std::string magic, shown;
    };
    for (const Case& c : {Case{std::string("XYZ\0", 4), "XYZ\\x00"},
                          Case{std::string(4, '\0'), "\\x00\\x00\\x00\\x00"},
                          Case{"n+1\n", "n+1\\x0a"}, Case{"\"\\\xff!", "\\x22\\x5c\\xff!"}}) {
        SCOPED_TRACE(c.shown);
        const std::string path = write("flip.nii");
        ASSERT_TRUE(read_nifti_header(path, {}));
        patch_bytes(path, 344, c.magic);
        for (const std::string& p : {path, file("flip.nii.gz")}) {
            if (p != path)
                write_gzip(p, bytes(path));
            auto h = read_nifti_header(p, {});
            ASSERT_FALSE(h) << p << " read as " << h->format;
            EXPECT_EQ(h.error().rfind(p + ": ", 0), 0u) << h.error();
            EXPECT_HAS(h.error(), "magic \"" + c.shown + "\"");
            EXPECT_HAS(h.error(), "n+1\\x00");
            EXPECT_HAS(h.error(), "ANALYZE");
            auto v = read_volume(p);
            ASSERT_FALSE(v);
            EXPECT_HAS(v.error(), p);
        }
    }
    // The gzip helper itself makes a file nifticlib reads.
    const std::string good = write("good.nii");
    write_gzip(file("good2.nii.gz"), bytes(good));
    auto back = read_volume(file("good2.nii.gz"));
    ASSERT_TRUE(back) << back.error();
    EXPECT_EQ(back->data, volume().data);
}

TEST_F(NiftiHeader, PairMagicInASingleFileIsRefused) {
    const std::string path = write("pair.nii");
    patch_bytes(path, 344, std::string("ni1\0", 4));
    auto h = read_nifti_header(path, {});
    ASSERT_FALSE(h);
    EXPECT_HAS(h.error(), path);
    EXPECT_HAS(h.error(), "magic \"ni1\\x00\"");
    EXPECT_HAS(h.error(), ".hdr/.img pair");
}

TEST_F(NiftiHeader, CorruptNifti2MagicIsRefused) {
    NiftiWriteOptions o;
    o.nifti2 = true;
    const std::string path = write("two.nii", o);
    auto ok = read_nifti_header(path, {});
    ASSERT_TRUE(ok) << ok.error();
    EXPECT_EQ(ok->format, "NIfTI-2");
    patch_bytes(path, 4, "n+9");
    auto h = read_nifti_header(path, {});
    ASSERT_FALSE(h);
    EXPECT_HAS(h.error(), path);
    EXPECT_HAS(h.error(), "NIfTI-2");
    EXPECT_HAS(h.error(), "magic \"n+9\\x00\\x0d\\x0a\\x1a\\x0a\"");
}

TEST_F(NiftiHeader, AnalyzePairLoadsWithANoOrientationWarning) {
    NiftiWriteOptions o;
    o.analyze = true;
    const std::string hdr = write("scan.hdr", o);
    const std::string img = file("scan.img");
    ASSERT_TRUE(std::filesystem::exists(img));
    // A genuine ANALYZE 7.5 header: 348 bytes, no magic.
    const auto b = bytes(hdr);
    ASSERT_EQ(b.size(), 348u);
    EXPECT_EQ(std::string(b.data() + 344, 4), std::string(4, '\0'));
    for (const std::string& p : {hdr, img}) {
        SCOPED_TRACE(p);
        auto v = read_volume(p);
        ASSERT_TRUE(v) << v.error();
        EXPECT_EQ(v->header.format, "ANALYZE 7.5");
        EXPECT_EQ(v->data, volume().data);
        // The oblique affine is gone (ANALYZE has none): voxel sizes alone, no rotation.
        EXPECT_NEAR(v->header.voxel_to_world[0][0], 2.0, 1e-6);
        EXPECT_NEAR(v->header.voxel_to_world[1][1], 2.0, 1e-6);
        EXPECT_NEAR(v->header.voxel_to_world[2][2], 3.0, 1e-6);
        EXPECT_EQ(v->header.voxel_to_world[0][1], 0.0);
        EXPECT_HAS(v->header.transform_source, "ANALYZE");
        ASSERT_EQ(v->header.warnings.size(), 1u);
        EXPECT_EQ(v->header.warnings[0].rfind(p + ": ", 0), 0u) << v->header.warnings[0];
        EXPECT_HAS(v->header.warnings[0], "ANALYZE 7.5");
        EXPECT_HAS(v->header.warnings[0], "no orientation");
    }
    // A NIfTI-1 pair (magic ni1) keeps its sform and has nothing to warn about.
    const std::string nifti_pair = write("pair.hdr");
    auto n = read_volume(nifti_pair);
    ASSERT_TRUE(n) << n.error();
    EXPECT_EQ(n->header.format, "NIfTI-1");
    EXPECT_EQ(n->header.transform_source, "sform (scanner)");
    EXPECT_TRUE(n->header.warnings.empty()) << n->header.warnings.front();
    // ANALYZE needs a pair's name.
    EXPECT_FALSE(write_nifti_volume(file("x.nii"), volume(), o));
}

TEST_F(NiftiHeader, BothTransformCodesZeroIsAWarning) {
    NiftiWriteOptions o;
    o.sform_code = 0;
    o.qform_code = 0;
    const std::string path = write("none.nii", o);
    auto h = read_nifti_header(path, {});
    ASSERT_TRUE(h) << h.error();
    EXPECT_EQ(h->format, "NIfTI-1");
    const std::string w = warning_with(h->warnings, "qform_code and sform_code are both 0");
    EXPECT_EQ(w.rfind(path + ": ", 0), 0u) << w;
    EXPECT_HAS(w, "no orientation");
    // Either code alone is an orientation.
    for (const int sform : {0, 1}) {
        NiftiWriteOptions one;
        one.sform_code = sform;
        one.qform_code = 1 - sform;
        auto g = read_nifti_header(write("one" + std::to_string(sform) + ".nii", one), {});
        ASSERT_TRUE(g) << g.error();
        EXPECT_TRUE(g->warnings.empty()) << g->warnings.front();
    }
}

TEST_F(NiftiHeader, TransformCodesOutOfRangeAreRefused) {
    struct Case {
        std::size_t offset;
        std::int16_t code;
        std::string field;
    };
    for (const Case& c : {Case{254, 7, "sform_code 7"}, Case{254, -1, "sform_code -1"},
                          Case{252, 200, "qform_code 200"}, Case{252, -3, "qform_code -3"}}) {
        SCOPED_TRACE(c.field);
        const std::string path = write("code.nii");
        patch(path, c.offset, c.code);
        auto h = read_nifti_header(path, {});
        ASSERT_FALSE(h) << h->transform_source;
        EXPECT_EQ(h.error().rfind(path + ": ", 0), 0u) << h.error();
        EXPECT_HAS(h.error(), c.field);
    }
    // 5 (template) is a code.
    const std::string path = write("template.nii");
    patch(path, 254, std::int16_t{5});
    auto t = read_nifti_header(path, {});
    ASSERT_TRUE(t) << t.error();
    EXPECT_EQ(t->transform_source, "sform (template)");
}

TEST_F(NiftiHeader, QfacMustBePlusOrMinusOne) {
    NiftiWriteOptions q;
    q.sform_code = 0;  // the qform places the volume
    const std::string ref = write("ref.nii", q);
    auto want = read_nifti_header(ref, {});
    ASSERT_TRUE(want) << want.error();
    ASSERT_TRUE(want->warnings.empty());
    for (const float qfac : {3.0f, 0.5f, -2.0f, std::numeric_limits<float>::quiet_NaN()}) {
        SCOPED_TRACE(qfac);
        const std::string path = write("q.nii", q);
        patch(path, 76, qfac);
        auto h = read_nifti_header(path, {});
        ASSERT_FALSE(h) << h->transform_source;
        EXPECT_EQ(h.error().rfind(path + ": ", 0), 0u) << h.error();
        EXPECT_HAS(h.error(), "pixdim[0] (qfac");
        EXPECT_HAS(h.error(), fmt::format("is {}", static_cast<double>(qfac)));
    }
    // 0: "should not occur", taken as 1 as the standard says, and told.
    const std::string zero = write("zero.nii", q);
    const auto written = bytes(zero);
    float stored = 0;
    std::memcpy(&stored, &written[76], 4);
    ASSERT_EQ(stored, 1.0f);  // this affine is right-handed
    patch(zero, 76, 0.0f);
    auto z = read_nifti_header(zero, {});
    ASSERT_TRUE(z) << z.error();
    EXPECT_EQ(z->voxel_to_world, want->voxel_to_world);
    const std::string w = warning_with(z->warnings, "pixdim[0]");
    EXPECT_EQ(w.rfind(zero + ": ", 0), 0u) << w;
    EXPECT_HAS(w, "taken as 1");
    // With an sform the qform is not used: a bad qfac is only a warning.
    const std::string both = write("both.nii");
    patch(both, 76, 3.0f);
    auto s = read_nifti_header(both, {});
    ASSERT_TRUE(s) << s.error();
    EXPECT_EQ(s->transform_source, "sform (scanner)");
    EXPECT_HAS(warning_with(s->warnings, "pixdim[0]"), "is 3");
}

TEST_F(NiftiHeader, BadVoxelSizesAreRefusedWhereTheyPlaceTheVolume) {
    const float nan = std::numeric_limits<float>::quiet_NaN();
    const float inf = std::numeric_limits<float>::infinity();
    struct Case {
        int sform, qform;
        bool analyze;
        std::size_t axis;
        float value;
        std::string shown;
    };
    for (const Case& c : {Case{0, 1, false, 2, nan, "nan"}, Case{0, 1, false, 1, -2.0f, "-2"},
                          Case{0, 0, false, 1, 0.0f, "0"}, Case{0, 0, false, 3, inf, "inf"},
                          Case{0, 0, true, 1, 0.0f, "0"}, Case{0, 0, true, 2, nan, "nan"}}) {
        SCOPED_TRACE(fmt::format("sform {} qform {} analyze {} pixdim[{}] {}", c.sform, c.qform,
                                 c.analyze, c.axis, c.shown));
        NiftiWriteOptions o;
        o.sform_code = c.sform;
        o.qform_code = c.qform;
        o.analyze = c.analyze;
        const std::string path = write(c.analyze ? "px.hdr" : "px.nii", o);
        patch(path, 76 + 4 * c.axis, c.value);
        auto h = read_nifti_header(path, {});
        ASSERT_FALSE(h) << h->transform_source;
        EXPECT_EQ(h.error().rfind(path + ": ", 0), 0u) << h.error();
        EXPECT_HAS(h.error(), fmt::format("pixdim[{}]", c.axis));
        EXPECT_HAS(h.error(), "is " + c.shown);
    }
    // With an sform (which does not use pixdim) it is a warning.
    const std::string path = write("sform.nii");
    patch(path, 84, nan);
    auto h = read_nifti_header(path, {});
    ASSERT_TRUE(h) << h.error();
    EXPECT_EQ(h->transform_source, "sform (scanner)");
    EXPECT_NEAR(h->voxel_mm.y, 2.0, 1e-6);
    EXPECT_HAS(warning_with(h->warnings, "pixdim[2]"), "nan");
    // NIfTI-2 (double pixdim at 104).
    NiftiWriteOptions two;
    two.nifti2 = true;
    two.sform_code = 0;
    const std::string p2 = write("two.nii", two);
    ASSERT_TRUE(read_nifti_header(p2, {}));
    patch(p2, 104 + 8 * 1, std::numeric_limits<double>::quiet_NaN());
    auto h2 = read_nifti_header(p2, {});
    ASSERT_FALSE(h2);
    EXPECT_HAS(h2.error(), p2);
    EXPECT_HAS(h2.error(), "pixdim[1]");
}

}  // namespace
}  // namespace tc
