#pragma once
// The small phantom the protocol tests serve: quick to build and to render on the CPU.

#include "data/datasets.hpp"

namespace tc {

inline DatasetEntry small_phantom() {
    DatasetEntry e;
    e.id = "small";
    e.title = "Small phantom";
    e.phantom.dims = {20, 24, 18};
    e.phantom.spacing_mm = 8.0;
    e.phantom.mri_factor = 1;
    return e;
}

}  // namespace tc
