#include "volume/nifti_io.hpp"

#include <fmt/format.h>
#include <algorithm>
#include <cctype>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <limits>
#include <memory>
#include <optional>
#include <utility>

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
        case NIFTI_XFORM_TEMPLATE_OTHER:
            return "template";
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

struct FreeC {
    void operator()(void* p) const { std::free(p); }
};

/// Bytes as they can be printed in a message: printable ASCII as is, the rest as \xNN.
std::string escaped(const unsigned char* p, std::size_t n) {
    std::string out;
    for (std::size_t i = 0; i < n; ++i) {
        if (p[i] >= 0x20 && p[i] < 0x7f && p[i] != '"' && p[i] != '\\')
            out += static_cast<char>(p[i]);
        else
            out += fmt::format("\\x{:02x}", p[i]);
    }
    return out;
}
std::string escaped(const char* p, std::size_t n) {
    return escaped(reinterpret_cast<const unsigned char*>(p), n);
}

/// The magic NIfTI-`version` needs in a single file (n+1, n+2) or a .hdr/.img pair (ni1, ni2).
std::string expected_magic(int version, bool single) {
    const char m1[4] = {'n', single ? '+' : 'i', '1', '\0'};
    const char m2[8] = {'n', single ? '+' : 'i', '2', '\0', '\r', '\n', '\032', '\n'};
    return version == 2 ? escaped(m2, 8) : escaped(m1, 4);
}

/// A single-file name (.nii, .nii.gz), as nifticlib sees the extension; else a .hdr/.img pair.
bool single_file_name(const std::string& path) {
    const char* ext = nifti_find_file_extension(path.c_str());
    std::string e = ext ? ext : "";
    std::transform(e.begin(), e.end(), e.begin(),
                   [](unsigned char c) { return static_cast<char>(std::tolower(c)); });
    return e == ".nii" || e == ".nii.gz";
}

/// The header fields nifticlib's nifti_image_read replaces or drops without a word (pixdim 0
/// or not finite becomes 1, a negative dim 1, a qfac other than -1 becomes 1, a negative
/// transform code 0), as the file holds them (byte-swapped to this machine's order).
struct RawFields {
    std::int64_t dim[8]{};
    double pixdim[8]{};
    int qform_code = 0, sform_code = 0;
};

template <class H>
RawFields raw_fields(const H& hdr) {
    RawFields f;
    for (int i = 0; i < 8; ++i) {
        f.dim[i] = static_cast<std::int64_t>(hdr.dim[i]);
        f.pixdim[i] = static_cast<double>(hdr.pixdim[i]);
    }
    f.qform_code = hdr.qform_code;
    f.sform_code = hdr.sform_code;
    return f;
}

