#include "net/render_service.hpp"

#include <fmt/format.h>
#include <chrono>

#include "core/camera.hpp"
#include "core/cpu_raycast.hpp"
#include "core/log.hpp"

namespace tc {
namespace {

class CpuReferenceBackend final : public RenderBackend {
  public:
    BackendInfo info() const override {
        return {"tensorcast CPU reference ray caster (double precision)", "", "cpu"};
    }
    std::expected<std::uint64_t, std::string> prepare(const DatasetLease&) override { return 0; }
    std::expected<Image, std::string> render(const DatasetLease& dataset,
                                             const protocol::Scene& scene,
                                             const protocol::Camera& camera,
                                             BackendTimings& timings) override {
        const auto t0 = std::chrono::steady_clock::now();
        Image img = render_reference(*dataset->dti, scene, camera);
        timings.render_ms =
            std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0)
                .count();
        timings.readback_ms = 0.0;
        return img;
    }
};

double ms_since(std::chrono::steady_clock::time_point t0) {
    return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
}

protocol::ProtocolError error(protocol::ErrorCode code, std::string message) {
    return {code, std::move(message), std::nullopt, {}};
}

}  // namespace

std::unique_ptr<RenderBackend> make_cpu_reference_backend() {
    return std::make_unique<CpuReferenceBackend>();
}

std::expected<std::unique_ptr<RenderService>, std::string> RenderService::start(
    BackendFactory factory, DatasetStore& store) {
    std::unique_ptr<RenderService> svc(new RenderService(store));
    std::promise<std::string> ready;
    auto started = ready.get_future();
    RenderService* self = svc.get();
    svc->thread_ = std::thread(
        [self, f = std::move(factory), &ready]() mutable { self->run(std::move(f), ready); });
    std::string failure = started.get();
    if (!failure.empty()) {
        svc->thread_.join();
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
        std::function<void(RenderBackend&)> job;
        {
            std::unique_lock lock(mutex_);
            cv_.wait(lock, [&] { return stopping_ || !jobs_.empty(); });
            if (stopping_)
                break;
            job = std::move(jobs_.front());
            jobs_.pop_front();
        }
        try {
            job(*backend);
        } catch (const std::exception& e) {
            log_error("render thread: a job failed: {}", e.what());
        } catch (...) {
            log_error("render thread: a job failed with an unknown exception");
        }
    }
    backend.reset();  // destroys GL objects while the context is still current
}

void RenderService::post(std::function<void(RenderBackend&)> job) {
    {
        std::lock_guard lock(mutex_);
        if (stopping_)
            return;
        jobs_.push_back(std::move(job));
    }
    cv_.notify_one();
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

namespace {

std::expected<std::vector<std::uint8_t>, protocol::ProtocolError> render_frame(
    RenderBackend& backend, const RenderService::FrameRequest& req) {
    const auto& sc = req.scene;
    const double aspect = static_cast<double>(sc.viewport.width) / sc.viewport.height;
    const protocol::Camera camera =
        sc.camera ? *sc.camera
                  : frame_box(req.dataset->content_lo, req.dataset->content_hi, aspect);
    BackendTimings t;
    auto img = backend.render(req.dataset, sc, camera, t);
    if (!img)
        return std::unexpected(error(protocol::ErrorCode::render_failed, img.error()));
    const auto t0 = std::chrono::steady_clock::now();
    auto bytes = encode_image(*img, req.encode);
    const double encode_ms = ms_since(t0);
    if (!bytes)
        return std::unexpected(error(protocol::ErrorCode::render_failed, bytes.error()));
    protocol::FrameHeader h;
    h.frame_number = req.frame_number;
    h.state_seq = req.state_seq;
    h.request_seq = req.request_seq;
    h.width = static_cast<std::uint32_t>(img->width);
    h.height = static_cast<std::uint32_t>(img->height);
    h.encoding = req.encode.encoding;
    h.lossless = req.encode.encoding == protocol::Encoding::png;
    h.render_ms = static_cast<float>(t.render_ms);
    h.readback_ms = static_cast<float>(t.readback_ms);
    h.encode_ms = static_cast<float>(encode_ms);
    return protocol::encode_frame(h, *bytes);
}

}  // namespace

void RenderService::render(FrameRequest req, FrameDone done) {
    post([req = std::move(req), done = std::move(done)](RenderBackend& backend) {
        if (req.owner.expired())
            return;  // nobody is waiting for this frame any more
        auto result = [&]() -> std::expected<std::vector<std::uint8_t>, protocol::ProtocolError> {
            try {
                return render_frame(backend, req);
            } catch (const std::exception& e) {
                return std::unexpected(error(protocol::ErrorCode::render_failed, e.what()));
            }
        }();
        done(std::move(result));
    });
}

void RenderService::stop() {
    {
        std::lock_guard lock(link_->mutex);
        link_->service = nullptr;
    }
    std::deque<std::function<void(RenderBackend&)>> dropped;
    {
        std::lock_guard lock(mutex_);
        stopping_ = true;
        dropped.swap(jobs_);
    }
    cv_.notify_all();
    if (thread_.joinable() && thread_.get_id() != std::this_thread::get_id()) {
        thread_.join();
    }
}

RenderService::~RenderService() {
    stop();
}

}  // namespace tc
