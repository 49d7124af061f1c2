#include "render/render_service.hpp"

#include <fmt/format.h>
#include <algorithm>
#include <chrono>
#include <cmath>

#include <glm/geometric.hpp>

#include "core/log.hpp"
#include "raycast/camera.hpp"
#include "raycast/cpu_raycast.hpp"

namespace tc {
namespace {

double ms_since(std::chrono::steady_clock::time_point t0) {
    return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
}

protocol::ProtocolError error(protocol::ErrorCode code, std::string message) {
    return {code, std::move(message), std::nullopt, {}};
}

}  // namespace

std::expected<std::unique_ptr<RenderService>, std::string> RenderService::start(
    BackendFactory factory, DatasetStore& store, unsigned encoder_threads) {
    std::unique_ptr<RenderService> svc(new RenderService(store));
    if (encoder_threads == 0) {
        const unsigned cores = std::max(1u, std::thread::hardware_concurrency());
        encoder_threads = std::max(1u, cores - 1);
    }
    WorkQueue::Options encoders;
    encoders.name = "encoder";
    encoders.threads = encoder_threads;
    svc->encoders_ = std::make_unique<WorkQueue>(std::move(encoders));
    std::promise<std::string> ready;
    auto started = ready.get_future();
    RenderService* self = svc.get();
    svc->thread_ = std::thread(
        [self, f = std::move(factory), &ready]() mutable { self->run(std::move(f), ready); });
    std::string failure = started.get();
    if (!failure.empty()) {
        svc->thread_.join();
        svc->stop();
        return std::unexpected(failure);
    }
    return svc;
}

void RenderService::run(BackendFactory factory, std::promise<std::string>& ready) {
    std::unique_ptr<RenderBackend> backend;
    try {
        auto b = factory();
        if (!b) {
            ready.set_value(b.error().empty() ? "the render backend failed to start" : b.error());
            return;
        }
        backend = std::move(*b);
        info_ = backend->info();
    } catch (const std::exception& e) {
        ready.set_value(fmt::format("the render backend failed to start: {}", e.what()));
        return;
    }
    {
        // Before `ready`: a load of a resident dataset right after start completes at once
        // and must find the service.
        std::lock_guard lock(link_->mutex);
        link_->service = this;
    }
    ready.set_value({});  // `ready` must not be touched after this
    store_.on_release([link = link_](const std::string& id) {
        std::lock_guard lock(link->mutex);
        if (link->service)
            link->service->post([id](RenderBackend& b) { b.release(id); });
    });
    for (;;) {
        Job job;
        const void* lane = nullptr;
        {
            std::unique_lock lock(mutex_);
            for (;;) {
                const auto due = requeue_parked_locked(Clock::now());
                if (stopping_ || !own_jobs_.empty() || queued_ > 0)
                    break;
                if (due == Clock::time_point::max())
                    cv_.wait(lock);
                else
                    cv_.wait_until(lock, due);
            }
            if (stopping_)
                break;
            serving_sparse_ = false;
            if (!own_jobs_.empty()) {
                job = std::move(own_jobs_.front());
                own_jobs_.pop_front();
            } else {
                // Two classes, each by start-time fair queuing (the smallest start tag first):
                // sparse jobs (connections that wait for each frame) go before the others
                // while they have had less than kSparseShare of the render time lately.
                const auto now = Clock::now();
                auto best = lanes_.end(), best_sparse = lanes_.end();
                for (auto it = lanes_.begin(); it != lanes_.end();) {
                    if (it->second.jobs.empty()) {
                        // Forget idle lanes whose credit is spent (a new job of theirs would
                        // start at the virtual time anyway), or that have asked for nothing
                        // for 10 s.
                        const auto r = recent_.find(it->first);
                        if (it->second.last_finish <= virtual_time_ || r == recent_.end() ||
                            now - r->second.posted > std::chrono::seconds(10)) {
                            it = lanes_.erase(it);
                            continue;
                        }
                    } else {
                        const Tagged& head = it->second.jobs.front();
                        auto& b = head.sparse ? best_sparse : best;
                        if (b == lanes_.end() || head.start < b->second.jobs.front().start)
                            b = it;
                    }
                    ++it;
                }
                const bool sparse_first =
                    best_sparse != lanes_.end() &&
                    (best == lanes_.end() || sparse_ms_ < kSparseShare * all_ms_);
                if (sparse_first)
                    best = best_sparse;
                Tagged t = std::move(best->second.jobs.front());
                best->second.jobs.pop_front();
                --queued_;
                // The virtual time is the fair queuing's among the others: a sparse job, served
                // out of turn, does not move it.
                if (!t.sparse)
                    virtual_time_ = std::max(virtual_time_, t.start);
                job = std::move(t.job);
                lane = best->first;
                serving_lane_ = lane;
                serving_sparse_ = t.sparse;
            }
        }
        served_samples_ = 0.0;
        const auto t0 = Clock::now();
        try {
            job(*backend);
            gpu_bytes_ = backend->resident_bytes();
        } catch (const std::exception& e) {
            log_error("render thread: a job failed: {}", e.what());
        } catch (...) {
            log_error("render thread: a job failed with an unknown exception");
        }
        if (lane) {
            std::lock_guard lock(mutex_);
            serving_lane_ = nullptr;
            // The render time of the last second or so (decaying), and the sparse jobs' part.
            const auto end = Clock::now();
            const double decay =
                std::exp(-std::chrono::duration<double>(end - accounted_).count() / 1.0);
            const double ms = std::chrono::duration<double, std::milli>(end - t0).count();
            accounted_ = end;
            all_ms_ = all_ms_ * decay + ms;
            sparse_ms_ = sparse_ms_ * decay + (serving_sparse_ ? ms : 0.0);
            recent_[lane].served = end;
            if (served_samples_ > 0.0) {
                // Time per sample, measured: what makes one lane's samples dearer than
                // another's (precision, the MRI layer, empty space) for the band sizes.
                const double ns =
                    std::chrono::duration<double, std::nano>(Clock::now() - t0).count() /
                    served_samples_;
                const auto average = [ns](double& a) { a = a > 0.0 ? 0.7 * a + 0.3 * ns : ns; };
                average(ns_per_sample_);
                average(recent_[lane].ns_per_sample);
            }
        }
    }
    backend.reset();  // destroys GL objects while the context is still current
}

void RenderService::post(Job job, const void* lane, double cost, double frame_samples) {
    {
        std::lock_guard lock(mutex_);
        if (stopping_)
            return;
        if (!lane) {
            own_jobs_.push_back(std::move(job));
        } else {
            Lane& l = lanes_[lane];
            const double start = std::max(virtual_time_, l.last_finish);
            l.last_finish = start + cost;
            // Sparse: nothing of this lane queued or rendering now, nor for the last second (a
            // client that keeps several frames in flight finds its queue empty now and then).
            const auto now = Clock::now();
            Recent& r = recent_[lane];
            const bool busy = !l.jobs.empty() || serving_lane_ == lane;
            if (busy)
                r.busy = now;
            const bool sparse = !busy && now - r.busy > std::chrono::seconds(1);
            l.jobs.push_back({start, std::move(job), sparse});
            ++queued_;
            r.posted = now;
            if (frame_samples > 0.0)
                r.frame_samples = frame_samples;
            // Forget lanes that have asked for nothing for a while.
            for (auto it = recent_.begin(); it != recent_.end();) {
                if (now - it->second.posted > std::chrono::seconds(10) && it->first != lane &&
                    it->first != serving_lane_ && !lanes_.contains(it->first))
                    it = recent_.erase(it);
                else
                    ++it;
            }
        }
    }
    cv_.notify_one();
}

double RenderService::sparse_credit() const {
    const double budget = tile_samples_.load();
    return budget > 0.0 ? budget : 32e6;
}

double RenderService::band_budget(const void* lane, double expected_ns) const {
    const double budget = tile_samples_.load();
    if (budget <= 0.0)
        return 0.0;
    std::lock_guard lock(mutex_);
    const auto now = Clock::now();
    const auto own = recent_.find(lane);
    const double own_ns = expected_ns > 0.0 ? expected_ns
                          : own != recent_.end() && own->second.ns_per_sample > 0.0
                              ? own->second.ns_per_sample
                              : ns_per_sample_;
    // The smallest frame of another lane that is asking for frames (it has one queued, or
    // asked or was served in the last second), in time where measured.
    double others_ns = 0.0, others_samples = 0.0;
    bool others = false;
    for (const auto& [l, r] : recent_) {
        if (l == lane || r.frame_samples <= 0.0)
            continue;
        const auto queued = lanes_.find(l);
        const bool asking = now - std::max(r.posted, r.served) <= std::chrono::seconds(1) ||
                            (queued != lanes_.end() && !queued->second.jobs.empty());
        if (!asking)
            continue;
        const double ns = r.ns_per_sample > 0.0 ? r.ns_per_sample : ns_per_sample_;
        if (!others || r.frame_samples * ns < others_ns ||
            (ns <= 0.0 && r.frame_samples < others_samples)) {
            others_ns = r.frame_samples * ns;
            others_samples = r.frame_samples;
        }
        others = true;
    }
    if (!others)
        return budget;
    const double share = own_ns > 0.0 && others_ns > 0.0 ? kBandShare * others_ns / own_ns
                                                         : kBandShare * others_samples;
    return std::clamp(share, budget / 16.0, budget);
}

void RenderService::post_continuation(Job job, const void* lane, double cost, bool sparse) {
    {
        std::lock_guard lock(mutex_);
        if (stopping_)
            return;
        push_front_locked(std::move(job), lane, cost, sparse);
    }
    cv_.notify_one();
}

void RenderService::push_front_locked(Job job, const void* lane, double cost, bool sparse) {
    Lane& l = lanes_[lane];
    // It goes first in its lane, tagged where the lane's next job was; the lane's queued jobs
    // move back by its cost, so their order and spacing stay.
    const double start =
        std::max(virtual_time_, l.jobs.empty() ? l.last_finish : l.jobs.front().start);
    for (Tagged& t : l.jobs)
        t.start += cost;
    l.last_finish = std::max(l.last_finish, start) + cost;
    l.jobs.push_front({start, std::move(job), sparse});
    ++queued_;
}

void RenderService::park(Job job, const void* lane, bool sparse) {
    ++deferred_;
    served_samples_ = 0.0;  // nothing rendered: no time per sample to learn
    std::lock_guard lock(mutex_);
    if (stopping_ || !lane)
        return;  // stopping, or its owner has gone
    parked_.push_back({Clock::now() + kDeferRetry, lane, sparse, std::move(job)});
}

RenderService::Clock::time_point RenderService::requeue_parked_locked(Clock::time_point now) {
    auto next = Clock::time_point::max();
    for (auto it = parked_.begin(); it != parked_.end();) {
        if (it->due <= now) {
            // Its cost was counted when it was first queued.
            push_front_locked(std::move(it->job), it->lane, 0.0, it->sparse);
            it = parked_.erase(it);
        } else {
            next = std::min(next, it->due);
            ++it;
        }
    }
    return next;
}

double RenderService::frame_samples(const Dataset& dataset, const protocol::Scene& scene,
                                    std::optional<protocol::Preset> preset) {
    const protocol::Quality q = preset ? protocol::preset_quality(*preset) : scene.quality;
    const double scale = std::clamp(static_cast<double>(q.resolution_scale),
                                    static_cast<double>(protocol::kMinResolutionScale), 1.0);
    const double w = std::max(1.0, std::floor(scene.viewport.width * scale));
    const double h = std::max(1.0, std::floor(scene.viewport.height * scale));
    double diagonal = 1.0;
    if (dataset.dti) {
        const glm::dvec3 dims(dataset.dti->grid.dims);
        diagonal = std::max(1.0, std::sqrt(glm::dot(dims, dims)));
    }
    return w * h * diagonal * static_cast<double>(q.samples_per_voxel);
}

double RenderService::frame_samples(const Snapshot& state, const FrameSpec& spec) {
    if (!state.dataset)
        return 0.0;
    return frame_samples(*state.dataset, state.scene, spec.preset);
}

void RenderService::load(std::string dataset_id, LoadProgress progress, LoadDone done) {
    store_.acquire(
        dataset_id, progress,
        [link = link_, id = dataset_id, progress,
         done = std::move(done)](std::expected<DatasetLease, protocol::ProtocolError> ds) mutable {
            if (!ds) {
                done(std::unexpected(ds.error()));
                return;
            }
            if (progress)
                progress("upload", 0.0);
            std::lock_guard lock(link->mutex);
            if (!link->service) {
                // The service has stopped (its store outlives it): the load fails.
                done(std::unexpected(
                    error(protocol::ErrorCode::load_failed, "the server is stopping")));
                return;
            }
            link->service->post([id = std::move(id), lease = std::move(*ds),
                                 progress = std::move(progress),
                                 done = std::move(done)](RenderBackend& backend) {
                auto result = [&]() -> std::expected<LoadResult, protocol::ProtocolError> {
                    try {
                        auto bytes = backend.prepare(lease);
                        if (!bytes) {
                            return std::unexpected(
                                error(protocol::ErrorCode::load_failed,
                                      fmt::format("dataset \"{}\": {}", id, bytes.error())));
                        }
                        if (progress)
                            progress("upload", 1.0);
                        return LoadResult{lease, *bytes};
                    } catch (const std::exception& e) {
                        return std::unexpected(
                            error(protocol::ErrorCode::load_failed,
                                  fmt::format("dataset \"{}\": {}", id, e.what())));
                    }
                }();
                done(std::move(result));
            });
        });
}

void RenderService::post_encode(std::function<void()> job) {
    (void)encoders_->post(std::move(job));  // refused once stopping: the frame is dropped
}

std::size_t RenderService::queued_renders() const {
    std::lock_guard lock(mutex_);
    return queued_ + own_jobs_.size() + parked_.size();
}

std::size_t RenderService::queued_encodes() const {
    return encoders_->queued();
}

namespace {

/// Encodes `image` into a complete frame message; runs on an encoder thread.
std::expected<RenderService::FrameResult, protocol::ProtocolError> encode_frame_job(
    std::shared_ptr<const Image> image, protocol::FrameHeader h,
    const RenderService::FrameSpec& spec, RenderService::Clock::time_point arrival,
    bool keep_image) {
    const auto t0 = std::chrono::steady_clock::now();
    std::optional<Image> small;
    if (spec.tier == protocol::Tier::small) {
        small = downsample_half(*image);
        h.width = static_cast<std::uint32_t>(small->width);
        h.height = static_cast<std::uint32_t>(small->height);
    }
    auto bytes = encode_image(small ? *small : *image, spec.encode);
    const double encode_ms = ms_since(t0);
    if (!bytes)
        return std::unexpected(error(protocol::ErrorCode::render_failed, bytes.error()));
    h.encoding = spec.encode.encoding;
    h.lossless = spec.encode.encoding == protocol::Encoding::png;
    h.subsampled = !h.lossless && spec.encode.subsampling == Subsampling::s420;
    h.streamed = spec.streamed;
    h.shared = spec.shared;
    h.tier = spec.tier;
    h.level = spec.level;
    h.request_seq = spec.request_seq;
    h.encode_ms = static_cast<float>(encode_ms);
    h.server_ms = static_cast<float>(ms_since(arrival));
    RenderService::FrameResult r;
    r.message = protocol::encode_frame(h, *bytes);
    h.payload_size = static_cast<std::uint32_t>(bytes->size());
    r.header = h;
    if (keep_image)
        r.image = std::move(image);
    return r;
}

}  // namespace

/// A frame rendered in horizontal bands, one band a turn of the render thread.
struct RenderService::Tiled {
    Snapshot state;
    protocol::Camera camera;
    FrameSpec spec;
    bool keep_image = false;
    double queue_ms = 0.0;
    std::weak_ptr<const void> owner;
    FrameDone done;
    const void* lane = nullptr;
    Image image;
    int band_rows = 1;         // the rows of the band being rendered
    double row_samples = 0.0;  // one row's cost
    int next_row = 0;
    bool sparse = false;    // its first job was sparse
    double rendered = 0.0;  // the samples of the bands rendered
    double band_ns = 0.0;   // the last band's render time per sample
    BackendTimings timings;
};

bool RenderService::render_now(RenderBackend& backend, const Snapshot& requested,
                               const FrameSpec& spec, bool keep_image,
                               std::weak_ptr<const void>& owner, FrameDone& done) {
    const double queue_ms =
        std::chrono::duration<double, std::milli>(Clock::now() - requested.arrival).count();
    Snapshot state = requested;
    protocol::Scene& sc = state.scene;  // our own copy: the preset may replace its quality
    if (spec.preset)
        sc.quality = protocol::preset_quality(*spec.preset);
    const double aspect = static_cast<double>(sc.viewport.width) / sc.viewport.height;
    const protocol::Camera camera =
        sc.camera ? *sc.camera
                  : frame_box(state.dataset->content_lo, state.dataset->content_hi, aspect);
    const void* lane = owner.lock().get();
    // A sparse frame is served before the others' bands anyway: cutting it smaller would only
    // let them in between. It is cut at the configured budget only.
    const double budget = serving_sparse_ ? tile_samples_.load() : band_budget(lane);
    const double samples = frame_samples(*state.dataset, sc);
    if (budget > 0.0 && samples > budget && backend.renders_regions() &&
        sc.quality.resolution_scale >= 1.0f && sc.viewport.height > 1) {
        if (abandon_tiled_) {
            done(std::unexpected(error(protocol::ErrorCode::shutting_down,
                                       "the server is shutting down: this frame was not started")));
            return true;
        }
        auto t = std::make_shared<Tiled>();
        t->state = std::move(state);
        t->camera = camera;
        t->spec = spec;
        t->keep_image = keep_image;
        t->queue_ms = queue_ms;
        t->owner = std::move(owner);
        t->done = std::move(done);
        t->lane = lane;
        const int w = t->state.scene.viewport.width, h = t->state.scene.viewport.height;
        t->row_samples = samples / h;
        t->band_rows = std::clamp(static_cast<int>(std::floor(budget / t->row_samples)), 1, h);
        t->sparse = serving_sparse_;
        t->image.width = w;
        t->image.height = h;
        t->image.rgba.assign(static_cast<std::size_t>(w) * static_cast<std::size_t>(h) * 4, 0);
        ++tiled_frames_;
        render_tile(backend, std::move(t));
        return true;
    }
    served_samples_ = samples;
    BackendTimings t;
    auto img = [&]() -> std::expected<Image, std::string> {
        try {
            return backend.render(state.dataset, sc, camera, t);
        } catch (const std::exception& e) {
            return std::unexpected(std::string(e.what()));
        }
    }();
    if (!img) {
        done(std::unexpected(error(protocol::ErrorCode::render_failed, img.error())));
        return true;
    }
    if (t.deferred)
        return false;
    finish_frame(std::move(*img), t, state, spec, keep_image, queue_ms, std::move(owner),
                 std::move(done));
    return true;
}

void RenderService::render_tile(RenderBackend& backend, std::shared_ptr<Tiled> t) {
    if (t->owner.expired())
        return;  // nobody is waiting for this frame any more
    if (abandon_tiled_) {
        t->done(std::unexpected(
            error(protocol::ErrorCode::shutting_down,
                  fmt::format("the server is shutting down: the frame was abandoned after {} of "
                              "its {} rows",
                              t->next_row, t->image.height))));
        return;
    }
    const int w = t->image.width, h = t->image.height;
    const PixelRegion region{0, t->next_row, w, std::min(t->band_rows, h - t->next_row)};
    BackendTimings bt;
    const auto t0 = Clock::now();
    auto part = [&]() -> std::expected<Image, std::string> {
        try {
            return backend.render_region(t->state.dataset, t->state.scene, t->camera, region, bt);
        } catch (const std::exception& e) {
            return std::unexpected(std::string(e.what()));
        }
    }();
    const double band_ns = std::chrono::duration<double, std::nano>(Clock::now() - t0).count();
    if (part && bt.deferred) {
        const void* lane = t->lane;
        const bool sparse = t->sparse && t->rendered < sparse_credit();
        park([this, t = std::move(t)](RenderBackend& b) mutable { render_tile(b, std::move(t)); },
             lane, sparse);
        return;
    }
    if (part && (part->width != region.width || part->height != region.height))
        part = std::unexpected(fmt::format("a tile came back {}x{}, not {}x{}", part->width,
                                           part->height, region.width, region.height));
    if (!part) {
        t->done(std::unexpected(error(protocol::ErrorCode::render_failed, part.error())));
        return;
    }
    ++tiles_rendered_;
    served_samples_ = t->row_samples * region.height;
    t->rendered += served_samples_;
    const std::size_t row_bytes = static_cast<std::size_t>(w) * 4;
    std::copy(part->rgba.begin(), part->rgba.end(),
              t->image.rgba.begin() +
                  static_cast<std::ptrdiff_t>(static_cast<std::size_t>(region.y) * row_bytes));
    t->timings.render_ms += bt.render_ms;
    t->timings.readback_ms += bt.readback_ms;
    t->next_row += region.height;
    // This band's time per sample, and the next band's expected: rows differ in cost (empty
    // background, then the head), so where the cost per row is rising it is expected to go on
    // rising as fast (at most 4 times per band); where it falls, to stay.
    const double ns = band_ns / std::max(1.0, served_samples_);
    const double rise = t->band_ns > 0.0 ? std::clamp(ns / t->band_ns, 1.0, 4.0) : 1.0;
    t->band_ns = ns;
    if (t->next_row < h) {
        // The next band: the budget now (others may have come or gone), at most twice the
        // rows of this one.
        const double budget = band_budget(t->lane, ns * rise);
        const int rows =
            static_cast<int>(std::floor((budget > 0.0 ? budget : 32e6) / t->row_samples));
        t->band_rows = std::clamp(rows, 1, std::max(1, 2 * region.height));
        const void* lane = t->lane;
        const double cost = t->row_samples * std::min(t->band_rows, h - t->next_row);
        const bool sparse = t->sparse && t->rendered < sparse_credit();
        post_continuation(
            [this, t = std::move(t)](RenderBackend& b) mutable { render_tile(b, std::move(t)); },
            lane, cost, sparse);
        return;
    }
    finish_frame(std::move(t->image), t->timings, t->state, t->spec, t->keep_image, t->queue_ms,
                 std::move(t->owner), std::move(t->done));
}

void RenderService::finish_frame(Image image, const BackendTimings& t, const Snapshot& state,
                                 const FrameSpec& spec, bool keep_image, double queue_ms,
                                 std::weak_ptr<const void> owner, FrameDone done) {
    protocol::FrameHeader h;
    h.state_seq = state.state_seq;
    h.width = static_cast<std::uint32_t>(image.width);
    h.height = static_cast<std::uint32_t>(image.height);
    h.render_ms = static_cast<float>(t.render_ms);
    h.readback_ms = static_cast<float>(t.readback_ms);
    auto shared = std::make_shared<const Image>(std::move(image));
    {
        // Rendered: from now on a new frame of this lane (its requester may ask as soon as
        // this one is encoded) finds nothing of it rendering, so it is sparse.
        std::lock_guard lock(mutex_);
        serving_lane_ = nullptr;
    }
    post_encode([image = std::move(shared), h, spec, arrival = state.arrival, keep_image, queue_ms,
                 version = state.version, owner = std::move(owner),
                 done = std::move(done)]() mutable {
        if (owner.expired())
            return;
        auto r = encode_frame_job(std::move(image), h, spec, arrival, keep_image);
        if (r) {
            r->queue_ms = queue_ms;
            r->version = version;
        }
        done(std::move(r));
    });
}

double RenderService::job_cost(const Snapshot& state, const FrameSpec& spec) const {
    // What the job renders: the frame, or its first band when it is rendered in bands.
    const double samples = frame_samples(state, spec);
    const double budget = tile_samples_.load();
    return budget > 0.0 ? std::min(samples, budget) : samples;
}

void RenderService::render(FrameRequest req, FrameDone done) {
    const void* lane = req.owner.lock().get();
    if (!lane)
        return;  // its owner is gone already
    const double cost = job_cost(req.state, req.spec);
    const double whole = frame_samples(req.state, req.spec);
    post(
        [this, req = std::move(req), done = std::move(done)](RenderBackend& backend) mutable {
            frame_job(backend, std::move(req), std::move(done));
        },
        lane, cost, whole);
}

void RenderService::frame_job(RenderBackend& backend, FrameRequest req, FrameDone done) {
    if (req.owner.expired())
        return;  // nobody is waiting for this frame any more
    if (render_now(backend, req.state, req.spec, req.keep_image, req.owner, done))
        return;
    const void* lane = req.owner.lock().get();
    park([this, req = std::move(req), done = std::move(done)](
             RenderBackend& b) mutable { frame_job(b, std::move(req), std::move(done)); },
         lane, serving_sparse_);
}

void RenderService::Latest::set(Snapshot s, std::optional<Clock::time_point> motion) {
    std::lock_guard lock(mutex_);
    state_ = std::move(s);
    if (motion)
        last_motion_ = *motion;
}

RenderService::Latest::Taken RenderService::Latest::take() const {
    std::lock_guard lock(mutex_);
    return {state_, last_motion_};
}

void RenderService::render_stream(std::shared_ptr<const Latest> latest, StreamLevels levels,
                                  std::weak_ptr<const void> owner, FrameDone done) {
    const void* lane = owner.lock().get();
    if (!lane)
        return;
    const auto newest = latest->take();
    const double cost = job_cost(newest.state, levels.full);
    const double whole = frame_samples(newest.state, levels.full);
    post(
        [this, latest = std::move(latest), levels = std::move(levels), owner = std::move(owner),
         done = std::move(done)](RenderBackend& backend) mutable {
            stream_job(backend, std::move(latest), std::move(levels), std::move(owner),
                       std::move(done));
        },
        lane, cost, whole);
}

void RenderService::stream_job(RenderBackend& backend, std::shared_ptr<const Latest> latest,
                               StreamLevels levels, std::weak_ptr<const void> owner,
                               FrameDone done) {
    if (owner.expired())
        return;
    const auto taken = latest->take();
    if (!taken.state.dataset) {
        done(std::unexpected(error(protocol::ErrorCode::no_dataset, "no dataset loaded")));
        return;
    }
    const bool moving = Clock::now() - taken.last_motion < levels.settle;
    const FrameSpec& spec = moving ? levels.interactive : levels.full;
    if (render_now(backend, taken.state, spec, levels.keep_image || !moving, owner, done))
        return;
    // Tried again with the newest state then.
    const void* lane = owner.lock().get();
    park(
        [this, latest = std::move(latest), levels = std::move(levels), owner = std::move(owner),
         done = std::move(done)](RenderBackend& b) mutable {
            stream_job(b, std::move(latest), std::move(levels), std::move(owner), std::move(done));
        },
        lane, serving_sparse_);
}

void RenderService::encode(std::shared_ptr<const Image> image, protocol::FrameHeader header,
                           FrameSpec spec, Clock::time_point arrival, std::uint64_t version,
                           std::weak_ptr<const void> owner, FrameDone done) {
    post_encode([image = std::move(image), header, spec = std::move(spec), arrival, version,
                 owner = std::move(owner), done = std::move(done)]() mutable {
        if (owner.expired())
            return;
        if (spec.tier == protocol::Tier::full) {
            header.render_ms = 0.0f;  // nothing was rendered for this frame (lossless step)
            header.readback_ms = 0.0f;
        }  // a review tier's frame carries the timings of the render it shares
        auto r = encode_frame_job(std::move(image), header, spec, arrival, false);
        if (r)
            r->version = version;
        done(std::move(r));
    });
}

void RenderService::stop() {
    {
        std::lock_guard lock(link_->mutex);
        link_->service = nullptr;
    }
    std::deque<Job> dropped;
    std::unordered_map<const void*, Lane> dropped_lanes;
    std::vector<Parked> dropped_parked;
    {
        std::lock_guard lock(mutex_);
        stopping_ = true;
        dropped.swap(own_jobs_);
        dropped_lanes.swap(lanes_);
        dropped_parked.swap(parked_);
        queued_ = 0;
    }
    cv_.notify_all();
    if (thread_.joinable() && thread_.get_id() != std::this_thread::get_id()) {
        thread_.join();
    }
    if (encoders_)
        encoders_->stop();  // the queued encodes are dropped
}

RenderService::~RenderService() {
    stop();
}

}  // namespace tc
