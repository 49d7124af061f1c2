#include "core/nifti_io.hpp"

#include <cmath>
#include <cstring>
#include <filesystem>
#include <memory>

#include <fmt/format.h>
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
        out[i] = static_cast<float>(p[i] * slope + inter);
}

glm::dmat4 to_glm(const nifti_dmat44& m) {
    glm::dmat4 g(1.0);
    for (int r = 0; r < 4; ++r) {
        for (int c = 0; c < 4; ++c)
            g[c][r] = m.m[r][c];
    }
    return g;
}

}  // namespace

std::expected<NiftiVolume, std::string> read_nifti(const std::string& path) {
    if (!std::filesystem::exists(path)) {
        return std::unexpected(fmt::format("{}: no such file", path));
    }
    nifti_set_debug_level(0);
    Image nim(nifti_image_read(path.c_str(), 1));
    if (!nim)
        return std::unexpected(fmt::format("{}: not a readable NIfTI-1/2 file", path));
    if (!nim->data)
        return std::unexpected(fmt::format("{}: the image data could not be read", path));
    if (nim->ndim > 4 && nim->nu * nim->nv * nim->nw > 1) {
        return std::unexpected(
            fmt::format("{}: {}-D images are not supported here", path, nim->ndim));
    }
    NiftiVolume v;
    v.dims = {nim->nx, nim->ny, std::max<std::int64_t>(1, nim->nz),
              std::max<std::int64_t>(1, nim->nt)};
    v.voxel_mm = {nim->dx, nim->dy, nim->dz};
    v.sform_code = nim->sform_code;
    v.qform_code = nim->qform_code;
    if (nim->sform_code > 0) {
        v.voxel_to_world = to_glm(nim->sto_xyz);
    } else if (nim->qform_code > 0) {
        v.voxel_to_world = to_glm(nim->qto_xyz);
    } else {
        v.voxel_to_world = glm::dmat4(1.0);
        for (int a = 0; a < 3; ++a)
            v.voxel_to_world[a][a] = v.voxel_mm[a] > 0 ? v.voxel_mm[a] : 1.0;
    }
    const auto n = static_cast<std::size_t>(nim->nvox);
    const double slope =
        (nim->scl_slope != 0.0 && std::isfinite(nim->scl_slope)) ? nim->scl_slope : 1.0;
    const double inter = std::isfinite(nim->scl_inter) ? nim->scl_inter : 0.0;
    v.data.resize(n);
    switch (nim->datatype) {
        case DT_UINT8:
            convert<std::uint8_t>(nim->data, n, slope, inter, v.data.data());
            break;
        case DT_INT8:
            convert<std::int8_t>(nim->data, n, slope, inter, v.data.data());
            break;
        case DT_INT16:
            convert<std::int16_t>(nim->data, n, slope, inter, v.data.data());
            break;
        case DT_UINT16:
            convert<std::uint16_t>(nim->data, n, slope, inter, v.data.data());
            break;
        case DT_INT32:
            convert<std::int32_t>(nim->data, n, slope, inter, v.data.data());
            break;
        case DT_UINT32:
            convert<std::uint32_t>(nim->data, n, slope, inter, v.data.data());
            break;
        case DT_FLOAT32:
            convert<float>(nim->data, n, slope, inter, v.data.data());
            break;
        case DT_FLOAT64:
            convert<double>(nim->data, n, slope, inter, v.data.data());
            break;
        default:
            return std::unexpected(fmt::format("{}: data type {} ({}) is not supported", path,
                                               nim->datatype,
                                               nifti_datatype_string(nim->datatype)));
    }
    return v;
}

std::expected<void, std::string> write_nifti(const std::string& path, const NiftiVolume& volume,
                                             const std::string& like) {
    const std::int64_t nt = volume.dims[3];
    const std::int64_t dims[8] = {
        nt > 1 ? 4 : 3, volume.dims[0], volume.dims[1], volume.dims[2], nt, 1, 1, 1};
    if (volume.data.size() != static_cast<std::size_t>(dims[1] * dims[2] * dims[3] * nt)) {
        return std::unexpected(fmt::format("{}: data size does not match the dimensions", path));
    }
    Image nim(nifti_make_new_nim(dims, DT_FLOAT32, 0));
    if (!nim)
        return std::unexpected(fmt::format("{}: cannot create a NIfTI header", path));
    if (!like.empty()) {
        Image src(nifti_image_read(like.c_str(), 0));
        if (!src)
            return std::unexpected(fmt::format("{}: cannot read the reference header", like));
        nim->dx = src->dx;
        nim->dy = src->dy;
        nim->dz = src->dz;
        nim->pixdim[1] = src->pixdim[1];
        nim->pixdim[2] = src->pixdim[2];
        nim->pixdim[3] = src->pixdim[3];
        nim->qform_code = src->qform_code;
        nim->sform_code = src->sform_code;
        nim->quatern_b = src->quatern_b;
        nim->quatern_c = src->quatern_c;
        nim->quatern_d = src->quatern_d;
        nim->qoffset_x = src->qoffset_x;
        nim->qoffset_y = src->qoffset_y;
        nim->qoffset_z = src->qoffset_z;
        nim->qfac = src->qfac;
        nim->qto_xyz = src->qto_xyz;
        nim->qto_ijk = src->qto_ijk;
        nim->sto_xyz = src->sto_xyz;
        nim->sto_ijk = src->sto_ijk;
        nim->xyz_units = src->xyz_units;
    }
    if (nifti_set_filenames(nim.get(), path.c_str(), 0, 1) != 0) {
        return std::unexpected(fmt::format("{}: not a valid NIfTI file name", path));
    }
    nim->data = const_cast<float*>(volume.data.data());
    nifti_image_write(nim.get());
    nim->data = nullptr;  // not ours to free
    if (!std::filesystem::exists(path)) {
        return std::unexpected(fmt::format("{}: writing failed", path));
    }
    return {};
}

}  // namespace tc
