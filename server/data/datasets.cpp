#include "data/datasets.hpp"

#include <fmt/format.h>
#include <algorithm>
#include <atomic>
#include <filesystem>
#include <fstream>
#include <future>
#include <limits>
#include <set>

#include <nlohmann/json.hpp>

#include "core/log.hpp"
#include "raycast/camera.hpp"

namespace tc {

namespace fs = std::filesystem;

protocol::Loaded Dataset::describe() const {
    protocol::Loaded l;
    l.id = id;
    l.title = title;
    l.bounds_min = glm::vec3(bounds_lo);
    l.bounds_max = glm::vec3(bounds_hi);
    const auto& g = dti->grid;
    l.dims = {g.dims.x, g.dims.y, g.dims.z};
    l.spacing_mm = glm::vec3(g.spacing());
    l.default_camera = default_camera;
    if (mri) {
        l.mri_dims = std::array<int, 3>{mri->grid.dims.x, mri->grid.dims.y, mri->grid.dims.z};
    }
    l.warnings = report.warnings;
    l.non_finite_voxels = report.non_finite_voxels;
    l.cpu_bytes = cpu_bytes;
    l.midsagittal_x_mm = midsagittal_x_mm;
    return l;
}

bool anisotropic_bounds(const TensorVolume& v, double min_fa, glm::dvec3& lo, glm::dvec3& hi) {
    const glm::ivec3 n = v.grid.dims;
    glm::ivec3 first(n), last(-1);
    for (int k = 0; k < n.z; ++k) {
        for (int j = 0; j < n.y; ++j) {
            for (int i = 0; i < n.x; ++i) {
                if (fractional_anisotropy(v.at(v.grid.index(i, j, k))) >= min_fa) {
                    first = glm::min(first, glm::ivec3(i, j, k));
                    last = glm::max(last, glm::ivec3(i, j, k));
                }
            }
        }
    }
    if (last.x < 0)
        return false;
    lo = glm::dvec3(std::numeric_limits<double>::max());
    hi = glm::dvec3(std::numeric_limits<double>::lowest());
    for (int c = 0; c < 8; ++c) {  // corners of the voxel cells, through the grid's affine
        const glm::dvec3 ijk{(c & 1) ? last.x + 0.5 : first.x - 0.5,
                             (c & 2) ? last.y + 0.5 : first.y - 0.5,
                             (c & 4) ? last.z + 0.5 : first.z - 0.5};
        lo = glm::min(lo, v.grid.world(ijk));
        hi = glm::max(hi, v.grid.world(ijk));
    }
    return true;
}

namespace {

std::uint64_t bytes_of(const TensorVolume& v) {
    return v.components.size() * sizeof(float);
}
std::uint64_t bytes_of(const ScalarVolume& v) {
    return v.values.size() * sizeof(float);
}

bool boxes_overlap(const glm::dvec3& alo, const glm::dvec3& ahi, const glm::dvec3& blo,
                   const glm::dvec3& bhi) {
    return alo.x < bhi.x && blo.x < ahi.x && alo.y < bhi.y && blo.y < ahi.y && alo.z < bhi.z &&
           blo.z < ahi.z;
}

/// Volume files shared between datasets: one copy per (file, interpretation) while any dataset
/// holds it, kept with what its load reported (so a dataset that reuses it reports the same).
class VolumeCache {
  public:
    template <class T>
    struct Hit {
        std::shared_ptr<const T> volume;
        LoadReport report;
    };
    /// `make(report)` loads the volume, filling `report`.
    template <class T, class Make>
    std::expected<Hit<T>, std::string> get(const std::string& key, Make make) {
        {
            std::lock_guard lock(mutex_);
            auto it = entries_.find(key);
            if (it != entries_.end()) {
                if (auto p = std::static_pointer_cast<const T>(it->second.volume.lock()))
                    return Hit<T>{p, it->second.report};
            }
        }
        LoadReport report;
        std::expected<T, std::string> made = make(report);
        if (!made)
            return std::unexpected(made.error());
        auto p = std::make_shared<const T>(std::move(*made));
        std::lock_guard lock(mutex_);
        auto& slot = entries_[key];
        if (auto existing = std::static_pointer_cast<const T>(slot.volume.lock()))
            return Hit<T>{existing, slot.report};  // another load made it meanwhile
        slot = {p, report};
        return Hit<T>{p, std::move(report)};
    }

