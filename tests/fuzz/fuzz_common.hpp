#pragma once
// Shared by the volume fuzz targets. The readers under test (nifticlib, Teem) take a path, so
// each input is written to a file; what makes that cheap (measured, docs/fuzzing.md):
//   - the scratch folder is on tmpfs (/dev/shm) when there is one, not under $TMPDIR: on ext4
//     rewriting a truncated file makes the close write it back to the disk (auto_da_alloc),
//     which cost ~2 ms per input;
//   - each file stays open for the whole process and is rewritten in place (pwrite + ftruncate)
//     instead of being created, truncated and closed by an ofstream per input;
//   - gzip-compressed copies come from one z_stream kept for the process (deflateReset) with a
//     small window, instead of a gzopen/gzclose per input that set up a 256 KiB deflate state.
// One scratch folder per process, created on first use and removed at exit (a crash leaves it:
// a few small files under /dev/shm/tensorcast-fuzz-PID).

#include <fcntl.h>
#include <unistd.h>
#include <zlib.h>

#include <cstddef>
#include <cstdint>
#include <cstdlib>
#include <filesystem>
#include <map>
#include <string>
#include <vector>

#include "volume/volume_file.hpp"
#include "volume/volume_loader.hpp"

namespace tc::fuzz {

inline const std::filesystem::path& scratch_dir() {
    // Never destroyed: a static path would be destroyed before the cleanup registered while it
    // is being made runs at exit (and remove_all would get a dangling name).
    static const std::filesystem::path* const dir = [] {
        namespace fs = std::filesystem;
        fs::path base = "/tmp";
        if (std::error_code ec; fs::is_directory("/dev/shm", ec) && ::access("/dev/shm", W_OK) == 0)
            base = "/dev/shm";
        else if (const char* t = std::getenv("TMPDIR"); t != nullptr && *t != '\0')
            base = t;
        auto* d = new fs::path(base / ("tensorcast-fuzz-" + std::to_string(::getpid())));
        fs::create_directories(*d);
        std::atexit([] {
            std::error_code ec;
            fs::remove_all(scratch_dir(), ec);
        });
        return d;
    }();
    return *dir;
}

/// Writes `size` bytes as the whole content of scratch file `name` (kept open between calls).
inline std::string write_input(const std::string& name, const void* data, std::size_t size) {
    struct File {
        std::string path;
        int fd = -1;
    };
    static std::map<std::string, File> files;
    File& f = files[name];
    if (f.fd < 0) {
        f.path = (scratch_dir() / name).string();
        f.fd = ::open(f.path.c_str(), O_RDWR | O_CREAT | O_TRUNC | O_CLOEXEC, 0600);
        if (f.fd < 0)
            std::abort();
    }
    const auto* p = static_cast<const char*>(data);
    for (std::size_t done = 0; done < size;) {
        const ssize_t n = ::pwrite(f.fd, p + done, size - done, static_cast<off_t>(done));
        if (n <= 0)
            std::abort();
        done += static_cast<std::size_t>(n);
    }
    if (::ftruncate(f.fd, static_cast<off_t>(size)) != 0)
        std::abort();
    return f.path;
}

/// `data` gzip-compressed (a complete .gz stream; level 1 and a 512-byte window, which any
/// gzip reader accepts).
inline const std::vector<std::uint8_t>& gzip(const std::uint8_t* data, std::size_t size) {
    static z_stream z = [] {
        z_stream s{};
        if (deflateInit2(&s, 1, Z_DEFLATED, 16 + 9, 1, Z_DEFAULT_STRATEGY) != Z_OK)
            std::abort();
        return s;
    }();
    static std::vector<std::uint8_t> out;
    deflateReset(&z);
    out.resize(deflateBound(&z, static_cast<uLong>(size)));
    z.next_in = const_cast<Bytef*>(data);
    z.avail_in = static_cast<uInt>(size);
    z.next_out = out.data();
    z.avail_out = static_cast<uInt>(out.size());
    if (deflate(&z, Z_FINISH) != Z_STREAM_END)
        std::abort();
    out.resize(out.size() - z.avail_out);
    return out;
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
