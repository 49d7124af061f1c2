// libFuzzer target: NRRD headers and small volumes through read_volume_header / read_volume
// (Teem), with the data root set to the scratch folder, so detached data files elsewhere are
// refused. Teem is not thread-safe; libFuzzer runs the target on one thread.

#include <cstddef>
#include <cstdint>

#include "fuzz_common.hpp"

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
    static const tc::ReadLimits limits = tc::fuzz::small_limits();
    tc::fuzz::exercise(tc::fuzz::write_input("input.nrrd", data, size), limits);
    return 0;
}
