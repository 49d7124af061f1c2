#include "volume/volume_file.hpp"

#include <gtest/gtest.h>

#include <unistd.h>

#include <cmath>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <limits>
#include <sstream>
#include <string>

namespace tc {
namespace {

namespace fs = std::filesystem;

class NrrdIo : public ::testing::Test {
  protected:
    void SetUp() override {
        const auto* info = ::testing::UnitTest::GetInstance()->current_test_info();
        dir_ = fs::temp_directory_path() /
               ("tensorcast_nrrd_" + std::to_string(::getpid()) + "_" + info->name());
        fs::remove_all(dir_);
        fs::create_directories(dir_);
    }
    void TearDown() override {
        std::error_code ec;
        fs::remove_all(dir_, ec);
    }
    std::string path(const std::string& name) const { return (dir_ / name).string(); }
    static void write_file(const std::string& p, const std::string& bytes) {
        std::ofstream out(p, std::ios::binary | std::ios::trunc);
        out.write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
    }
    static std::string read_file(const std::string& p) {
        std::ifstream in(p, std::ios::binary);
        std::ostringstream s;
        s << in.rdbuf();
        return s.str();
    }

    fs::path dir_;
};

// Expects an error that names the file and says `phrase`.
#define EXPECT_NRRD_ERROR(result, file, phrase)                                                 \
    do {                                                                                        \
        ASSERT_FALSE(result) << "expected an error for " << (file);                             \
        EXPECT_EQ((result).error().rfind(std::string(file) + ": ", 0), 0u) << (result).error(); \
        EXPECT_NE((result).error().find(phrase), std::string::npos) << (result).error();        \
    } while (0)

bool same_floats(const std::vector<float>& a, const std::vector<float>& b) {
    return a.size() == b.size() &&
           (a.empty() || std::memcmp(a.data(), b.data(), a.size() * sizeof(float)) == 0);
}

RawVolume scalar_volume() {
    RawVolume v;
    v.header.dims = {4, 3, 2};
    v.header.voxel_to_world = glm::dmat4(1.0);
    // An oblique, non-representable-in-decimal transform: it must come back bit for bit.
    v.header.voxel_to_world[0] = glm::dvec4(0.1, 0.2, -0.3, 0.0);
    v.header.voxel_to_world[1] = glm::dvec4(-1.0 / 3.0, 2.5, 0.7, 0.0);
    v.header.voxel_to_world[2] = glm::dvec4(0.01, -0.02, 3.3, 0.0);
    v.header.voxel_to_world[3] = glm::dvec4(-90.123456789, 126.5, -72.25, 1.0);
    v.data.resize(24);
    for (std::size_t i = 0; i < v.data.size(); ++i)
        v.data[i] = 0.1f * static_cast<float>(i) - 1.0f;
    v.data[5] = std::numeric_limits<float>::quiet_NaN();
    v.data[6] = std::numeric_limits<float>::infinity();
    v.data[7] = -std::numeric_limits<float>::infinity();
    return v;
}

TEST_F(NrrdIo, ScalarRoundTrip) {
    const RawVolume v = scalar_volume();
    for (const std::string name : {"scalar.nrrd", "scalar.nhdr"}) {
        const std::string p = path(name);
        auto w = write_nrrd(p, v);
        ASSERT_TRUE(w) << w.error();
        auto back = read_nrrd_volume(p, {});
        ASSERT_TRUE(back) << back.error();
        EXPECT_EQ(back->header.format, "NRRD");
        EXPECT_EQ(back->header.datatype, "float32");
        EXPECT_EQ(back->header.dims, v.header.dims);
        EXPECT_EQ(back->header.components, 1);
        EXPECT_EQ(back->header.spatial_ndim, 3);
        EXPECT_EQ(back->header.intent_name, "");
        EXPECT_FALSE(back->header.measurement_frame);
        EXPECT_EQ(back->header.data_bytes, 24u * 4u);
        EXPECT_TRUE(same_floats(back->data, v.data)) << name;
        for (int c = 0; c < 4; ++c) {
            for (int r = 0; r < 4; ++r)
                EXPECT_EQ(back->header.voxel_to_world[c][r], v.header.voxel_to_world[c][r])
                    << name << " column " << c << " row " << r;
        }
        EXPECT_DOUBLE_EQ(back->header.voxel_mm.z, glm::length(glm::dvec3(0.01, -0.02, 3.3)));
        EXPECT_NE(back->header.transform_source.find("right-anterior-superior"), std::string::npos);
        EXPECT_TRUE(back->header.warnings.empty()) << back->header.warnings.front();
    }
    EXPECT_TRUE(fs::exists(path("scalar.raw")));  // the .nhdr's data file
}

TEST_F(NrrdIo, TensorRoundTripWithMeasurementFrame) {
    RawVolume v;
    v.header.dims = {3, 2, 2};
    v.header.components = 7;
    v.header.voxel_to_world = glm::dmat4(1.0);
    v.header.voxel_to_world[0][0] = 2.0;
    v.header.voxel_to_world[1][1] = 2.0;
    v.header.voxel_to_world[2][2] = 2.5;
    v.header.voxel_to_world[3] = glm::dvec4(-3.0, 4.0, 5.0, 1.0);
    const double s = std::sqrt(0.5);
    glm::dmat3 mf(1.0);
    mf[0] = glm::dvec3(s, s, 0.0);  // columns: 45 degrees about z
    mf[1] = glm::dvec3(-s, s, 0.0);
    mf[2] = glm::dvec3(0.0, 0.0, 1.0);
    v.header.measurement_frame = mf;
    v.data.resize(7 * 12);
    for (std::size_t i = 0; i < v.data.size(); ++i)
        v.data[i] = static_cast<float>(i) * 0.001f + (i % 7 == 0 ? 1.0f : 0.0f);

    const std::string p = path("tensor.nrrd");
    auto w = write_nrrd(p, v);
    ASSERT_TRUE(w) << w.error();
    auto header = read_nrrd_header(p, {});
    ASSERT_TRUE(header) << header.error();
    EXPECT_EQ(header->components, 7);
    EXPECT_EQ(header->intent_name, "3D-masked-symmetric-matrix");
    EXPECT_EQ(header->data_bytes, 7u * 12u * 4u);

    auto back = read_nrrd_volume(p, {});
    ASSERT_TRUE(back) << back.error();
    EXPECT_EQ(back->header.dims, v.header.dims);
    EXPECT_EQ(back->header.components, 7);
    EXPECT_TRUE(same_floats(back->data, v.data));
    EXPECT_EQ(back->header.voxel_to_world, v.header.voxel_to_world);
    ASSERT_TRUE(back->header.measurement_frame);
    for (int c = 0; c < 3; ++c) {
        for (int r = 0; r < 3; ++r)
            EXPECT_EQ((*back->header.measurement_frame)[c][r], mf[c][r]) << c << "," << r;
    }
    EXPECT_NE(read_file(p).find("measurement frame:"), std::string::npos);

    // Other component counts are a "list" axis.
    v.header.components = 3;
    v.header.measurement_frame.reset();
    v.data.resize(3 * 12);
    ASSERT_TRUE(write_nrrd(path("list.nrrd"), v));
    auto list = read_nrrd_volume(path("list.nrrd"), {});
    ASSERT_TRUE(list) << list.error();
    EXPECT_EQ(list->header.intent_name, "list");
    EXPECT_TRUE(same_floats(list->data, v.data));
}

TEST_F(NrrdIo, LpsFileReadsAsRas) {
    // 2x2x2 int16, little endian, values 1..8 in file order (x fastest), bytes by hand.
    const std::string p = path("lps.nrrd");
    std::string text =
        "NRRD0004\n"
        "type: short\n"
        "dimension: 3\n"
        "space: left-posterior-superior\n"
        "sizes: 2 2 2\n"
        "space directions: (1.5,0.25,0) (0,2,0.5) (0.75,0,3)\n"
        "kinds: domain domain domain\n"
        "endian: little\n"
        "encoding: raw\n"
        "space origin: (10,-20,30)\n"
        "\n";
    text += std::string("\x01\x00\x02\x00\x03\x00\x04\x00\x05\x00\x06\x00\x07\x00\x08\x00", 16);
    write_file(p, text);

    auto v = read_nrrd_volume(p, {});
    ASSERT_TRUE(v) << v.error();
    EXPECT_EQ(v->header.datatype, "int16");
    EXPECT_EQ(v->header.data_bytes, 16u);
    const std::vector<float> expect{1, 2, 3, 4, 5, 6, 7, 8};
    EXPECT_EQ(v->data, expect);
    // RAS = diag(-1,-1,1) * LPS: the x and y rows of the matrix change sign.
    glm::dmat4 m(1.0);
    m[0] = glm::dvec4(-1.5, -0.25, 0.0, 0.0);
    m[1] = glm::dvec4(-0.0, -2.0, 0.5, 0.0);
    m[2] = glm::dvec4(-0.75, -0.0, 3.0, 0.0);
    m[3] = glm::dvec4(-10.0, 20.0, 30.0, 1.0);
    for (int c = 0; c < 4; ++c) {
        for (int r = 0; r < 4; ++r)
            EXPECT_EQ(v->header.voxel_to_world[c][r], m[c][r]) << "column " << c << " row " << r;
    }
    EXPECT_DOUBLE_EQ(v->header.voxel_mm.x, std::sqrt(1.5 * 1.5 + 0.25 * 0.25));
    EXPECT_DOUBLE_EQ(v->header.voxel_mm.y, std::sqrt(4.0 + 0.25));
    EXPECT_NE(v->header.transform_source.find("left-posterior-superior -> RAS"), std::string::npos)
        << v->header.transform_source;
}

TEST_F(NrrdIo, ComponentAxisLastGivesSameData) {
    // 3 components on a 2x2x2 grid, uint8, value 10*c + i (i: voxel index, x fastest).
    std::string first, last;
    for (int i = 0; i < 8; ++i) {
        for (int c = 0; c < 3; ++c)
            first += static_cast<char>(10 * c + i);
    }
    for (int c = 0; c < 3; ++c) {
        for (int i = 0; i < 8; ++i)
            last += static_cast<char>(10 * c + i);
    }
    const std::string common =
        "type: uchar\ndimension: 4\nspace: right-anterior-superior\nencoding: raw\n"
        "space origin: (1,2,3)\n";
    write_file(path("first.nrrd"), "NRRD0004\n" + common +
                                       "sizes: 3 2 2 2\nkinds: vector space space space\n"
                                       "space directions: none (1,0,0) (0,1,0) (0,0,1)\n\n" +
                                       first);
    write_file(path("last.nrrd"), "NRRD0004\n" + common +
                                      "sizes: 2 2 2 3\nkinds: space space space vector\n"
                                      "space directions: (1,0,0) (0,1,0) (0,0,1) none\n\n" +
                                      last);
    auto a = read_nrrd_volume(path("first.nrrd"), {});
    auto b = read_nrrd_volume(path("last.nrrd"), {});
    ASSERT_TRUE(a) << a.error();
    ASSERT_TRUE(b) << b.error();
    std::vector<float> expect;
    for (int c = 0; c < 3; ++c) {
        for (int i = 0; i < 8; ++i)
            expect.push_back(static_cast<float>(10 * c + i));
    }
    EXPECT_EQ(a->data, expect);
    EXPECT_EQ(b->data, expect);
    EXPECT_EQ(a->header.components, 3);
    EXPECT_EQ(b->header.components, 3);
    EXPECT_EQ(b->header.intent_name, "vector");
    EXPECT_EQ(a->header.voxel_to_world, b->header.voxel_to_world);
    EXPECT_EQ(b->header.voxel_to_world[3], glm::dvec4(1, 2, 3, 1));
}

TEST_F(NrrdIo, MeasurementFrameRotation) {
    // The NRRD format spec: each parenthesised vector of "measurement frame" is a COLUMN of the
    // matrix taking measurement-frame coordinates to world ("space") coordinates. Teem stores
    // measurementFrame[i][j] as column i, row j. Here the columns are (0,1,0), (-1,0,0),
    // (0,0,1): +90 degrees about z, so the frame's x axis is world +y (rows: [0 -1 0; 1 0 0;
    // 0 0 1]).
    const std::string header_tail =
        "type: float\ndimension: 3\nsizes: 1 1 1\nendian: little\nencoding: raw\n"
        "space directions: (1,0,0) (0,1,0) (0,0,1)\n"
        "measurement frame: (0,1,0) (-1,0,0) (0,0,1)\n\n" +
        std::string(4, '\0');
    write_file(path("ras.nrrd"), "NRRD0005\nspace: right-anterior-superior\n" + header_tail);
    write_file(path("lps.nrrd"), "NRRD0005\nspace: left-posterior-superior\n" + header_tail);

    auto ras = read_nrrd_header(path("ras.nrrd"), {});
    ASSERT_TRUE(ras) << ras.error();
    ASSERT_TRUE(ras->measurement_frame);
    const glm::dmat3& m = *ras->measurement_frame;  // glm: m[column][row]
    EXPECT_EQ(m[0][0], 0.0);
    EXPECT_EQ(m[0][1], 1.0);
    EXPECT_EQ(m[0][2], 0.0);
    EXPECT_EQ(m[1][0], -1.0);
    EXPECT_EQ(m[1][1], 0.0);
    EXPECT_EQ(m[1][2], 0.0);
    EXPECT_EQ(m[2][0], 0.0);
    EXPECT_EQ(m[2][1], 0.0);
    EXPECT_EQ(m[2][2], 1.0);
    EXPECT_EQ(m * glm::dvec3(1, 0, 0), glm::dvec3(0, 1, 0));

    // In an LPS file the same frame maps to LPS world; to RAS its x and y rows change sign.
    auto lps = read_nrrd_header(path("lps.nrrd"), {});
    ASSERT_TRUE(lps) << lps.error();
    ASSERT_TRUE(lps->measurement_frame);
    const glm::dmat3& l = *lps->measurement_frame;
    EXPECT_EQ(l[0][0], 0.0);
    EXPECT_EQ(l[0][1], -1.0);
    EXPECT_EQ(l[0][2], 0.0);
    EXPECT_EQ(l[1][0], 1.0);
    EXPECT_EQ(l[1][1], 0.0);
    EXPECT_EQ(l[1][2], 0.0);
    EXPECT_EQ(l[2][0], 0.0);
    EXPECT_EQ(l[2][1], 0.0);
    EXPECT_EQ(l[2][2], 1.0);
}

TEST_F(NrrdIo, SpacingsWithoutSpace) {
    write_file(path("plain.nrrd"),
               "NRRD0004\ntype: uchar\ndimension: 2\nsizes: 3 2\nspacings: 0.5 2\n"
               "axis mins: 10 -4\nencoding: raw\n\n" +
                   std::string("\x01\x02\x03\x04\x05\x06", 6));
    auto v = read_nrrd_volume(path("plain.nrrd"), {});
    ASSERT_TRUE(v) << v.error();
    EXPECT_EQ(v->header.spatial_ndim, 2);
    EXPECT_EQ(v->header.dims, (std::array<std::int64_t, 3>{3, 2, 1}));
    EXPECT_EQ(v->header.voxel_to_world[0][0], 0.5);
    EXPECT_EQ(v->header.voxel_to_world[1][1], 2.0);
    EXPECT_EQ(v->header.voxel_to_world[3][0], 10.0);
    EXPECT_EQ(v->header.voxel_to_world[3][1], -4.0);
    EXPECT_EQ(v->data, (std::vector<float>{1, 2, 3, 4, 5, 6}));
}

TEST_F(NrrdIo, TruncatedRawData) {
    const std::string p = path("short.nrrd");
    write_file(p,
               "NRRD0004\ntype: float\ndimension: 3\nsizes: 10 10 10\nendian: little\n"
               "encoding: raw\n\n" +
                   std::string(1200, '\0'));
    auto h = read_nrrd_header(p, {});
    EXPECT_NRRD_ERROR(h, p,
                      "header says 10x10x10 float32 values (4000 bytes) but the file holds only "
                      "1200 bytes after the header");
    auto v = read_nrrd_volume(p, {});
    EXPECT_NRRD_ERROR(v, p, "holds only 1200 bytes");
}

TEST_F(NrrdIo, TruncatedGzipData) {
    RawVolume v;
    v.header.dims = {16, 16, 16};
    v.data.resize(16 * 16 * 16);
    for (std::size_t i = 0; i < v.data.size(); ++i)
        v.data[i] = std::sin(static_cast<float>(i));  // compresses poorly: a long stream
    const std::string p = path("cut.nrrd");
    ASSERT_TRUE(write_nrrd(p, v));
    const std::string whole = read_file(p);
    EXPECT_NE(whole.find("encoding: gzip"), std::string::npos);
    const std::size_t data_start = whole.find("\n\n") + 2;
    ASSERT_GT(whole.size(), data_start + 100);
    write_file(p, whole.substr(0, data_start + (whole.size() - data_start) / 2));
    auto back = read_nrrd_volume(p, {});
    EXPECT_NRRD_ERROR(back, p, "gzip-compressed data is truncated or corrupt");

    // Garbage instead of a gzip stream.
    write_file(p, whole.substr(0, data_start) + std::string(200, 'x'));
    auto garbage = read_nrrd_volume(p, {});
    EXPECT_NRRD_ERROR(garbage, p, "truncated or corrupt");
}

TEST_F(NrrdIo, Bzip2DataWholeAndTruncated) {
    // bzip2 of the bytes 1..32 (Python's bz2.compress).
    const std::string bz(
        "\x42\x5a\x68\x39\x31\x41\x59\x26\x53\x59\xb3\xf0\x2a\x8a\x00\x00\x00\x70\x00\x3f"
        "\xff\xff\xff\xc0\x00\x20\x00\x31\x8c\x00\x13\x00\x01\x30\xa0\x4c\x4c\x98\x09\x80"
        "\x07\x04\x32\x17\xc3\x1d\x1e\xa5\x5f\x2d\x8d\x73\xe1\x1f\xe5\x3a\x56\xd7\xc6\x75"
        "\xbe\x74\x5d\xc9\x14\xe1\x42\x42\xcf\xc0\xaa\x28",
        72);
    const std::string head =
        "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 2 4 4\nencoding: bzip2\n\n";
    const std::string whole = path("whole.nrrd"), cut = path("cut.nrrd");
    write_file(whole, head + bz);
    write_file(cut, head + bz.substr(0, 40));
    auto v = read_nrrd_volume(whole, {});
    ASSERT_TRUE(v) << v.error();
    std::vector<float> expect;
    for (int i = 1; i <= 32; ++i)
        expect.push_back(static_cast<float>(i));
    EXPECT_EQ(v->data, expect);
    auto bad = read_nrrd_volume(cut, {});
    EXPECT_NRRD_ERROR(bad, cut, "bzip2-compressed data is truncated or corrupt");
}

TEST_F(NrrdIo, ZeroOrNegativeSize) {
    const std::string zero = path("zero.nrrd"), neg = path("neg.nrrd");
    write_file(zero,
               "NRRD0004\ntype: float\ndimension: 3\nsizes: 3 0 2\nendian: little\n"
               "encoding: raw\n\n");
    write_file(neg,
               "NRRD0004\ntype: float\ndimension: 3\nsizes: 3 -2 2\nendian: little\n"
               "encoding: raw\n\n");
    auto z = read_nrrd_header(zero, {});
    EXPECT_NRRD_ERROR(z, zero, "axis 1 has a size of 0");
    auto n = read_nrrd_volume(neg, {});
    EXPECT_NRRD_ERROR(n, neg, "axis 1 has a size of -2");
}

TEST_F(NrrdIo, AbsurdSizeRefusedWithoutAllocation) {
    const std::string p = path("huge.nrrd");
    write_file(p,
               "NRRD0004\ntype: float\ndimension: 3\nsizes: 100000 100000 100000\n"
               "endian: little\nencoding: raw\n\n");
    ReadLimits limits;
    limits.max_axis = 4096;
    auto a = read_nrrd_volume(p, limits);
    EXPECT_NRRD_ERROR(a, p, "more than the limit of 4096 per spatial axis");

    limits.max_axis = 1'000'000;
    limits.max_values = 1 << 20;
    auto b = read_nrrd_volume(p, limits);
    EXPECT_NRRD_ERROR(b, p, "more than the limit of 1048576 values");
}

TEST_F(NrrdIo, OverlongHeaderLinesAreRefusedBeforeTeemReadsThem) {
    // Found by fuzz_nrrd_header: Teem 1.12 formats a parse error quoting a field into a fixed
    // stack buffer; a field of ~1 KB it cannot parse smashed the stack.
    const std::string p = path("long.nrrd");
    write_file(p, "NRRD0004\ntype: float\ndimension: 3\nsizes: 3 2 2\nkinds: space space space " +
                      std::string(1200, 'x') + "\nendian: little\nencoding: raw\n\n");
    auto h = read_nrrd_header(p, {});
    EXPECT_NRRD_ERROR(h, p, "header line 5 is");
}

TEST_F(NrrdIo, UnsupportedType) {
    const std::string i64 = path("i64.nrrd"), block = path("block.nrrd");
    write_file(i64,
               "NRRD0004\ntype: int64\ndimension: 3\nsizes: 2 2 2\nendian: little\n"
               "encoding: raw\n\n" +
                   std::string(64, '\0'));
    write_file(block,
               "NRRD0004\ntype: block\nblock size: 4\ndimension: 3\nsizes: 2 2 2\n"
               "endian: little\nencoding: raw\n\n" +
                   std::string(32, '\0'));
    auto a = read_nrrd_volume(i64, {});
    EXPECT_NRRD_ERROR(a, i64, "values of type int64 are not supported");
    auto b = read_nrrd_header(block, {});
    EXPECT_NRRD_ERROR(b, block, "values of type block are not supported");
}

TEST_F(NrrdIo, DetachedDataOutsideRoot) {
    fs::create_directories(dir_ / "root");
    fs::create_directories(dir_ / "outside");
    write_file(path("outside/vol.raw"), std::string(8, '\x01'));
    write_file(path("root/inside.raw"), std::string(8, '\x02'));
    const std::string head = "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 2 2 2\nencoding: raw\n";
    const std::string escape = path("root/escape.nhdr");
    write_file(escape, head + "data file: ../outside/vol.raw\n");
    fs::create_symlink(dir_ / "outside" / "vol.raw", dir_ / "root" / "link.raw");
    const std::string link = path("root/link.nhdr");
    write_file(link, head + "data file: link.raw\n");
    const std::string absolute = path("root/absolute.nhdr");
    write_file(absolute, head + "data file: " + path("outside/vol.raw") + "\n");
    const std::string ok = path("root/ok.nhdr");
    write_file(ok, head + "data file: ./inside.raw\n");

    ReadLimits limits;
    limits.root = (dir_ / "root").string();
    for (const std::string& p : {escape, link, absolute}) {
        auto h = read_nrrd_header(p, limits);
        EXPECT_NRRD_ERROR(h, p, "refers to a data file outside the data root");
        auto v = read_nrrd_volume(p, limits);
        EXPECT_NRRD_ERROR(v, p, "refers to a data file outside the data root");
    }
    auto fine = read_nrrd_volume(ok, limits);
    ASSERT_TRUE(fine) << fine.error();
    EXPECT_EQ(fine->data, std::vector<float>(8, 2.0f));
    // Without a root, anything goes.
    auto anywhere = read_nrrd_volume(escape, {});
    ASSERT_TRUE(anywhere) << anywhere.error();
    EXPECT_EQ(anywhere->data, std::vector<float>(8, 1.0f));
}

TEST_F(NrrdIo, MissingDataFile) {
    const std::string p = path("missing.nhdr");
    write_file(p,
               "NRRD0004\ntype: float\ndimension: 3\nsizes: 2 2 2\nendian: little\n"
               "encoding: raw\ndata file: nothing.raw\n");
    auto h = read_nrrd_header(p, {});
    EXPECT_NRRD_ERROR(h, p, "data file \"nothing.raw\" does not exist");
    auto missing = read_nrrd_volume(path("no_such.nrrd"), {});
    EXPECT_NRRD_ERROR(missing, path("no_such.nrrd"), "no such file");
}

// Finding 8 of docs/fuzzing.md: a pattern naming millions of files was listed (and each file
// looked up) before the count was refused, and a name with a NUL byte resolved to the file
// named by its part before the NUL (here the header itself), so every name "existed".
TEST_F(NrrdIo, DataFilePatternsAreCountedBeforeAnyNameAndNamesWithNulAreRefused) {
    write_file(path("s001.raw"), std::string(4, '\0'));
    write_file(path("s002.raw"), std::string(4, '\0'));
    const std::string head =
        "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 2 2 2\nencoding: raw\ndata file: ";
    const std::string many = path("many.nhdr");
    write_file(many, head + "s%03d.raw 1 777777777777777777 1\n");
    EXPECT_NRRD_ERROR(read_nrrd_header(many, {}), many,
                      "names 777777777777777777 files (min 1, max 777777777777777777, step 1); at "
                      "most 65536 are read");
    // The widest span a 64-bit pattern can have, both ways, without overflow.
    const std::string widest = path("widest.nhdr");
    write_file(widest, head + "s%d.raw -9223372036854775808 9223372036854775807 1\n");
    EXPECT_NRRD_ERROR(read_nrrd_header(widest, {}), widest, "names 2^64 files");
    const std::string down = path("down.nhdr");
    write_file(down, head + "s%d.raw 9223372036854775807 -9223372036854775808 -3\n");
    EXPECT_NRRD_ERROR(read_nrrd_header(down, {}), down, "files (min 9223372036854775807");
    // The last value of a pattern that ends at the largest 64-bit value is read, not overflowed.
    const std::string top = path("top.nhdr");
    write_file(top, head + "s%d.raw 9223372036854775806 9223372036854775807 1\n");
    EXPECT_NRRD_ERROR(read_nrrd_header(top, {}), top,
                      "data file \"s9223372036854775806.raw\" does not exist");
    // A NUL byte in the name: refused, not read as "many.nhdr".
    const std::string nul = path("nul.nhdr");
    constexpr char kNulName[] = "many.nhdr\0%d 1 3 1\n";
    write_file(nul, head + std::string(kNulName, sizeof(kNulName) - 1));
    EXPECT_NRRD_ERROR(read_nrrd_header(nul, {}), nul, "a data file name holds a NUL byte");
    // A pattern within the limit still works (one file per slice).
    const std::string one = path("one.nhdr");
    write_file(one, head + "s%03d.raw 1 2 1\n");
    auto fine = read_nrrd_header(one, {});
    EXPECT_TRUE(fine) << fine.error();
}

TEST_F(NrrdIo, DetachedDataTooShort) {
    write_file(path("d.raw"), std::string(7, '\0'));
    const std::string p = path("d.nhdr");
    write_file(p,
               "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 2 2 2\nencoding: raw\n"
               "data file: d.raw\n");
    auto h = read_nrrd_header(p, {});
    EXPECT_NRRD_ERROR(h, p, "data file \"d.raw\" holds only 7 bytes");
}

// ----- orientation fields missing or not anatomical (issue 15) --------------------------------

/// The warning among `w` that contains `part`, or "".
std::string warning_with(const std::vector<std::string>& w, const std::string& part) {
    for (const auto& x : w) {
        if (x.find(part) != std::string::npos)
            return x;
    }
    return {};
}

// Expects a warning that names the file and says `phrase`.
#define EXPECT_NRRD_WARNING(header, file, phrase)                                   \
    do {                                                                            \
        const std::string w_ = warning_with((header).warnings, phrase);             \
        EXPECT_FALSE(w_.empty()) << "no warning with \"" << (phrase) << "\" among " \
                                 << (header).warnings.size();                       \
        EXPECT_EQ(w_.rfind(std::string(file) + ": ", 0), 0u) << w_;                 \
    } while (0)

const std::string kEightBytes = "\n" + std::string(8, '\x01');
const std::string kGrid = "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 2 2 2\nencoding: raw\n";

TEST_F(NrrdIo, NoSpaceIsAWarningOfNoOrientation) {
    const std::string spaced = path("spacings.nrrd"), bare = path("bare.nrrd");
    write_file(spaced, kGrid + "spacings: 0.5 2 3\n" + kEightBytes);
    write_file(bare, kGrid + kEightBytes);
    auto s = read_nrrd_volume(spaced, {});
    ASSERT_TRUE(s) << s.error();
    EXPECT_EQ(s->header.voxel_to_world[2][2], 3.0);
    EXPECT_NRRD_WARNING(s->header, spaced, "no \"space\" and no \"space directions\"");
    EXPECT_NRRD_WARNING(s->header, spaced, "no orientation");
    EXPECT_NRRD_WARNING(s->header, spaced, "axis spacings");
    auto b = read_nrrd_header(bare, {});
    ASSERT_TRUE(b) << b.error();
    EXPECT_NRRD_WARNING(*b, bare, "no orientation");
    EXPECT_NRRD_WARNING(*b, bare, "1 mm voxels");
}

TEST_F(NrrdIo, SpaceDimensionWithoutANamedSpaceIsAWarning) {
    const std::string p = path("unnamed.nrrd");
    write_file(p, kGrid +
                      "space dimension: 3\nspace directions: (1,0,0) (0,1,0) (0,0,1)\n"
                      "space origin: (0,0,0)\n" +
                      kEightBytes);
    auto h = read_nrrd_header(p, {});
    ASSERT_TRUE(h) << h.error();
    EXPECT_NRRD_WARNING(*h, p, "\"space dimension\" 3 without a named \"space\"");
    EXPECT_NRRD_WARNING(*h, p, "taken as RAS");
}

TEST_F(NrrdIo, NonAnatomicalSpaceIsAWarning) {
    for (const std::string space : {"3D-right-handed", "3D-left-handed", "scanner-xyz"}) {
        SCOPED_TRACE(space);
        const std::string p = path(space + ".nrrd");
        write_file(p, kGrid + "space: " + space +
                          "\nspace directions: (1,0,0) (0,1,0) (0,0,1)\nspace origin: (0,0,0)\n" +
                          kEightBytes);
        auto h = read_nrrd_header(p, {});
        ASSERT_TRUE(h) << h.error();
        EXPECT_NRRD_WARNING(*h, p, "space \"" + space + "\" is not an anatomical space");
    }
    // The anatomical ones are not.
    const std::string lps = path("lps.nrrd");
    write_file(lps, kGrid +
                        "space: LPS\nspace directions: (1,0,0) (0,1,0) (0,0,1)\n"
                        "space origin: (0,0,0)\n" +
                        kEightBytes);
    auto h = read_nrrd_header(lps, {});
    ASSERT_TRUE(h) << h.error();
    EXPECT_TRUE(h->warnings.empty()) << h->warnings.front();
}

TEST_F(NrrdIo, MissingSpaceOriginIsAWarning) {
    const std::string p = path("no_origin.nrrd");
    write_file(p, kGrid + "space: RAS\nspace directions: (1,0,0) (0,1,0) (0,0,1)\n" + kEightBytes);
    auto h = read_nrrd_header(p, {});
    ASSERT_TRUE(h) << h.error();
    EXPECT_EQ(h->voxel_to_world[3], glm::dvec4(0, 0, 0, 1));
    EXPECT_NRRD_WARNING(*h, p, "no \"space origin\"");
}

TEST_F(NrrdIo, UnknownSpaceIsRefused) {
    const std::string p = path("sideways.nrrd");
    write_file(
        p, kGrid + "space: sideways\nspace directions: (1,0,0) (0,1,0) (0,0,1)\n" + kEightBytes);
    auto h = read_nrrd_header(p, {});
    EXPECT_NRRD_ERROR(h, p, "space");
    EXPECT_NE(h.error().find("sideways"), std::string::npos) << h.error();
}

TEST_F(NrrdIo, SpaceWithoutSpaceDirectionsIsRefused) {
    const std::string p = path("no_directions.nrrd");
    write_file(p, kGrid + "space: RAS\nspace origin: (0,0,0)\n" + kEightBytes);
    auto h = read_nrrd_header(p, {});
    EXPECT_NRRD_ERROR(h, p, "space directions");
}

}  // namespace
}  // namespace tc
