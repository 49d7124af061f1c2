#include "data/datasets.hpp"

#include <gtest/gtest.h>

#include <condition_variable>
#include <filesystem>
#include <fstream>
#include <limits>
#include <mutex>

#include <nlohmann/json.hpp>

#include "volume/nifti_io.hpp"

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
    const auto built = build_dataset(builtin_phantom_entry());
    ASSERT_TRUE(built) << built.error();
    const auto& d = *built;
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
    DatasetEntry small;
    small.id = "small";
    small.title = "Small";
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
    EXPECT_EQ((*a)->dti->grid.dims, glm::ivec3(12, 14, 10));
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

// ---- catalogue entries with files, and the store's sharing, release and budgets -------------

namespace tc {
namespace {

namespace fs = std::filesystem;

struct TempDir {
    fs::path path;
    explicit TempDir(const std::string& name)
        : path(fs::temp_directory_path() /
               ("tensorcast_ds_" + std::to_string(::getpid()) + "_" + name)) {
        fs::remove_all(path);
        fs::create_directories(path);
    }
    ~TempDir() { fs::remove_all(path); }
    std::string operator/(const std::string& f) const { return (path / f).string(); }
};

/// A small world-frame tensor volume (MRtrix layout, so the header says its order).
void write_tensors(const std::string& file, glm::ivec3 dims, const glm::dmat4& affine) {
    RawVolume v;
    v.header.dims = {dims.x, dims.y, dims.z};
    v.header.components = 6;
    v.header.voxel_to_world = affine;
    const std::size_t n = static_cast<std::size_t>(dims.x) * dims.y * dims.z;
    v.data.assign(n * 6, 0.0f);
    for (std::size_t i = 0; i < n; ++i) {
        v.data[0 * n + i] = 1.7e-3f;  // D11: a left-right fibre everywhere
        v.data[1 * n + i] = 0.3e-3f;
        v.data[2 * n + i] = 0.3e-3f;
    }
    NiftiWriteOptions o;
    o.description = "MRtrix version: 3.0.4";
    ASSERT_TRUE(write_nifti_volume(file, v, o));
}

void write_scalar(const std::string& file, glm::ivec3 dims, const glm::dmat4& affine) {
    RawVolume v;
    v.header.dims = {dims.x, dims.y, dims.z};
    v.header.voxel_to_world = affine;
    v.data.assign(static_cast<std::size_t>(dims.x) * dims.y * dims.z, 0.5f);
    ASSERT_TRUE(write_nifti_volume(file, v));
}

glm::dmat4 grid_affine(double spacing, glm::dvec3 origin) {
    glm::dmat4 a(spacing);
    a[3] = glm::dvec4(origin, 1.0);
    return a;
}

std::string write_file(const std::string& path, const std::string& text) {
    std::ofstream(path) << text;
    return path;
}

TEST(Catalogue, ReadsFileEntriesUnderTheDataRoot) {
    TempDir dir("files");
    fs::create_directories(dir.path / "data" / "sub01");
    write_tensors(dir / "data/sub01/tensor.nii.gz", {4, 4, 4}, grid_affine(2, {-3, -3, -3}));
    write_scalar(dir / "data/sub01/t1.nii.gz", {8, 8, 8}, grid_affine(1, {-3.5, -3.5, -3.5}));
    write_file(dir / "data/sub01/dwi.bval", "0 1000\n");
    write_file(dir / "data/sub01/dwi.bvec", "0 1\n0 0\n0 0\n");
    const std::string cat = write_file(dir / "catalog.json", R"({"data_root": "data", "datasets": [
        {"id": "s1", "kind": "files", "title": "Subject 1",
         "tensor": {"file": "sub01/tensor.nii.gz", "layout": "mrtrix", "frame": "world"},
         "mri": "sub01/t1.nii.gz", "mask": "sub01/t1.nii.gz", "midsagittal_x_mm": 1.5},
        {"id": "s1-raw", "kind": "files",
         "dwi": {"file": "sub01/t1.nii.gz", "bval": "sub01/dwi.bval", "bvec": "sub01/dwi.bvec",
                 "fit": "ols"}}]})");
    auto c = read_catalog(cat);
    ASSERT_TRUE(c) << c.error();
    ASSERT_EQ(c->size(), 2u);
    const auto& e = (*c)[0];
    EXPECT_EQ(e.kind, DatasetEntry::Kind::files);
    EXPECT_EQ(e.tensors.tensor, fs::canonical(dir.path / "data/sub01/tensor.nii.gz").string());
    EXPECT_EQ(e.tensors.layout, TensorLayout::mrtrix);
    EXPECT_EQ(e.tensors.frame, TensorFrame::world);
    EXPECT_EQ(e.mri, fs::canonical(dir.path / "data/sub01/t1.nii.gz").string());
    EXPECT_FALSE(e.tensors.mask.empty());
    EXPECT_EQ(e.midsagittal_x_mm, 1.5);
    {
        const auto loaded = protocol::loaded_from_json(protocol::to_json([&] {
            protocol::Loaded l;
            l.midsagittal_x_mm = e.midsagittal_x_mm;
            return l;
        }()));
        ASSERT_TRUE(loaded);
        EXPECT_EQ(loaded->midsagittal_x_mm, 1.5);  // travels to clients in "loaded"
    }
    EXPECT_EQ((*c)[1].tensors.fit_method, FitMethod::ols);
    EXPECT_FALSE((*c)[1].tensors.bvec.empty());
}

