#pragma once
// The catalogue: which datasets a server offers and where their files are. The built-in
// phantom's entry, and a catalogue file's entries with every path confined to its data root
// (docs/server.md, "Catalogue"). Pure: no threads, no loading (that is data/datasets.hpp).

#include <expected>
#include <string>
#include <vector>

#include "volume/phantom.hpp"
#include "volume/volume_loader.hpp"

namespace tc {

struct DatasetEntry {
    enum class Kind { phantom, files };
    std::string id;
    std::string title;
    Kind kind = Kind::phantom;
    PhantomParams phantom;  // kind phantom
    TensorSource tensors;   // kind files: absolute paths, checked to lie inside the data root
    std::string mri;        // optional structural MRI (absolute path)
    /// The catalogue's data root (canonical): files may refer to others (NRRD detached data)
    /// only inside it.
    std::string data_root;
    /// World x of the mid-sagittal plane (mirroring); default 0 (scanner and MNI convention).
    double midsagittal_x_mm = 0.0;
};

/// The built-in default dataset.
DatasetEntry builtin_phantom_entry();

/// Reads a catalogue (JSON, see docs/server.md "Catalogue"). Relative data roots are relative to
/// the catalogue's folder. Every path must name an existing file inside the data root: absolute
/// paths, ".." and symlinks that lead outside are refused. Errors name the file and the entry.
std::expected<std::vector<DatasetEntry>, std::string> read_catalog(const std::string& path);

/// Checks that `relative` is a relative path without "..", that root/relative exists, and that
/// it resolves (following symlinks) inside `root`. Returns the resolved absolute path.
std::expected<std::string, std::string> resolve_inside(const std::string& root,
                                                       const std::string& relative);

}  // namespace tc
