#pragma once
// Shared by the volume fuzz targets: one scratch folder per process (under $TMPDIR, else
// /dev/shm, else /tmp), created on first use and removed at exit, holding the file each input is
// written to.

#include <unistd.h>

#include <cstddef>
#include <cstdint>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <string>

#include "core/volume_file.hpp"
#include "core/volume_loader.hpp"

namespace tc::fuzz {

inline const std::filesystem::path& scratch_dir() {
    static const std::filesystem::path dir = [] {
        namespace fs = std::filesystem;
        fs::path base = "/tmp";
        if (const char* t = std::getenv("TMPDIR"); t != nullptr && *t != '\0')
            base = t;
        else if (std::error_code ec; fs::is_directory("/dev/shm", ec))
            base = "/dev/shm";
        fs::path d = base / ("tensorcast-fuzz-" + std::to_string(::getpid()));
        fs::create_directories(d);
        std::atexit([] {
            std::error_code ec;
            fs::remove_all(scratch_dir(), ec);
        });
        return d;
    }();
    return dir;
}

inline std::string write_input(const std::string& name, const std::uint8_t* data,
                               std::size_t size) {
    const std::string path = (scratch_dir() / name).string();
    std::ofstream out(path, std::ios::binary | std::ios::trunc);
    out.write(reinterpret_cast<const char*>(data), static_cast<std::streamsize>(size));
    return path;
}

/// Small enough that an accepted header's data is read on every run.
inline ReadLimits small_limits() {
    ReadLimits limits;
    limits.max_values = std::uint64_t{1} << 16;
    limits.max_axis = 256;
    limits.root = scratch_dir().string();
    return limits;
}

/// The header path, then (when accepted) the loader's interpretation and the data.
inline void exercise(const std::string& path, const ReadLimits& limits) {
    auto header = read_volume_header(path, limits);
    if (!header)
        return;
    for (TensorLayout layout : {TensorLayout::automatic, TensorLayout::fsl, TensorLayout::nrrd}) {
        auto how = interpret_tensor_header(*header, layout, TensorFrame::automatic);
        if (how) {
            (void)frame_to_world(header->voxel_to_world, how->frame,
                                 header->measurement_frame.value_or(glm::dmat3(1.0)));
        }
    }
    auto volume = read_volume(path, limits);
    if (volume)
        (void)value_stats(volume->data);
}

}  // namespace tc::fuzz