/// Reads the magic and decides what the file is before nifticlib interprets it: a single file
/// (.nii, .nii.gz) must carry a NIfTI magic, since nifticlib reads a 348-byte header without
/// one as ANALYZE 7.5 (no orientation, sform and qform dropped); only a .hdr/.img pair may be
/// ANALYZE. Returns the NIfTI version (0: ANALYZE 7.5, 1, 2) and the raw fields.
std::expected<std::pair<int, RawFields>, std::string> check_magic(const std::string& path,
                                                                  bool single) {
    {
        // An ASCII header (nifticlib's own extension) would come back below as a converted
        // NIfTI-2 one, with a magic of its making: say what it is instead.
        std::unique_ptr<char, FreeC> hname(nifti_findhdrname(path.c_str()));
        char start[12] = {};
        if (hname) {
            znzFile fp = znzopen(hname.get(), "rb", nifti_is_gzfile(hname.get()));
            if (!znz_isnull(fp)) {
                const std::size_t got = znzread(start, 1, sizeof start, fp);
                znzclose(fp);
                if (got == sizeof start && std::memcmp(start, "<nifti_image", 12) == 0)
                    return std::unexpected(fmt::format("{}: ASCII NIfTI is not supported", path));
            }
        }
    }
    int nver = -1;
    std::unique_ptr<void, FreeC> raw(nifti_read_header(path.c_str(), &nver, 0));
    if (!raw) {
        return std::unexpected(fmt::format(
            "{}: not a readable NIfTI-1/2 header (the file is shorter than a header, cannot be "
            "opened, or is a .img without its .hdr)",
            path));
    }
    const auto* bytes = static_cast<const unsigned char*>(raw.get());
    std::int32_t size = 0, swapped = 0;
    std::memcpy(&size, bytes, 4);
    swapped = size;
    nifti_swap_4bytes(1, &swapped);
    const bool n1 = size == 348 || swapped == 348;
    const bool n2 = size == 540 || swapped == 540;
    if (!n1 && !n2) {
        return std::unexpected(fmt::format(
            "{}: not a NIfTI-1/2 header: sizeof_hdr is {} (348 for NIfTI-1 and ANALYZE 7.5, 540 "
            "for NIfTI-2), magic \"{}\"",
            path, size, escaped(bytes + 344, 4)));
    }
    const std::string magic = n2 ? escaped(bytes + 4, 8) : escaped(bytes + 344, 4);
    const char* kind = single ? "a single-file NIfTI (.nii)" : "a .hdr/.img pair";
    if (nver < 0) {
        return std::unexpected(fmt::format(
            "{}: not a NIfTI-{} header: magic \"{}\" (sizeof_hdr {}); {} needs \"{}\"", path,
            n2 ? 2 : 1, magic, n2 ? 540 : 348, kind, expected_magic(n2 ? 2 : 1, single)));
    }
    if (nver == 0 && single) {
        return std::unexpected(fmt::format(
            "{}: not a NIfTI file: magic \"{}\" where a .nii needs \"{}\" (NIfTI-1) or \"{}\" "
            "(NIfTI-2); refused rather than read as ANALYZE 7.5 without its orientation (an "
            "ANALYZE image is a .hdr/.img pair)",
            path, magic, expected_magic(1, true), expected_magic(2, true)));
    }
    if (nver > 0 && single && bytes[n2 ? 5 : 345] != '+') {
        return std::unexpected(
            fmt::format("{}: magic \"{}\" is a .hdr/.img pair's, but this is {} (it needs \"{}\")",
                        path, magic, kind, expected_magic(nver, true)));
    }
    int swap = 0;
    if (nver == 2) {
        // The 64-bit dims are checked before anything loops over them (see open_header).
        if (nifti_hdr2_looks_good(static_cast<const nifti_2_header*>(raw.get())) == 0) {
            return std::unexpected(fmt::format(
                "{}: not a valid NIfTI-2 header (dimensions outside 1-7 or invalid sizes)", path));
        }
        std::unique_ptr<nifti_2_header, FreeC> h(nifti_read_n2_hdr(path.c_str(), &swap, 0));
        if (!h)
            return std::unexpected(fmt::format("{}: not a readable NIfTI-2 header", path));
        return std::pair{nver, raw_fields(*h)};
    }
    std::unique_ptr<nifti_1_header, FreeC> h(nifti_read_n1_hdr(path.c_str(), &swap, 0));
    if (!h)
        return std::unexpected(fmt::format("{}: not a readable NIfTI-1 header", path));
    return std::pair{nver, raw_fields(*h)};
}

/// What the file says about its placement, checked: transform codes in range, a qfac of +-1,
/// voxel sizes finite and positive. What only matters to a transform that is not used is a
/// warning; what changes the geometry used is a refusal.
std::optional<std::string> check_geometry(const std::string& path, int nver, const RawFields& f,
                                          int ndim, std::vector<std::string>& warnings) {
    const bool analyze = nver == 0;
    if (!analyze) {
        for (const auto& [name, code] :
             {std::pair{"sform_code", f.sform_code}, std::pair{"qform_code", f.qform_code}}) {
            if (code < NIFTI_XFORM_UNKNOWN || code > NIFTI_XFORM_TEMPLATE_OTHER) {
                return fmt::format(
                    "{}: {} {} is not a NIfTI transform code (0 unknown, 1 scanner, 2 aligned, "
                    "3 Talairach, 4 MNI-152, 5 template)",
                    path, name, code);
            }
        }
    }
    const bool sform = !analyze && f.sform_code > 0;
    const bool qform = !analyze && !sform && f.qform_code > 0;
    if (!analyze && f.qform_code > 0) {
        const double qfac = f.pixdim[0];
        if (qfac != 1.0 && qfac != -1.0) {
            if (sform) {
                warnings.push_back(fmt::format(
                    "{}: pixdim[0] (qfac, the qform's handedness) is {}, not 1 or -1: the qform "
                    "is invalid (not used: the sform places the volume)",
                    path, qfac));
            } else if (qfac == 0.0) {
                warnings.push_back(fmt::format(
                    "{}: pixdim[0] (qfac, the qform's handedness) is 0, which the standard says "
                    "should not occur; taken as 1 (a right-handed qform)",
                    path));
            } else {
                return fmt::format(
                    "{}: pixdim[0] (qfac, the qform's handedness) is {}, not 1 or -1: the "
                    "qform's orientation is undefined",
                    path, qfac);
            }
        }
    }
    for (int a = 1; a <= std::min(ndim, 3); ++a) {
        const double d = f.pixdim[a];
        if (std::isfinite(d) && d > 0.0)
            continue;
        if (sform) {
            warnings.push_back(fmt::format(
                "{}: pixdim[{}] (the voxel size along axis {}) is {} (not used: the sform places "
                "the volume)",
                path, a, a - 1, d));
        } else {
            return fmt::format(
                "{}: pixdim[{}] (the voxel size along axis {}) is {}: voxel sizes must be finite "
                "and positive{}",
                path, a, a - 1, d,
                qform ? " (the qform scales by them)" : " (they alone place this volume)");
        }
    }
    if (analyze) {
        warnings.push_back(fmt::format(
            "{}: ANALYZE 7.5 (no NIfTI magic): it has no orientation; placed by its voxel sizes "
            "alone, the voxel axes taken as RAS (left and right may be swapped)",
            path));
    } else if (!sform && !qform) {
        warnings.push_back(fmt::format(
            "{}: qform_code and sform_code are both 0: the file has no orientation; placed by "
            "its voxel sizes alone, the voxel axes taken as RAS (left and right may be swapped)",
            path));
    }
    return std::nullopt;
}

