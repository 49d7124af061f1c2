#include "core/nifti_io.hpp"

#include <fmt/format.h>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <limits>
#include <memory>

#include <nifti2_io.h>

namespace tc {
namespace {

struct Free {
    void operator()(nifti_image* n) const { nifti_image_free(n); }
};
using Image = std::unique_ptr<nifti_image, Free>;

template <class T>
void convert(const void* src, std::size_t n, double slope, double inter, float* out) {
    const T* p = static_cast<const T*>(src);
    for (std::size_t i = 0; i < n; ++i)
        out[i] = static_cast<float>(static_cast<double>(p[i]) * slope + inter);
}

glm::dmat4 to_glm(const nifti_dmat44& m) {
    glm::dmat4 g(1.0);
    for (int r = 0; r < 4; ++r) {
        for (int c = 0; c < 4; ++c)
            g[c][r] = m.m[r][c];
    }
    return g;
}

nifti_dmat44 from_glm(const glm::dmat4& g) {
    nifti_dmat44 m;
    for (int r = 0; r < 4; ++r) {
        for (int c = 0; c < 4; ++c)
            m.m[r][c] = g[c][r];
    }
    return m;
}

const char* type_name(int datatype) {
    switch (datatype) {
        case DT_UINT8:
            return "uint8";
        case DT_INT8:
            return "int8";
        case DT_INT16:
            return "int16";
        case DT_UINT16:
            return "uint16";
        case DT_INT32:
            return "int32";
        case DT_UINT32:
            return "uint32";
        case DT_FLOAT32:
            return "float32";
        case DT_FLOAT64:
            return "float64";
        default:
            return nullptr;
    }
}

const char* xform_name(int code) {
    switch (code) {
        case NIFTI_XFORM_SCANNER_ANAT:
            return "scanner";
        case NIFTI_XFORM_ALIGNED_ANAT:
            return "aligned";
        case NIFTI_XFORM_TALAIRACH:
            return "Talairach";
        case NIFTI_XFORM_MNI_152:
            return "MNI-152";
        default:
            return "other";
    }
}

bool finite_affine(const glm::dmat4& m) {
    for (int c = 0; c < 4; ++c) {
        for (int r = 0; r < 4; ++r) {
            if (!std::isfinite(m[c][r]))
                return false;
        }
    }
    return true;
}

std::string trimmed(const char* s, std::size_t n) {
    std::string out(s, strnlen(s, n));
    while (!out.empty() && (out.back() == ' ' || out.back() == '\n'))
        out.pop_back();
    return out;
}

struct Header {
    VolumeHeader header;
    Image nim;
};

std::expected<Header, std::string> open_header(const std::string& path, const ReadLimits& limits) {
    std::error_code ec;
    if (!std::filesystem::is_regular_file(path, ec)) {
        return std::unexpected(fmt::format("{}: no such file", path));
    }
    nifti_set_debug_level(0);
    // nifticlib 3.0.1's nifti_image_read does not check a NIfTI-2 header's 64-bit dim[0] before
    // using it as the bound of a loop over the 8-entry dim array (nifti_convert_n2hdr2nim:
    // "for (ii = 2; ii <= nhdr.dim[0]; ii++)"), writing past it on the stack; its own
    // nifti_hdr2_looks_good does check, so a NIfTI-2 header goes through that first.
    int nver = 0;
    {
        void* raw = nifti_read_header(path.c_str(), &nver, 0);
        const bool bad = raw != nullptr && nver == 2 &&
                         nifti_hdr2_looks_good(static_cast<const nifti_2_header*>(raw)) == 0;
        std::free(raw);
        if (bad) {
            return std::unexpected(fmt::format(
                "{}: not a valid NIfTI-2 header (dimensions outside 1-7 or invalid sizes)", path));
        }
    }
    Image nim(nifti_image_read(path.c_str(), 0));
    if (!nim) {
        return std::unexpected(fmt::format(
            "{}: not a readable NIfTI-1/2 header (wrong magic, a corrupt or truncated file, or "
            "invalid dimensions)",
            path));
    }
    VolumeHeader h;
    h.path = path;
    if (nim->nifti_type == NIFTI_FTYPE_ASCII) {
        return std::unexpected(fmt::format("{}: ASCII NIfTI is not supported", path));
    }
    // nifti_type reads back as NIfTI-1 for NIfTI-2 files; the header version does not.
    h.format = nver == 2                                ? "NIfTI-2"
               : nim->nifti_type == NIFTI_FTYPE_ANALYZE ? "ANALYZE-7.5"
                                                        : "NIfTI-1";
    const std::int64_t ndim = nim->dim[0];
    if (ndim < 1 || ndim > 7) {
        return std::unexpected(fmt::format("{}: {} dimensions (dim[0]) is not 1-7", path, ndim));
    }
    for (int a = 1; a <= ndim; ++a) {
        if (nim->dim[a] < 1) {
            return std::unexpected(fmt::format("{}: dimension {} has size {} (must be at least 1)",
                                               path, a, nim->dim[a]));
        }
    }
    auto dim = [&](int a) { return a <= ndim ? static_cast<std::int64_t>(nim->dim[a]) : 1; };
    h.dims = {dim(1), dim(2), dim(3)};
    h.spatial_ndim = static_cast<int>(std::min<std::int64_t>(ndim, 3));
    if (dim(6) > 1 || dim(7) > 1) {
        return std::unexpected(fmt::format(
            "{}: 6-D and 7-D images are not supported (dims {} and {})", path, dim(6), dim(7)));
    }
    for (int a = 0; a < 3; ++a) {
        if (h.dims[a] > limits.max_axis) {
            return std::unexpected(
                fmt::format("{}: axis {} has {} voxels, more than the limit of {}", path, a,
                            h.dims[a], limits.max_axis));
        }
    }
    // Overflow-safe: every factor is at most max_axis (spatial) or checked against the cap.
    const std::uint64_t cap = limits.max_values;
    std::uint64_t values = 1;
    for (std::int64_t f : {h.dims[0], h.dims[1], h.dims[2], dim(4), dim(5)}) {
        const auto u = static_cast<std::uint64_t>(f);
        if (u > cap || values > cap / u) {
            return std::unexpected(fmt::format(
                "{}: {}x{}x{}x{}x{} values is more than the limit of {} (refused before reading)",
                path, h.dims[0], h.dims[1], h.dims[2], dim(4), dim(5), cap));
        }
        values *= u;
    }
    // After the cap check: NIfTI-2 dims are 64-bit, so dim(4) * dim(5) may overflow before it.
    h.components = dim(4) * dim(5);
    const char* tn = type_name(nim->datatype);
    if (!tn) {
        return std::unexpected(fmt::format(
            "{}: data type {} ({}) is not supported (uint8, int8, int16, uint16, int32, uint32, "
            "float32, float64)",
            path, nim->datatype, nifti_datatype_string(nim->datatype)));
    }
    h.datatype = tn;
    h.data_bytes = values * static_cast<std::uint64_t>(nim->nbyper);
    h.voxel_mm = {nim->dx, nim->dy, nim->dz};
    if (nim->sform_code > 0) {
        h.voxel_to_world = to_glm(nim->sto_xyz);
        h.transform_source = fmt::format("sform ({})", xform_name(nim->sform_code));
    } else if (nim->qform_code > 0) {
        h.voxel_to_world = to_glm(nim->qto_xyz);
        h.transform_source = fmt::format("qform ({})", xform_name(nim->qform_code));
    } else {
        h.voxel_to_world = glm::dmat4(1.0);
        for (int a = 0; a < 3; ++a) {
            const double d = std::abs(h.voxel_mm[a]);
            h.voxel_to_world[a][a] = d > 0 && std::isfinite(d) ? d : 1.0;
        }
        h.transform_source = "voxel sizes only (no sform or qform)";
    }
    if (!finite_affine(h.voxel_to_world) ||
        !(std::abs(glm::determinant(glm::dmat3(h.voxel_to_world))) > 1e-12)) {
        return std::unexpected(fmt::format(
            "{}: the {} is not finite or is singular (zero voxel size)", path, h.transform_source));
    }
    h.voxel_mm = {glm::length(glm::dvec3(h.voxel_to_world[0])),
                  glm::length(glm::dvec3(h.voxel_to_world[1])),
                  glm::length(glm::dvec3(h.voxel_to_world[2]))};
    h.intent_code = nim->intent_code;
    if (h.intent_code != 0 && std::string_view(nifti_intent_string(h.intent_code)) == "Unknown") {
        return std::unexpected(
            fmt::format("{}: intent code {} is not a NIfTI intent", path, h.intent_code));
    }
    h.intent_name = trimmed(nim->intent_name, sizeof nim->intent_name);
    h.description = trimmed(nim->descrip, sizeof nim->descrip);
    // The standard: scl_slope 0 (or not finite) means no scaling.
    if (nim->scl_slope != 0.0 && std::isfinite(nim->scl_slope)) {
        h.scl_slope = nim->scl_slope;
        h.scl_inter = std::isfinite(nim->scl_inter) ? nim->scl_inter : 0.0;
    }
    // A .hdr/.img pair: the data file nifticlib found must lie inside the root too.
    if (!limits.root.empty() && nim->iname) {
        std::error_code rec;
        const auto root = std::filesystem::canonical(limits.root, rec);
        const auto data = std::filesystem::canonical(nim->iname, rec);
        const auto rel = data.lexically_relative(root);
        if (rec || rel.empty() || *rel.begin() == "..") {
            return std::unexpected(fmt::format("{}: its data file {} is outside the data root {}",
                                               path, nim->iname, limits.root));
        }
    }
    // Uncompressed data: the file must hold exactly what the header promises.
    if (nim->iname && !nifti_is_gzfile(nim->iname)) {
        const std::int64_t size = nifti_get_filesize(nim->iname);
        const auto need = static_cast<std::uint64_t>(nim->iname_offset) + h.data_bytes;
        if (size < 0) {
            return std::unexpected(
                fmt::format("{}: cannot read the data file {}", path, nim->iname));
        }
        if (static_cast<std::uint64_t>(size) != need) {
            return std::unexpected(fmt::format(
                "{}: the header's dimensions ({}x{}x{}x{} {}) need {} bytes of data after offset "
                "{}, but the file holds {}",
                path, h.dims[0], h.dims[1], h.dims[2], h.components, h.datatype, h.data_bytes,
                nim->iname_offset,
                static_cast<std::int64_t>(size) - static_cast<std::int64_t>(nim->iname_offset)));
        }
    }
    return Header{std::move(h), std::move(nim)};
}

}  // namespace

std::expected<VolumeHeader, std::string> read_nifti_header(const std::string& path,
                                                           const ReadLimits& limits) {
    auto h = open_header(path, limits);
    if (!h)
        return std::unexpected(h.error());
    return std::move(h->header);
}

std::expected<RawVolume, std::string> read_nifti_volume(const std::string& path,
                                                        const ReadLimits& limits) {
    auto h = open_header(path, limits);
    if (!h)
        return std::unexpected(h.error());
    nifti_image* nim = h->nim.get();
    // The raw bytes through nifticlib's znz layer rather than nifti_image_load, which silently
    // replaces NaN and Inf floats by 0: non-finite voxels must be counted and made empty space
    // by the loader, and a tensor with one bad component must not load as a different tensor.
    // Compressed data is read in chunks, so memory grows only as data actually arrives: a tiny
    // .nii.gz whose header claims gigabytes fails at its end, not with a huge allocation first.
    const auto bytes = static_cast<std::size_t>(h->header.data_bytes);
    std::vector<unsigned char> buffer;
    {
        znzFile fp = znzopen(nim->iname, "rb", nifti_is_gzfile(nim->iname));
        if (znz_isnull(fp))
            return std::unexpected(
                fmt::format("{}: cannot open the data file {}", path, nim->iname));
        const bool seek_ok = znzseek(fp, static_cast<long>(nim->iname_offset), SEEK_SET) >= 0;
        std::size_t got = 0;
        constexpr std::size_t kChunk = std::size_t{16} << 20;
        while (seek_ok && got < bytes) {
            const std::size_t want = std::min(kChunk, bytes - got);
            buffer.resize(got + want);
            const std::size_t n = znzread(buffer.data() + got, 1, want, fp);
            got += n;
            if (n < want)
                break;
        }
        znzclose(fp);
        if (got != bytes) {
            return std::unexpected(fmt::format(
                "{}: the image data could not be read: the file is truncated or its compressed "
                "data is corrupt (read {} of {} bytes)",
                path, got, bytes));
        }
    }
    void* const raw = buffer.data();
    if (nim->swapsize > 1 && nim->byteorder != nifti_short_order()) {
        nifti_swap_Nbytes(
            static_cast<std::int64_t>(bytes / static_cast<std::size_t>(nim->swapsize)),
            nim->swapsize, buffer.data());
    }

    RawVolume v;
    v.header = std::move(h->header);
    const auto n = static_cast<std::size_t>(v.header.voxels() *
                                            static_cast<std::uint64_t>(v.header.components));
    const double slope = v.header.scl_slope, inter = v.header.scl_inter;
    v.data.resize(n);
    float* out = v.data.data();
    switch (nim->datatype) {
        case DT_UINT8:
            convert<std::uint8_t>(raw, n, slope, inter, out);
            break;
        case DT_INT8:
            convert<std::int8_t>(raw, n, slope, inter, out);
            break;
        case DT_INT16:
            convert<std::int16_t>(raw, n, slope, inter, out);
            break;
        case DT_UINT16:
            convert<std::uint16_t>(raw, n, slope, inter, out);
            break;
        case DT_INT32:
            convert<std::int32_t>(raw, n, slope, inter, out);
            break;
        case DT_UINT32:
            convert<std::uint32_t>(raw, n, slope, inter, out);
            break;
        case DT_FLOAT32:
            convert<float>(raw, n, slope, inter, out);
            break;
        case DT_FLOAT64:
            convert<double>(raw, n, slope, inter, out);
            break;
        default:
            break;  // refused by open_header
    }
    return v;
}

std::expected<NiftiVolume, std::string> read_nifti(const std::string& path,
                                                   const ReadLimits& limits) {
    auto raw = read_nifti_volume(path, limits);
    if (!raw)
        return std::unexpected(raw.error());
    NiftiVolume v;
    const auto& h = raw->header;
    v.dims = {h.dims[0], h.dims[1], h.dims[2], h.components};
    v.voxel_mm = h.voxel_mm;
    v.voxel_to_world = h.voxel_to_world;
    v.data = std::move(raw->data);
    return v;
}

std::expected<void, std::string> write_nifti_volume(const std::string& path,
                                                    const RawVolume& volume,
                                                    const NiftiWriteOptions& o) {
    const VolumeHeader& h = volume.header;
    const std::int64_t nc = h.components;
    const bool five = o.components_on_5th_axis;
    const std::int64_t dims[8] = {nc > 1 ? (five ? 5 : 4) : 3,
                                  h.dims[0],
                                  h.dims[1],
                                  h.dims[2],
                                  five ? 1 : nc,
                                  five ? nc : 1,
                                  1,
                                  1};
    if (volume.data.size() != static_cast<std::size_t>(h.voxels()) * static_cast<std::size_t>(nc)) {
        return std::unexpected(fmt::format("{}: data size does not match the dimensions", path));
    }
    if (!type_name(o.datatype))
        return std::unexpected(fmt::format("{}: cannot write data type {}", path, o.datatype));
    Image nim(nifti_make_new_nim(dims, o.datatype, 1));
    if (!nim)
        return std::unexpected(fmt::format("{}: cannot create a NIfTI header", path));
    const nifti_dmat44 m = from_glm(h.voxel_to_world);
    nim->sform_code = o.sform_code;
    nim->sto_xyz = m;
    nim->sto_ijk = nifti_dmat44_inverse(m);
    nim->qform_code = o.qform_code;
    double dx = 1, dy = 1, dz = 1;
    nifti_dmat44_to_quatern(o.qform_to_world ? from_glm(*o.qform_to_world) : m, &nim->quatern_b,
                            &nim->quatern_c, &nim->quatern_d, &nim->qoffset_x, &nim->qoffset_y,
                            &nim->qoffset_z, &dx, &dy, &dz, &nim->qfac);
    nim->qto_xyz =
        nifti_quatern_to_dmat44(nim->quatern_b, nim->quatern_c, nim->quatern_d, nim->qoffset_x,
                                nim->qoffset_y, nim->qoffset_z, dx, dy, dz, nim->qfac);
    nim->qto_ijk = nifti_dmat44_inverse(nim->qto_xyz);
    nim->dx = nim->pixdim[1] = dx;
    nim->dy = nim->pixdim[2] = dy;
    nim->dz = nim->pixdim[3] = dz;
    nim->xyz_units = NIFTI_UNITS_MM;
    nim->intent_code = o.intent_code;
    nim->scl_slope = o.scl_slope;
    nim->scl_inter = o.scl_inter;
    std::snprintf(nim->descrip, sizeof nim->descrip, "%s", o.description.c_str());
    const double slope = o.scl_slope != 0.0 ? o.scl_slope : 1.0;
    const double inter = o.scl_slope != 0.0 ? o.scl_inter : 0.0;
    const std::size_t n = volume.data.size();
    auto store = [&]<class T>(T* out) {
        for (std::size_t i = 0; i < n; ++i) {
            const double s = (static_cast<double>(volume.data[i]) - inter) / slope;
            if constexpr (std::is_floating_point_v<T>) {
                out[i] = static_cast<T>(s);
            } else {
                out[i] = static_cast<T>(std::clamp(std::round(s),
                                                   double(std::numeric_limits<T>::lowest()),
                                                   double(std::numeric_limits<T>::max())));
            }
        }
    };
    switch (o.datatype) {
        case DT_UINT8:
            store(static_cast<std::uint8_t*>(nim->data));
            break;
        case DT_INT8:
            store(static_cast<std::int8_t*>(nim->data));
            break;
        case DT_INT16:
            store(static_cast<std::int16_t*>(nim->data));
            break;
        case DT_UINT16:
            store(static_cast<std::uint16_t*>(nim->data));
            break;
        case DT_INT32:
            store(static_cast<std::int32_t*>(nim->data));
            break;
        case DT_UINT32:
            store(static_cast<std::uint32_t*>(nim->data));
            break;
        case DT_FLOAT32:
            store(static_cast<float*>(nim->data));
            break;
        case DT_FLOAT64:
            store(static_cast<double*>(nim->data));
            break;
        default:
            break;
    }
    if (nifti_set_filenames(nim.get(), path.c_str(), 0, 1) != 0) {
        return std::unexpected(fmt::format("{}: not a valid NIfTI file name", path));
    }
    std::error_code ec;
    std::filesystem::remove(path, ec);
    if (o.nifti2) {
        // nifticlib 3.0.1's nifti_image_write does not write a NIfTI-2 single file (its file
        // name handling resets the type to NIfTI-1); the library still encodes the header.
        nim->nifti_type = NIFTI_FTYPE_NIFTI2_1;
        nifti_2_header hdr{};
        if (nifti_convert_nim2n2hdr(nim.get(), &hdr) != 0)
            return std::unexpected(fmt::format("{}: cannot encode a NIfTI-2 header", path));
        hdr.vox_offset = 544;  // the 540-byte header and the 4-byte extender
        std::memcpy(hdr.magic, "n+2\0\r\n\032\n", 8);
        znzFile fp = znzopen(path.c_str(), "wb", nifti_is_gzfile(path.c_str()));
        if (znz_isnull(fp))
            return std::unexpected(fmt::format("{}: cannot create the file", path));
        const char extender[4] = {0, 0, 0, 0};
        const std::size_t data_bytes = static_cast<std::size_t>(nim->nvox) * nim->nbyper;
        const bool ok = znzwrite(&hdr, 1, sizeof hdr, fp) == sizeof hdr &&
                        znzwrite(extender, 1, 4, fp) == 4 &&
                        znzwrite(nim->data, 1, data_bytes, fp) == data_bytes;
        znzclose(fp);
        if (!ok)
            return std::unexpected(fmt::format("{}: writing failed", path));
        return {};
    }
    nifti_image_write(nim.get());
    if (!std::filesystem::exists(path)) {
        return std::unexpected(fmt::format("{}: writing failed", path));
    }
    return {};
}

std::expected<void, std::string> write_nifti(const std::string& path, const NiftiVolume& volume,
                                             const std::string& like) {
    RawVolume raw;
    raw.header.dims = {volume.dims[0], volume.dims[1], volume.dims[2]};
    raw.header.components = volume.dims[3];
    raw.header.voxel_to_world = volume.voxel_to_world;
    if (!like.empty()) {
        auto ref = read_nifti_header(like, {});
        if (!ref)
            return std::unexpected(fmt::format("{}: cannot read the reference header", like));
        raw.header.voxel_to_world = ref->voxel_to_world;
    }
    raw.data = volume.data;  // a copy: the writer's buffer is nifticlib's
    return write_nifti_volume(path, raw);
}

}  // namespace tc