  private:
    struct Entry {
        std::weak_ptr<const void> volume;
        LoadReport report;
    };
    std::mutex mutex_;
    std::map<std::string, Entry> entries_;
};

void merge(LoadReport& into, const LoadReport& from) {
    into.notes.insert(into.notes.end(), from.notes.begin(), from.notes.end());
    into.warnings.insert(into.warnings.end(), from.warnings.begin(), from.warnings.end());
    into.non_finite_voxels += from.non_finite_voxels;
}

VolumeCache& volume_cache() {
    static VolumeCache cache;
    return cache;
}

std::string tensor_key(const TensorSource& s) {
    return fmt::format("tensor|{}|{}|{}|{}|{}|{}|{}|{}", s.tensor, s.dwi, s.bval, s.bvec, s.mask,
                       to_string(s.layout), to_string(s.frame),
                       s.fit_method == FitMethod::wls ? "wls" : "ols");
}

}  // namespace

std::expected<std::shared_ptr<Dataset>, std::string> build_dataset(const DatasetEntry& entry,
                                                                   const ReadLimits& base_limits,
                                                                   const StageProgress& progress) {
    static std::atomic<std::uint64_t> serials{0};
    auto d = std::make_shared<Dataset>();
    d->serial = ++serials;
    d->id = entry.id;
    d->title = entry.title;
    d->midsagittal_x_mm = entry.midsagittal_x_mm;
    if (entry.kind == DatasetEntry::Kind::phantom) {
        if (progress)
            progress("generate", 0.0);
        auto ph = std::make_shared<const Phantom>(make_phantom(entry.phantom));
        d->dti = std::shared_ptr<const TensorVolume>(ph, &ph->dti);
        d->mri = std::shared_ptr<const ScalarVolume>(ph, &ph->t1);
        d->phantom = ph;
        d->cpu_bytes = bytes_of(ph->dti) + bytes_of(ph->t1) + ph->truth.size() * sizeof(VoxelTruth);
        if (progress)
            progress("generate", 1.0);
    } else {
        ReadLimits limits = base_limits;
        if (!entry.data_root.empty())
            limits.root = entry.data_root;
        auto dti = volume_cache().get<TensorVolume>(tensor_key(entry.tensors), [&](LoadReport& r) {
            return load_tensor_volume(
                entry.tensors, limits,
                [&](std::string_view stage, double f) {
                    if (progress)
                        progress(stage == "read" ? "read tensors" : stage, f);
                },
                r);
        });
        if (!dti)
            return std::unexpected(dti.error());
        d->dti = dti->volume;
        merge(d->report, dti->report);
        d->cpu_bytes = bytes_of(*d->dti);
        if (!entry.mri.empty()) {
            auto mri = volume_cache().get<ScalarVolume>("mri|" + entry.mri, [&](LoadReport& r) {
                return load_scalar_volume(
                    entry.mri, limits,
                    [&](std::string_view, double f) {
                        if (progress)
                            progress("read mri", f);
                    },
                    r);
            });
            if (!mri)
                return std::unexpected(mri.error());
            d->mri = mri->volume;
            merge(d->report, mri->report);
            d->cpu_bytes += bytes_of(*d->mri);
        }
    }
    d->dti->grid.world_bounds(d->bounds_lo, d->bounds_hi);
    if (!anisotropic_bounds(*d->dti, kContentFa, d->content_lo, d->content_hi)) {
        d->content_lo = d->bounds_lo;
        d->content_hi = d->bounds_hi;
    }
    if (d->mri) {
        glm::dvec3 lo, hi;
        d->mri->grid.world_bounds(lo, hi);
        if (!boxes_overlap(lo, hi, d->bounds_lo, d->bounds_hi)) {
            d->report.warnings.push_back(fmt::format(
                "the MRI ({:.1f}..{:.1f}, {:.1f}..{:.1f}, {:.1f}..{:.1f} mm) and the tensors "
                "({:.1f}..{:.1f}, {:.1f}..{:.1f}, {:.1f}..{:.1f} mm) do not overlap in world "
                "space: check their transforms",
                lo.x, hi.x, lo.y, hi.y, lo.z, hi.z, d->bounds_lo.x, d->bounds_hi.x, d->bounds_lo.y,
                d->bounds_hi.y, d->bounds_lo.z, d->bounds_hi.z));
        }
    }
    d->default_camera = frame_box(d->content_lo, d->content_hi);
    return d;
}

std::expected<std::uint64_t, std::string> estimate_dataset_bytes(const DatasetEntry& entry,
                                                                 const ReadLimits& limits) {
    if (entry.kind == DatasetEntry::Kind::phantom) {
        const auto& p = entry.phantom;
        const std::uint64_t n = static_cast<std::uint64_t>(p.dims.x) *
                                static_cast<std::uint64_t>(p.dims.y) *
                                static_cast<std::uint64_t>(p.dims.z);
        const auto f = static_cast<std::uint64_t>(p.mri_factor);
        return n * (24 + sizeof(VoxelTruth)) + n * f * f * f * 4;
    }
    auto t = estimate_tensor_bytes(entry.tensors, limits);
    if (!t)
        return t;
    std::uint64_t total = *t;
    if (!entry.mri.empty()) {
        auto m = estimate_scalar_bytes(entry.mri, limits);
        if (!m)
            return m;
        total += *m;
    }
    return total;
}

// ---- the store ----------------------------------------------------------------------------

struct DatasetStore::Core : std::enable_shared_from_this<DatasetStore::Core> {
    struct Waiter {
        Progress progress;
        Done done;
    };
    struct Slot {
        DatasetEntry entry;
        std::shared_ptr<Dataset> data;  // resident when set
        std::weak_ptr<const Dataset> lease;
        bool loading = false;
        std::vector<Waiter> waiters;
        std::chrono::steady_clock::time_point released_at{};
    };

