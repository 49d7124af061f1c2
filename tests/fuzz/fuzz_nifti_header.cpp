// libFuzzer target: NIfTI-1/2 headers and small volumes through read_volume_header /
// read_volume (nifticlib), each input both as a .nii file and gzip-compressed as a .nii.gz.

#include <zlib.h>

#include <cstddef>
#include <cstdint>
#include <string>

#include "fuzz_common.hpp"

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
    const tc::ReadLimits limits = tc::fuzz::small_limits();
    tc::fuzz::exercise(tc::fuzz::write_input("input.nii", data, size), limits);

    // The same bytes as a .nii.gz: nifticlib reads through znzlib, and the reader cannot check
    // the data size against the file size first.
    const std::string gz = (tc::fuzz::scratch_dir() / "input.nii.gz").string();
    if (gzFile f = gzopen(gz.c_str(), "wb1")) {
        if (size > 0)
            gzwrite(f, data, static_cast<unsigned>(size));
        gzclose(f);
        tc::fuzz::exercise(gz, limits);
    }
    return 0;
}
