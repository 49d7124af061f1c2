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
    /// Makes the dataset resident (called on load; render may also call it lazily).
    virtual std::expected<void, std::string> prepare(const Dataset& dataset) = 0;
    virtual std::expected<Image, std::string> render(const Dataset& dataset,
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

    using LoadDone =
        std::function<void(std::expected<std::shared_ptr<const Dataset>, protocol::ProtocolError>)>;
    void load(std::string dataset_id, LoadDone done);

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
