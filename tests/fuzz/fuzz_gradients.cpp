// libFuzzer target: FSL gradient tables. The input is split at the first blank line ("\n\n") or
// 0 byte into the bval text and the bvec text; parse_fsl_gradients, then (for tables of at most
// 512 entries) TensorFitter::create with default options and one fit of a constant signal.

#include <algorithm>
#include <cstddef>
#include <cstdint>
#include <string>
#include <string_view>
#include <vector>

#include "volume/dti_fit.hpp"

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
    const std::string_view in(reinterpret_cast<const char*>(data), size);
    std::size_t cut = std::min(in.find("\n\n"), in.find('\0'));
    std::size_t skip = 0;
    if (cut == std::string_view::npos)
        cut = in.size();
    else
        skip = in[cut] == '\0' ? 1 : 2;
    const std::string bval(in.substr(0, cut));
    const std::string bvec(in.substr(std::min(in.size(), cut + skip)));

    auto table = tc::parse_fsl_gradients(bval, bvec);
    if (!table || table->bvals.size() > 512)
        return 0;
    auto fitter = tc::TensorFitter::create(*table, tc::FitOptions{});
    if (!fitter)
        return 0;
    const std::vector<float> signal(fitter->volumes(), 100.0f);
    (void)fitter->fit(signal.data());
    return 0;
}