    StoreOptions options;
    std::vector<std::unique_ptr<Slot>> slots;  // fixed after construction
    mutable std::mutex mutex;
    std::deque<Slot*> queue;  // loads waiting for the loader, in order
    bool stopping = false;
    std::vector<std::function<void(const std::string&)>> release_callbacks;

    Slot* find(std::string_view id) const {
        for (const auto& s : slots) {
            if (s->entry.id == id)
                return s.get();
        }
        return nullptr;
    }

    /// Needs `mutex`. A lease keeps the data alive; its end tells the core.
    DatasetLease lease(Slot& slot) {
        if (auto l = slot.lease.lock())
            return l;
        struct Token {
            Token(std::shared_ptr<Dataset> d, std::weak_ptr<Core> c, Slot* s)
                : data(std::move(d)), core(std::move(c)), slot(s) {}
            Token(const Token&) = delete;
            Token& operator=(const Token&) = delete;
            ~Token() {
                if (auto c = core.lock())
                    c->released(*slot);
            }
            std::shared_ptr<Dataset> data;
            std::weak_ptr<Core> core;
            Slot* slot;
        };
        auto token = std::make_shared<Token>(slot.data, weak_from_this(), &slot);
        DatasetLease l(token, token->data.get());
        slot.lease = l;
        return l;
    }

    void released(Slot& slot) {
        std::shared_ptr<Dataset> drop;
        {
            std::lock_guard lock(mutex);
            if (!slot.lease.expired() || !slot.data)
                return;  // leased again meanwhile
            slot.released_at = std::chrono::steady_clock::now();
            if (options.keep_unused_s <= 0.0)
                drop = std::move(slot.data);
        }
        if (drop)
            dropped(slot.entry.id, std::move(drop));
    }

