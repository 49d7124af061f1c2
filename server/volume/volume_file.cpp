#include "volume/volume_file.hpp"

#include <fmt/format.h>
#include <algorithm>
#include <cmath>
#include <limits>

namespace tc {
namespace {

bool ends_with(const std::string& s, std::string_view suffix) {
    if (s.size() < suffix.size())
        return false;
    return std::equal(suffix.rbegin(), suffix.rend(), s.rbegin(), [](char a, char b) {
        return std::tolower(static_cast<unsigned char>(a)) == b;
    });
}

enum class Format { nifti, nrrd, unknown };

Format format_of(const std::string& path) {
    if (ends_with(path, ".nii") || ends_with(path, ".nii.gz") || ends_with(path, ".hdr") ||
        ends_with(path, ".img") || ends_with(path, ".hdr.gz") || ends_with(path, ".img.gz")) {
        return Format::nifti;
    }
    if (ends_with(path, ".nrrd") || ends_with(path, ".nhdr"))
        return Format::nrrd;
    return Format::unknown;
}

std::string unknown_format(const std::string& path) {
    return fmt::format(
        "{}: unknown volume format (expected .nii, .nii.gz, .hdr/.img, .nrrd or .nhdr)", path);
}

}  // namespace

std::expected<VolumeHeader, std::string> read_volume_header(const std::string& path,
                                                            const ReadLimits& limits) {
    switch (format_of(path)) {
        case Format::nifti:
            return read_nifti_header(path, limits);
        case Format::nrrd:
            return read_nrrd_header(path, limits);
        case Format::unknown:
            break;
    }
    return std::unexpected(unknown_format(path));
}

std::expected<RawVolume, std::string> read_volume(const std::string& path, const ReadLimits& limits,
                                                  const ProgressFn& progress) {
    if (progress)
        progress(0.0);
    std::expected<RawVolume, std::string> v = std::unexpected(unknown_format(path));
    switch (format_of(path)) {
        case Format::nifti:
            v = read_nifti_volume(path, limits);
            break;
        case Format::nrrd:
            v = read_nrrd_volume(path, limits);
            break;
        case Format::unknown:
            break;
    }
    if (v && progress)
        progress(1.0);
    return v;
}

ValueStats value_stats(const std::vector<float>& data) {
    ValueStats s;
    double lo = std::numeric_limits<double>::max(), hi = std::numeric_limits<double>::lowest();
    for (float x : data) {
        if (!std::isfinite(x)) {
            ++s.non_finite;
            continue;
        }
        ++s.finite;
        lo = std::min<double>(lo, x);
        hi = std::max<double>(hi, x);
    }
    if (s.finite > 0) {
        s.min = lo;
        s.max = hi;
    }
    return s;
}

}  // namespace tc