TEST(Catalogue, RefusesPathsThatLeaveTheDataRoot) {
    TempDir dir("escape");
    fs::create_directories(dir.path / "root");
    write_tensors(dir / "outside.nii", {2, 2, 2}, grid_affine(2, {0, 0, 0}));
    write_tensors(dir / "root/inside.nii", {2, 2, 2}, grid_affine(2, {0, 0, 0}));
    fs::create_symlink(dir.path / "outside.nii", dir.path / "root" / "link.nii");
    fs::create_directories(dir.path / "root" / "sub");
    fs::create_directory_symlink(dir.path, dir.path / "root" / "sub" / "up");
    struct Case {
        std::string file;
        const char* expect;
    };
    for (const Case& k : {
             Case{(dir.path / "outside.nii").string(), "absolute path"},
             Case{"../outside.nii", "\"..\""},
             Case{"sub/../../outside.nii", "\"..\""},
             Case{"link.nii", "outside the data root"},
             Case{"sub/up/outside.nii", "outside the data root"},
             Case{"missing.nii", "no such file"},
             Case{"sub", "not a regular file"},
         }) {
        const std::string cat = write_file(
            dir / "root/catalog.json",
            nlohmann::json{{"datasets", {{{"id", "x"}, {"kind", "files"}, {"tensor", k.file}}}}}
                .dump());
        auto c = read_catalog(cat);
        ASSERT_FALSE(c) << k.file;
        EXPECT_NE(c->size(), 1u);
        EXPECT_NE(c.error().find(cat), std::string::npos) << c.error();
        EXPECT_NE(c.error().find("datasets[0]"), std::string::npos) << c.error();
        EXPECT_NE(c.error().find(k.expect), std::string::npos) << k.file << ": " << c.error();
    }
    // The same entry with a file inside the root is accepted.
    const std::string ok =
        write_file(dir / "root/catalog.json",
                   R"({"datasets":[{"id":"x","kind":"files","tensor":"inside.nii"}]})");
    EXPECT_TRUE(read_catalog(ok));
}

TEST(Catalogue, RejectsMalformedFileEntries) {
    TempDir dir("malformed");
    write_tensors(dir / "t.nii", {2, 2, 2}, grid_affine(2, {0, 0, 0}));
    struct Case {
        const char* entry;
        const char* expect;
    };
    for (const Case& k : {
             Case{R"({"id":"x","kind":"files"})", "exactly one of"},
             Case{R"({"id":"x","kind":"files","tensor":"t.nii","dwi":{}})", "exactly one of"},
             Case{R"({"id":"x","kind":"files","tensor":{"file":"t.nii","layout":"dipy"}})",
                  "tensor.layout"},
             Case{R"({"id":"x","kind":"files","tensor":{"file":"t.nii","frame":"lps"}})",
                  "tensor.frame"},
             Case{R"({"id":"x","kind":"files","tensor":{"file":"t.nii","order":1}})",
                  "unknown key \"tensor.order\""},
             Case{R"({"id":"x","kind":"files","tensor":"t.nii","colour":1})",
                  "unknown key \"colour\""},
             Case{R"({"id":"x","kind":"files","dwi":{"file":"t.nii"}})", "\"dwi\" must be"},
             Case{R"({"id":"x","kind":"files","tensor":"t.nii","midsagittal_x_mm":"0"})",
                  "midsagittal_x_mm"},
             Case{R"({"id":"x","kind":"phantom","tensor":"t.nii"})", "unknown key \"tensor\""},
         }) {
        const std::string cat =
            write_file(dir / "catalog.json", std::string(R"({"datasets":[)") + k.entry + "]}");
        auto c = read_catalog(cat);
        ASSERT_FALSE(c) << k.entry;
        EXPECT_NE(c.error().find(k.expect), std::string::npos) << k.entry << ": " << c.error();
    }
    const std::string no_root =
        write_file(dir / "catalog.json", R"({"data_root":"nowhere","datasets":[]})");
    auto c = read_catalog(no_root);
    ASSERT_FALSE(c);
    EXPECT_NE(c.error().find("not a folder"), std::string::npos) << c.error();
}