    void dropped(const std::string& id, std::shared_ptr<Dataset> data) {
        data.reset();  // frees the volumes (outside the lock)
        std::vector<std::function<void(const std::string&)>> callbacks;
        {
            std::lock_guard lock(mutex);
            callbacks = release_callbacks;
        }
        log_info("dataset \"{}\" released", id);
        for (auto& c : callbacks)
            c(id);
    }

    /// Needs `mutex`: resident bytes, each shared volume once.
    std::uint64_t resident_bytes() const {
        std::set<const void*> seen;
        std::uint64_t total = 0;
        for (const auto& s : slots) {
            if (!s->data)
                continue;
            const Dataset& d = *s->data;
            if (d.phantom) {
                if (seen.insert(d.phantom.get()).second)
                    total += d.cpu_bytes;
                continue;
            }
            if (seen.insert(d.dti.get()).second)
                total += bytes_of(*d.dti);
            if (d.mri && seen.insert(d.mri.get()).second)
                total += bytes_of(*d.mri);
        }
        return total;
    }

    /// Needs `mutex` (held through `lock`, released while freeing).
    std::expected<void, std::string> make_room(std::uint64_t need, const Slot& loading,
                                               std::unique_lock<std::mutex>& lock) {
        for (;;) {
            const std::uint64_t used = resident_bytes();
            if (used + need <= options.cpu_budget_bytes)
                return {};
            Slot* victim = nullptr;
            for (const auto& s : slots) {
                if (s.get() == &loading || !s->data || !s->lease.expired())
                    continue;
                if (!victim || s->released_at < victim->released_at)
                    victim = s.get();
            }
            if (!victim) {
                std::string users;
                for (const auto& s : slots) {
                    if (s->data)
                        users += fmt::format("{}\"{}\"", users.empty() ? "" : ", ", s->entry.id);
                }
                return std::unexpected(fmt::format(
                    "needs about {:.1f} MiB but the CPU memory budget is {:.1f} MiB and {:.1f} "
                    "MiB is held by datasets in use ({})",
                    need / 1048576.0, options.cpu_budget_bytes / 1048576.0, used / 1048576.0,
                    users.empty() ? "none" : users));
            }
            auto data = std::move(victim->data);
            const std::string id = victim->entry.id;
            log_info("evicting unused dataset \"{}\" to make room", id);
            lock.unlock();
            dropped(id, std::move(data));
            lock.lock();
        }
    }

    void collect() {
        std::vector<std::pair<std::string, std::shared_ptr<Dataset>>> drop;
        {
            std::lock_guard lock(mutex);
            const auto now = std::chrono::steady_clock::now();
            for (auto& s : slots) {
                if (s->data && s->lease.expired() &&
                    std::chrono::duration<double>(now - s->released_at).count() >=
                        options.keep_unused_s) {
                    drop.emplace_back(s->entry.id, std::move(s->data));
                }
            }
        }
        for (auto& [id, d] : drop)
            dropped(id, std::move(d));
    }

    /// Nothing thrown here may leave the loader thread: it fails the load instead.
    void run_load(Slot& slot) {
        try {
            run_load_unchecked(slot);
        } catch (const std::exception& e) {
            fail_load(slot, e.what());
        } catch (...) {
            fail_load(slot, "an unknown error");
        }
    }

    void fail_load(Slot& slot, const std::string& what) {
        std::vector<Waiter> waiters;
        {
            std::lock_guard lock(mutex);
            slot.loading = false;
            waiters.swap(slot.waiters);
        }
        log_warn("dataset \"{}\": {}", slot.entry.id, what);
        for (auto& w : waiters) {
            try {
                w.done(std::unexpected(protocol::ProtocolError{
                    protocol::ErrorCode::load_failed,
                    fmt::format("dataset \"{}\" could not be loaded: {}", slot.entry.id, what),
                    {},
                    "dataset"}));
            } catch (...) {
                log_error("dataset \"{}\": a load callback failed", slot.entry.id);
            }
        }
    }

