#pragma once
// The datasets a server offers, loaded: the built-in phantom plus those of a catalogue file
// (data/catalog.hpp), whose volumes live under one data root. Clients name datasets by id only.
//
// Loading runs on the store's own loader thread (never a network or the render thread). A
// dataset loaded once is shared by every session that uses it (sessions hold leases); when the
// last lease goes it is released, or kept for `keep_unused_s` and evicted first when a load
// needs its memory. A volume file used by several datasets is loaded once.

#include <chrono>
#include <condition_variable>
#include <cstdint>
#include <deque>
#include <expected>
#include <functional>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <string_view>
#include <thread>
#include <vector>

#include "core/work_queue.hpp"
#include "data/catalog.hpp"
#include "tensorcast/protocol/messages.hpp"
#include "volume/phantom.hpp"
#include "volume/volume_loader.hpp"

namespace tc {

struct Dataset {
    std::uint64_t serial = 0;  // unique per load, so a reload of the same id is a new dataset
    std::string id;
    std::string title;
    std::shared_ptr<const TensorVolume> dti;  // tensors in the RAS world frame
    std::shared_ptr<const ScalarVolume> mri;  // null when the dataset has none
    std::shared_ptr<const Phantom> phantom;   // the phantom's ground truth, when it is one
    double midsagittal_x_mm = 0.0;
    glm::dvec3 bounds_lo{0.0}, bounds_hi{0.0};  // world box of the tensor voxel cells
    /// World box of the anisotropic content (voxel cells with FA >= kContentFa); the whole box
    /// when there is none. The default view frames this.
    glm::dvec3 content_lo{0.0}, content_hi{0.0};
    protocol::Camera default_camera;
    LoadReport report;            // what loading decided, warnings, non-finite voxels
    std::uint64_t cpu_bytes = 0;  // resident CPU memory of its volumes

    protocol::Loaded describe() const;
};

/// FA above which a voxel counts as content for the default view.
inline constexpr double kContentFa = 0.1;

/// World box of the voxel cells of `volume` whose FA is at least `min_fa`; false when none.
bool anisotropic_bounds(const TensorVolume& volume, double min_fa, glm::dvec3& lo, glm::dvec3& hi);

/// Builds a dataset from its entry in the calling thread (generates the phantom or loads the
/// files). Used by the store and by tools.
std::expected<std::shared_ptr<Dataset>, std::string> build_dataset(
    const DatasetEntry& entry, const ReadLimits& limits = {}, const StageProgress& progress = {});

/// The CPU bytes a dataset of this entry will need at its load peak (from headers only).
std::expected<std::uint64_t, std::string> estimate_dataset_bytes(const DatasetEntry& entry,
                                                                 const ReadLimits& limits = {});

struct StoreOptions {
    std::uint64_t cpu_budget_bytes = std::uint64_t{16} << 30;
    double keep_unused_s = 0.0;  // 0: release when the last session lets go
    ReadLimits limits;
};

/// A lease on a loaded dataset: while any copy lives, the dataset stays resident.
using DatasetLease = std::shared_ptr<const Dataset>;

/// Thread-safe. The list of entries never changes after construction, so list() and contains()
/// never wait for a load.
class DatasetStore {
  public:
    /// The built-in phantom comes first; `extra` must not reuse its id. Starts the loader thread.
    explicit DatasetStore(std::vector<DatasetEntry> extra = {}, StoreOptions options = {});
    ~DatasetStore();
    DatasetStore(const DatasetStore&) = delete;
    DatasetStore& operator=(const DatasetStore&) = delete;

    std::vector<protocol::DatasetInfo> list() const;
    bool contains(std::string_view id) const;

    using Progress = std::function<void(std::string_view stage, double fraction)>;
    using Done = std::function<void(std::expected<DatasetLease, protocol::ProtocolError>)>;
    /// Loads on the loader thread (or joins the load in flight) and calls `done` there, once
    /// (at once on the calling thread when the dataset is resident). `progress` (may be empty)
    /// is called while the dataset is being built, from the loader thread or a fitting worker.
    void acquire(std::string id, Progress progress, Done done);

    /// Blocking form of acquire (tests, tools, the server's start-up check).
    std::expected<DatasetLease, protocol::ProtocolError> get(std::string_view id);

    /// Called (on any thread) after a dataset's memory has been released.
    void on_release(std::function<void(const std::string& id)> callback);

    struct Usage {
        std::uint64_t cpu_bytes = 0;  // resident datasets, in use or kept
        std::uint64_t budget_bytes = 0;
        std::size_t resident = 0;  // datasets in memory
        std::size_t in_use = 0;    // of those, leased by a session
    };
    Usage usage() const;
    /// Releases kept datasets whose keep time has passed (the loader also does this on its own).
    void collect();
    /// Stops the loader; queued loads fail with load_failed.
    void stop();

  private:
    struct Core;
    std::shared_ptr<Core> core_;  // shared with leases, which may outlive the store
    std::unique_ptr<WorkQueue> loader_;
};

}  // namespace tc