DatasetEntry tiny_phantom(const std::string& id) {
    DatasetEntry e;
    e.id = id;
    e.title = id;
    e.phantom.dims = {12, 14, 10};
    e.phantom.spacing_mm = 12.0;
    e.phantom.mri_factor = 1;
    return e;
}

DatasetEntry files_entry(const std::string& id, const std::string& tensor,
                         const std::string& mri = {}) {
    DatasetEntry e;
    e.id = id;
    e.title = id;
    e.kind = DatasetEntry::Kind::files;
    e.tensors.tensor = tensor;
    e.mri = mri;
    return e;
}

TEST(DatasetStore, ReleasesADatasetWhenItsLastSessionLetsGo) {
    DatasetStore store({tiny_phantom("a")});
    std::vector<std::string> released;
    std::mutex m;
    store.on_release([&](const std::string& id) {
        std::lock_guard lock(m);
        released.push_back(id);
    });
    auto a = store.get("a");
    ASSERT_TRUE(a);
    auto again = store.get("a");
    ASSERT_TRUE(again);
    EXPECT_EQ(a->get(), again->get());  // one copy, shared
    EXPECT_EQ(store.usage().resident, 1u);
    EXPECT_EQ(store.usage().in_use, 1u);
    EXPECT_GT(store.usage().cpu_bytes, 0u);
    a->reset();
    EXPECT_EQ(store.usage().resident, 1u);  // the other session still has it
    again->reset();
    EXPECT_EQ(store.usage().resident, 0u);
    EXPECT_EQ(store.usage().cpu_bytes, 0u);
    std::lock_guard lock(m);
    EXPECT_EQ(released, std::vector<std::string>{"a"});
}

TEST(DatasetStore, KeptDatasetsAreEvictedFirstAndInUseOnesNever) {
    const auto need = estimate_dataset_bytes(tiny_phantom("a"));
    ASSERT_TRUE(need);
    StoreOptions o;
    o.keep_unused_s = 3600;                  // kept until memory is needed
    o.cpu_budget_bytes = *need + *need / 2;  // room for one tiny phantom, not two
    DatasetStore store({tiny_phantom("a"), tiny_phantom("b")}, o);
    std::vector<std::string> released;
    std::mutex m;
    store.on_release([&](const std::string& id) {
        std::lock_guard lock(m);
        released.push_back(id);
    });
    {
        auto a = store.get("a");
        ASSERT_TRUE(a);
    }
    EXPECT_EQ(store.usage().resident, 1u);  // kept though unused
    EXPECT_EQ(store.usage().in_use, 0u);
    auto b = store.get("b");
    ASSERT_TRUE(b) << b.error().message;
    {
        std::lock_guard lock(m);
        EXPECT_EQ(released, std::vector<std::string>{"a"});  // evicted to make room
    }
    // "b" is in use: loading "a" again cannot evict it and fails, saying why.
    auto a2 = store.get("a");
    ASSERT_FALSE(a2);
    EXPECT_EQ(a2.error().code, protocol::ErrorCode::load_failed);
    EXPECT_NE(a2.error().message.find("budget"), std::string::npos) << a2.error().message;
    EXPECT_NE(a2.error().message.find("\"b\""), std::string::npos) << a2.error().message;
    EXPECT_TRUE(*b);  // and "b" is untouched
}

