#pragma once
// The datasets a server offers: the built-in phantom plus those of a catalogue file. Clients
// name datasets by id only. (The volumes issue adds file formats; for now a catalogue entry is a
// phantom with its own parameters.)

#include <expected>
#include <memory>
#include <mutex>
#include <string>
#include <string_view>
#include <vector>

#include "core/phantom.hpp"
#include "tensorcast/protocol/messages.hpp"

namespace tc {

struct DatasetEntry {
    std::string id;
    std::string title;
    PhantomParams phantom;
};

struct Dataset {
    std::string id;
    std::string title;
    Phantom phantom;
    glm::dvec3 bounds_lo{0.0}, bounds_hi{0.0};  // world box of the tensor voxel cells
    /// World box of the anisotropic content (voxel cells with FA >= kContentFa); the whole box
    /// when there is none. The default view frames this.
    glm::dvec3 content_lo{0.0}, content_hi{0.0};
    protocol::Camera default_camera;

    protocol::Loaded describe() const;
};

/// FA above which a voxel counts as content for the default view.
inline constexpr double kContentFa = 0.1;

/// World box of the voxel cells of `volume` whose FA is at least `min_fa`; false when none.
bool anisotropic_bounds(const TensorVolume& volume, double min_fa, glm::dvec3& lo, glm::dvec3& hi);

/// The built-in default dataset.
DatasetEntry builtin_phantom_entry();

/// Reads a catalogue (JSON, see README "Catalogue"). Errors name the file and the entry.
std::expected<std::vector<DatasetEntry>, std::string> read_catalog(const std::string& path);

/// Builds a dataset from its entry (generates the phantom).
std::shared_ptr<const Dataset> build_dataset(const DatasetEntry& entry);

/// Thread-safe: datasets are built on first use and then shared. The list of entries never
/// changes after construction, so list() and contains() never wait for a build.
class DatasetStore {
  public:
    /// The built-in phantom comes first; `extra` must not reuse its id.
    explicit DatasetStore(std::vector<DatasetEntry> extra = {});

    std::vector<protocol::DatasetInfo> list() const;
    bool contains(std::string_view id) const;
    std::expected<std::shared_ptr<const Dataset>, protocol::ProtocolError> get(std::string_view id);

  private:
    struct Slot {
        DatasetEntry entry;
        std::mutex mutex;  // guards `dataset`, held while building it
        std::shared_ptr<const Dataset> dataset;
    };
    std::vector<std::unique_ptr<Slot>> slots_;  // fixed after construction
};

}  // namespace tc