std::expected<Header, std::string> open_header(const std::string& path, const ReadLimits& limits) {
    std::error_code ec;
    if (!std::filesystem::is_regular_file(path, ec)) {
        return std::unexpected(fmt::format("{}: no such file", path));
    }
    nifti_set_debug_level(0);
    // nifticlib 3.0.1's nifti_image_read does not check a NIfTI-2 header's 64-bit dim[0] before
    // using it as the bound of a loop over the 8-entry dim array (nifti_convert_n2hdr2nim:
    // "for (ii = 2; ii <= nhdr.dim[0]; ii++)"), writing past it on the stack; its own
    // nifti_hdr2_looks_good does check, so check_magic puts a NIfTI-2 header through that first.
    const bool single = single_file_name(path);
    auto magic = check_magic(path, single);
    if (!magic)
        return std::unexpected(magic.error());
    const int nver = magic->first;
    const RawFields& raw = magic->second;
    Image nim(nifti_image_read(path.c_str(), 0));
    if (!nim) {
        return std::unexpected(fmt::format(
            "{}: not a readable NIfTI-1/2 header (a corrupt or truncated file, or invalid "
            "dimensions)",
            path));
    }
    VolumeHeader h;
    h.path = path;
    if (nim->nifti_type == NIFTI_FTYPE_ASCII) {
        return std::unexpected(fmt::format("{}: ASCII NIfTI is not supported", path));
    }
    // nifti_type reads back as NIfTI-1 for NIfTI-2 files; the header version does not.
    h.format = nver == 2 ? "NIfTI-2" : nver == 0 ? "ANALYZE 7.5" : "NIfTI-1";
    const std::int64_t ndim = nim->dim[0];
    if (ndim < 1 || ndim > 7) {
        return std::unexpected(fmt::format("{}: {} dimensions (dim[0]) is not 1-7", path, ndim));
    }
    // The sizes as the file holds them: nifticlib makes those below 1 (past dim[1]) 1.
    for (int a = 1; a <= ndim; ++a) {
        const std::int64_t size = std::min<std::int64_t>(raw.dim[a], nim->dim[a]);
        if (size < 1) {
            return std::unexpected(fmt::format(
                "{}: dimension {} (dim[{}]) has size {} (must be at least 1)", path, a, a, size));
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
    if (auto bad = check_geometry(path, nver, raw, static_cast<int>(ndim), h.warnings))
        return std::unexpected(*bad);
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
        h.transform_source = nver == 0 ? "voxel sizes only (ANALYZE 7.5: no orientation)"
                                       : "voxel sizes only (no sform or qform)";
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
    if (o.analyze) {
        if (single_file_name(path))
            return std::unexpected(fmt::format("{}: ANALYZE 7.5 needs a .hdr/.img name", path));
        nim->nifti_type = NIFTI_FTYPE_ANALYZE;  // kept by nifti_set_filenames for a pair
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