TEST(DatasetStore, ConcurrentLoadsShareOneBuildAndAllSeeProgress) {
    DatasetStore store({tiny_phantom("a")});
    std::mutex m;
    std::condition_variable cv;
    std::vector<DatasetLease> got;
    std::vector<std::string> stages[2];
    for (int k = 0; k < 2; ++k) {
        store.acquire(
            "a",
            [&, k](std::string_view stage, double f) {
                EXPECT_GE(f, 0.0);
                EXPECT_LE(f, 1.0);
                std::lock_guard lock(m);
                stages[k].emplace_back(stage);
            },
            [&](auto r) {
                ASSERT_TRUE(r);
                std::lock_guard lock(m);
                got.push_back(*r);
                cv.notify_all();
            });
    }
    std::unique_lock lock(m);
    ASSERT_TRUE(cv.wait_for(lock, std::chrono::seconds(60), [&] { return got.size() == 2; }));
    EXPECT_EQ(got[0].get(), got[1].get());
    // The first asked before the build started, so it saw it; the second joined it.
    EXPECT_FALSE(stages[0].empty());
    EXPECT_EQ(stages[0].front(), "generate");
}

TEST(DatasetStore, FileDatasetsShareVolumesAndWarnWhenMriMissesTheTensors) {
    TempDir dir("share");
    write_tensors(dir / "t.nii", {4, 4, 4}, grid_affine(2, {-3, -3, -3}));
    write_scalar(dir / "t1.nii", {8, 8, 8}, grid_affine(1, {-3.5, -3.5, -3.5}));
    write_scalar(dir / "far.nii", {8, 8, 8}, grid_affine(1, {500, 500, 500}));
    write_file(dir / "broken.nii", "not a nifti file at all");
    DatasetStore store({files_entry("one", dir / "t.nii", dir / "t1.nii"),
                        files_entry("two", dir / "t.nii", dir / "t1.nii"),
                        files_entry("far", dir / "t.nii", dir / "far.nii"),
                        files_entry("broken", dir / "broken.nii")});
    auto one = store.get("one");
    auto two = store.get("two");
    ASSERT_TRUE(one) << one.error().message;
    ASSERT_TRUE(two) << two.error().message;
    EXPECT_NE(one->get(), two->get());                // two datasets
    EXPECT_EQ((*one)->dti.get(), (*two)->dti.get());  // one copy of each file
    EXPECT_EQ((*one)->mri.get(), (*two)->mri.get());
    EXPECT_TRUE((*one)->report.warnings.empty());
    const auto info = (*one)->describe();
    ASSERT_TRUE(info.mri_dims);
    EXPECT_EQ(*info.mri_dims, (std::array<int, 3>{8, 8, 8}));
    // Counted once in the store's memory use.
    EXPECT_EQ(store.usage().cpu_bytes, (4u * 4 * 4 * 6 + 8u * 8 * 8) * sizeof(float));

    auto far = store.get("far");
    ASSERT_TRUE(far) << far.error().message;  // a warning, not a failure
    ASSERT_EQ((*far)->report.warnings.size(), 1u);
    EXPECT_NE((*far)->report.warnings[0].find("do not overlap"), std::string::npos);
    EXPECT_EQ((*far)->describe().warnings, (*far)->report.warnings);

    auto broken = store.get("broken");
    ASSERT_FALSE(broken);
    EXPECT_EQ(broken.error().code, protocol::ErrorCode::load_failed);
    EXPECT_NE(broken.error().message.find(dir / "broken.nii"), std::string::npos)
        << broken.error().message;
    EXPECT_TRUE(store.get("one"));  // everything else carries on
}

TEST(DatasetStore, DatasetsSharingAFileReportWhatItsLoadFound) {
    TempDir dir("report");
    RawVolume v;
    v.header.dims = {2, 2, 2};
    v.header.components = 6;
    v.header.voxel_to_world = grid_affine(2, {0, 0, 0});
    v.data.assign(8 * 6, 1e-3f);
    v.data[3] = std::numeric_limits<float>::quiet_NaN();  // voxel 3, first component
    NiftiWriteOptions o;
    o.description = "MRtrix version: 3.0.4";
    ASSERT_TRUE(write_nifti_volume(dir / "nan.nii", v, o));
    DatasetStore store({files_entry("one", dir / "nan.nii"), files_entry("two", dir / "nan.nii")});
    auto one = store.get("one");
    auto two = store.get("two");  // reuses the volume "one" loaded
    ASSERT_TRUE(one && two);
    EXPECT_EQ((*one)->dti.get(), (*two)->dti.get());
    EXPECT_EQ((*one)->describe().non_finite_voxels, 1u);
    EXPECT_EQ((*two)->describe().non_finite_voxels, 1u);
}

