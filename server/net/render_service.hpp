#pragma once
// One render thread that owns the rendering backend (and so the GL context): loads and renders
// are queued to it and complete through callbacks invoked on that thread. Nothing thrown by a
// job leaves the thread; it becomes an error result.

#include <condition_variable>
#include <cstdint>
#include <deque>
#include <expected>
#include <functional>
#include <future>
#include <memory>
#include <mutex>
#include <string>
#include <thread>
#include <vector>

#include "core/datasets.hpp"
#include "core/encoder.hpp"
#include "core/image.hpp"
#include "tensorcast/protocol/frame.hpp"
#include "tensorcast/protocol/messages.hpp"
#include "tensorcast/protocol/scene.hpp"

namespace tc {

struct BackendInfo {
    std::string renderer;    // GL_RENDERER, or a description of a non-GL backend
    std::string gl_version;  // GL_VERSION, or empty
    std::string platform;    // how the context was obtained
};

struct BackendTimings {
    double render_ms = 0.0;
    double readback_ms = 0.0;
};

class RenderBackend {
  public:
    virtual ~RenderBackend() = default;
    virtual BackendInfo info() const = 0;
    /// Makes the dataset resident (called on load; render may also call it lazily). Returns
    /// the bytes it holds on the device for it.
    virtual std::expected<std::uint64_t, std::string> prepare(const DatasetLease& dataset) = 0;
    /// Frees what it holds for a dataset that has been released.
    virtual void release(const std::string& /*dataset_id*/) {}
    /// Device bytes held for all datasets.
    virtual std::uint64_t resident_bytes() const { return 0; }
    virtual std::expected<Image, std::string> render(const DatasetLease& dataset,
                                                     const protocol::Scene& scene,
                                                     const protocol::Camera& camera,
                                                     BackendTimings& timings) = 0;
};

/// Runs on the render thread, so a GL backend can create its context there.
using BackendFactory = std::function<std::expected<std::unique_ptr<RenderBackend>, std::string>()>;

/// The reference CPU ray caster as a backend: no GL; for protocol tests.
std::unique_ptr<RenderBackend> make_cpu_reference_backend();

class RenderService {
  public:
    /// Starts the thread and creates the backend on it; fails if the backend cannot be made.
    static std::expected<std::unique_ptr<RenderService>, std::string> start(BackendFactory factory,
                                                                            DatasetStore& store);
    ~RenderService();
    RenderService(const RenderService&) = delete;
    RenderService& operator=(const RenderService&) = delete;

    const BackendInfo& info() const { return info_; }
    DatasetStore& store() { return store_; }

    struct LoadResult {
        DatasetLease dataset;
        std::uint64_t gpu_bytes = 0;
    };
    using LoadDone = std::function<void(std::expected<LoadResult, protocol::ProtocolError>)>;
    using LoadProgress = std::function<void(std::string_view stage, double fraction)>;
    /// The store loads the dataset on its loader thread (reporting to `progress`, which may be
    /// empty), then the render thread makes it resident ("upload") and calls `done`.
    void load(std::string dataset_id, LoadProgress progress, LoadDone done);

    struct FrameRequest {
        std::shared_ptr<const Dataset> dataset;
        protocol::Scene scene;
        std::uint64_t state_seq = 0;
        std::uint64_t request_seq = 0;
        std::uint64_t frame_number = 0;
        EncodeOptions encode;
        /// When this has expired (the requesting connection is gone) the job is skipped.
        std::weak_ptr<const void> owner;
    };
    /// `done` receives the complete binary frame message (header + encoded image). Every job
    /// calls `done` exactly once, unless its owner expired first or the service stopped.
    using FrameDone =
        std::function<void(std::expected<std::vector<std::uint8_t>, protocol::ProtocolError>)>;
    void render(FrameRequest request, FrameDone done);

    /// Stops the thread; queued jobs are dropped (their callbacks are never called).
    void stop();

  private:
    explicit RenderService(DatasetStore& store) : store_(store) {}
    void run(BackendFactory factory, std::promise<std::string>& ready);
    /// Store callbacks (loader thread, lease ends) reach the service through this; stop()
    /// clears it, so a callback never touches a service that is gone.
    struct Link {
        std::mutex mutex;
        RenderService* service = nullptr;
    };
    std::shared_ptr<Link> link_ = std::make_shared<Link>();
    void post(std::function<void(RenderBackend&)> job);

    DatasetStore& store_;
    BackendInfo info_;
    std::mutex mutex_;
    std::condition_variable cv_;
    std::deque<std::function<void(RenderBackend&)>> jobs_;
    bool stopping_ = false;
    std::thread thread_;
};

}  // namespace tc
