// libFuzzer target: NIfTI-1/2 headers and small volumes through read_volume_header /
// read_volume (nifticlib), each input both as a .nii file and gzip-compressed as a .nii.gz.

#include <cstddef>
#include <cstdint>

#include "fuzz_common.hpp"

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
    static const tc::ReadLimits limits = tc::fuzz::small_limits();
    tc::fuzz::exercise(tc::fuzz::write_input("input.nii", data, size), limits);

    // The same bytes as a .nii.gz: nifticlib reads through znzlib, and the reader cannot check
    // the data size against the file size first.
    const auto& gz = tc::fuzz::gzip(data, size);
    tc::fuzz::exercise(tc::fuzz::write_input("input.nii.gz", gz.data(), gz.size()), limits);
    return 0;
}