TEST(DatasetStore, NrrdDataFilesMustStayInsideTheCataloguesRoot) {
    TempDir dir("nrrdroot");
    fs::create_directories(dir.path / "root");
    std::ofstream(dir / "secret.raw", std::ios::binary) << std::string(8 * 7 * 4, '\0');
    write_file(dir / "root/t.nhdr",
               "NRRD0004\ntype: float\ndimension: 4\nsizes: 7 2 2 2\nendian: little\n"
               "encoding: raw\nkinds: 3D-masked-symmetric-matrix domain domain domain\n"
               "data file: ../secret.raw\n");
    const std::string cat = write_file(
        dir / "root/catalog.json", R"({"datasets":[{"id":"t","kind":"files","tensor":"t.nhdr"}]})");
    auto entries = read_catalog(cat);
    ASSERT_TRUE(entries) << entries.error();
    DatasetStore store(*entries);
    auto t = store.get("t");
    ASSERT_FALSE(t);
    EXPECT_NE(t.error().message.find("outside the data root"), std::string::npos)
        << t.error().message;
}

}  // namespace
}  // namespace tc

namespace tc {
namespace {

TEST(DatasetStore, FilesRemovedAfterStartFailOnlyTheirOwnLoads) {
    // The catalogue was read at start; then its files go (a volume unmounted, a folder
    // cleaned). A load of such a dataset fails naming the file; the store and every other
    // dataset carry on, and a dataset still loaded keeps its volumes in memory.
    TempDir dir("removed");
    write_tensors(dir / "kept.nii", {4, 4, 4}, grid_affine(2, {-3, -3, -3}));
    write_tensors(dir / "gone.nii", {4, 4, 4}, grid_affine(2, {-3, -3, -3}));
    write_scalar(dir / "gone_t1.nii", {8, 8, 8}, grid_affine(1, {-3.5, -3.5, -3.5}));
    write_tensors(dir / "stays.nii", {4, 4, 4}, grid_affine(2, {-3, -3, -3}));
    DatasetEntry small;
    small.id = "small";
    small.phantom.dims = {12, 12, 10};
    small.phantom.spacing_mm = 8.0;
    DatasetStore store({small, files_entry("kept", dir / "kept.nii"),
                        files_entry("gone", dir / "gone.nii"),
                        files_entry("gone_mri", dir / "stays.nii", dir / "gone_t1.nii")});
    auto kept = store.get("kept");
    ASSERT_TRUE(kept) << kept.error().message;
    fs::remove(dir / "kept.nii");
    fs::remove(dir / "gone.nii");
    fs::remove(dir / "gone_t1.nii");
    auto gone = store.get("gone");
    ASSERT_FALSE(gone);
    EXPECT_EQ(gone.error().code, protocol::ErrorCode::load_failed);
    EXPECT_NE(gone.error().message.find(dir / "gone.nii"), std::string::npos)
        << gone.error().message;
    auto gone_mri = store.get("gone_mri");
    ASSERT_FALSE(gone_mri);
    EXPECT_NE(gone_mri.error().message.find(dir / "gone_t1.nii"), std::string::npos)
        << gone_mri.error().message;
    // The loaded one is still whole, and is shared with a second session.
    auto again = store.get("kept");
    ASSERT_TRUE(again) << again.error().message;
    EXPECT_EQ(again->get(), kept->get());
    EXPECT_EQ((*again)->dti->grid.dims, glm::ivec3(4, 4, 4));
    EXPECT_TRUE(store.get("small"));
    // Once released, it needs its file again, and says so.
    kept->reset();
    again->reset();
    auto reload = store.get("kept");
    ASSERT_FALSE(reload);
    EXPECT_NE(reload.error().message.find(dir / "kept.nii"), std::string::npos)
        << reload.error().message;
}

}  // namespace
}  // namespace tc