    void run_load_unchecked(Slot& slot) {
        auto fail_all = [&](protocol::ProtocolError e) {
            std::vector<Waiter> waiters;
            {
                std::lock_guard lock(mutex);
                slot.loading = false;
                waiters.swap(slot.waiters);
            }
            for (auto& w : waiters)
                w.done(std::unexpected(e));
        };
        auto load_error = [&](const std::string& what) {
            return protocol::ProtocolError{
                protocol::ErrorCode::load_failed,
                fmt::format("dataset \"{}\" could not be loaded: {}", slot.entry.id, what),
                {},
                "dataset"};
        };
        auto need = estimate_dataset_bytes(slot.entry, options.limits);
        if (!need)
            return fail_all(load_error(need.error()));
        std::expected<void, std::string> room;
        {
            std::unique_lock lock(mutex);
            room = make_room(*need, slot, lock);
        }
        if (!room)
            return fail_all(load_error(room.error()));
        const auto t0 = std::chrono::steady_clock::now();
        std::expected<std::shared_ptr<Dataset>, std::string> built =
            std::unexpected(std::string("not built"));
        try {
            built =
                build_dataset(slot.entry, options.limits, [&](std::string_view stage, double f) {
                    std::vector<Progress> listeners;
                    {
                        std::lock_guard lock(mutex);
                        for (const auto& w : slot.waiters) {
                            if (w.progress)
                                listeners.push_back(w.progress);
                        }
                    }
                    for (auto& p : listeners)
                        p(stage, f);
                });
        } catch (const std::exception& e) {
            built = std::unexpected(std::string(e.what()));
        }
        if (!built) {
            log_warn("dataset \"{}\": {}", slot.entry.id, built.error());
            return fail_all(load_error(built.error()));
        }
        const double secs =
            std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
        const Dataset& d = **built;
        log_info("dataset \"{}\" loaded in {:.2f} s: {}x{}x{} tensors{}, {:.1f} MiB", d.id, secs,
                 d.dti->grid.dims.x, d.dti->grid.dims.y, d.dti->grid.dims.z,
                 d.mri ? fmt::format(", {}x{}x{} MRI", d.mri->grid.dims.x, d.mri->grid.dims.y,
                                     d.mri->grid.dims.z)
                       : std::string(),
                 d.cpu_bytes / 1048576.0);
        for (const auto& n : d.report.notes)
            log_info("dataset \"{}\": {}", d.id, n);
        for (const auto& w : d.report.warnings)
            log_warn("dataset \"{}\": {}", d.id, w);
        std::vector<Waiter> waiters;
        DatasetLease l;
        {
            std::lock_guard lock(mutex);
            slot.data = std::move(*built);
            slot.loading = false;
            waiters.swap(slot.waiters);
            l = lease(slot);
        }
        // The last waiter gets the loader's own reference, so none is left here once it has
        // been handed over (a session that lets go at once really releases the dataset).
        for (std::size_t i = 0; i < waiters.size(); ++i) {
            if (i + 1 < waiters.size()) {
                waiters[i].done(l);
            } else {
                waiters[i].done(std::move(l));
            }
        }
    }
};

DatasetStore::DatasetStore(std::vector<DatasetEntry> extra, StoreOptions options)
    : core_(std::make_shared<Core>()) {
    core_->options = std::move(options);
    auto add = [&](DatasetEntry e) {
        auto slot = std::make_unique<Core::Slot>();
        slot->entry = std::move(e);
        core_->slots.push_back(std::move(slot));
    };
    add(builtin_phantom_entry());
    for (auto& e : extra)
        add(std::move(e));
    // The loader: one load at a time, in order; with nothing to load for a second it releases
    // the kept datasets whose time has passed.
    WorkQueue::Options o;
    o.name = "dataset loader";
    o.idle_period = std::chrono::seconds(1);
    o.on_idle = [core = core_] {
        if (core->options.keep_unused_s > 0.0)
            core->collect();
    };
    loader_ = std::make_unique<WorkQueue>(std::move(o));
}

DatasetStore::~DatasetStore() {
    stop();
}

void DatasetStore::stop() {
    std::vector<Core::Waiter> failed;
    {
        std::lock_guard lock(core_->mutex);
        if (core_->stopping)
            return;  // stopped (or stopping on another thread) already
        core_->stopping = true;
        for (auto* s : core_->queue) {
            for (auto& w : s->waiters)
                failed.push_back({std::move(w.progress), std::move(w.done)});
            s->waiters.clear();
            s->loading = false;
        }
        core_->queue.clear();
    }
    loader_->stop();  // from one of its own callbacks too: that loader thread ends on its own
    for (auto& w : failed) {
        w.done(std::unexpected(protocol::ProtocolError{
            protocol::ErrorCode::load_failed, "the server is stopping", {}, "dataset"}));
    }
}

std::vector<protocol::DatasetInfo> DatasetStore::list() const {
    std::vector<protocol::DatasetInfo> out;
    for (const auto& s : core_->slots)
        out.push_back({s->entry.id, s->entry.title});
    return out;
}

bool DatasetStore::contains(std::string_view id) const {
    return core_->find(id) != nullptr;
}

void DatasetStore::acquire(std::string id, Progress progress, Done done) {
    Core::Slot* slot = core_->find(id);
    if (!slot) {
        done(std::unexpected(protocol::ProtocolError{protocol::ErrorCode::unknown_dataset,
                                                     fmt::format("no dataset \"{}\"", id),
                                                     {},
                                                     "dataset"}));
        return;
    }
    DatasetLease ready;
    bool queued = false;
    {
        std::lock_guard lock(core_->mutex);
        if (core_->stopping) {
            ready = nullptr;
        } else if (slot->data) {
            ready = core_->lease(*slot);
        } else {
            slot->waiters.push_back({std::move(progress), std::move(done)});
            if (slot->loading)
                return;
            slot->loading = true;
            core_->queue.push_back(slot);
            queued = true;
        }
    }
    if (queued) {
        // Queued: the loader takes the next slot (stop() may have taken it back meanwhile).
        loader_->post([core = core_] {
            Core::Slot* next = nullptr;
            {
                std::lock_guard lock(core->mutex);
                if (core->stopping || core->queue.empty())
                    return;
                next = core->queue.front();
                core->queue.pop_front();
            }
            core->run_load(*next);
        });
        return;
    }
    if (!ready) {
        done(std::unexpected(protocol::ProtocolError{
            protocol::ErrorCode::load_failed, "the server is stopping", {}, "dataset"}));
        return;
    }
    done(std::move(ready));
}

std::expected<DatasetLease, protocol::ProtocolError> DatasetStore::get(std::string_view id) {
    std::promise<std::expected<DatasetLease, protocol::ProtocolError>> p;
    auto f = p.get_future();
    acquire(std::string(id), {}, [&p](auto r) { p.set_value(std::move(r)); });
    return f.get();
}

void DatasetStore::on_release(std::function<void(const std::string& id)> callback) {
    std::lock_guard lock(core_->mutex);
    core_->release_callbacks.push_back(std::move(callback));
}

DatasetStore::Usage DatasetStore::usage() const {
    std::lock_guard lock(core_->mutex);
    Usage u;
    u.cpu_bytes = core_->resident_bytes();
    u.budget_bytes = core_->options.cpu_budget_bytes;
    for (const auto& s : core_->slots) {
        if (s->data) {
            ++u.resident;
            u.in_use += !s->lease.expired();
        }
    }
    return u;
}

void DatasetStore::collect() {
    core_->collect();
}

}  // namespace tc
