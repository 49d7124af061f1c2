#pragma once
// One render thread that owns the rendering backend (and so the GL context), and a pool of
// encoder threads: loads and renders are queued to the render thread, which hands each image
// to the pool and goes on with the next render, so rendering frame N+1 overlaps encoding
// frame N. Callbacks run on the render thread (loads) or an encoder thread (frames). Nothing
// thrown by a job leaves its thread; it becomes an error result.

#include <atomic>
#include <chrono>
#include <condition_variable>
#include <cstdint>
#include <deque>
#include <expected>
#include <functional>
#include <future>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <thread>
#include <unordered_map>
#include <vector>

#include "codec/encoder.hpp"
#include "codec/image.hpp"
#include "core/work_queue.hpp"
#include "data/datasets.hpp"
#include "render/backend.hpp"
#include "tensorcast/protocol/frame.hpp"
#include "tensorcast/protocol/messages.hpp"
#include "tensorcast/protocol/scene.hpp"

namespace tc {

class RenderService {
  public:
    /// Starts the thread and creates the backend on it; fails if the backend cannot be made.
    /// `encoder_threads` encode frames (0: one per core beyond the render thread, at least 1).
    static std::expected<std::unique_ptr<RenderService>, std::string> start(
        BackendFactory factory, DatasetStore& store, unsigned encoder_threads = 0);
    ~RenderService();
    RenderService(const RenderService&) = delete;
    RenderService& operator=(const RenderService&) = delete;

    const BackendInfo& info() const { return info_; }

    struct LoadResult {
        DatasetLease dataset;
        std::uint64_t gpu_bytes = 0;
    };
    using LoadDone = std::function<void(std::expected<LoadResult, protocol::ProtocolError>)>;
    using LoadProgress = std::function<void(std::string_view stage, double fraction)>;
    /// The store loads the dataset on its loader thread (reporting to `progress`, which may be
    /// empty), then the render thread makes it resident ("upload") and calls `done`.
    void load(std::string dataset_id, LoadProgress progress, LoadDone done);

    using Clock = std::chrono::steady_clock;

    /// The state a frame shows.
    struct Snapshot {
        std::shared_ptr<const Dataset> dataset;
        protocol::Scene scene;
        std::uint64_t state_seq = 0;
        /// When the newest input this state contains arrived (for server_ms).
        Clock::time_point arrival{};
        /// The connection's own count of changes to what it shows (updates, loads, stream
        /// starts): tells a stream which state a finished frame shows.
        std::uint64_t version = 0;
    };

    /// How a frame is made: the ladder step, the quality preset it forces (if any) and the
    /// encoding.
    struct FrameSpec {
        protocol::Level level = protocol::Level::full;
        std::optional<protocol::Preset> preset;  // replaces the scene's quality knobs
        EncodeOptions encode;
        bool streamed = false;
        std::uint64_t request_seq = 0;
        /// A review session's frame (header flag): its tier says how it is derived from the
        /// render: `small` encodes the pixels downsampled by 2 (downsample_half).
        bool shared = false;
        protocol::Tier tier = protocol::Tier::full;
    };

    struct FrameResult {
        /// Header + encoded image, ready to send; the frame number is set when it is sent.
        std::vector<std::uint8_t> message;
        protocol::FrameHeader header;
        double queue_ms = 0.0;      // from arrival to the start of rendering
        std::uint64_t version = 0;  // Snapshot::version of the state shown
        /// The rendered pixels, kept when the request asked (to encode them again, lossless).
        std::shared_ptr<const Image> image;
    };
    /// Every job calls `done` exactly once (on an encoder thread), unless its owner expired
    /// first or the service stopped.
    using FrameDone = std::function<void(std::expected<FrameResult, protocol::ProtocolError>)>;

    struct FrameRequest {
        Snapshot state;
        FrameSpec spec;
        bool keep_image = false;
        /// When this has expired (the requesting connection is gone) the job is skipped.
        std::weak_ptr<const void> owner;
    };
    /// Renders `state` as `spec` says.
    void render(FrameRequest request, FrameDone done);

    /// The newest state of a stream, written by its connection and read by the render thread
    /// when a stream frame starts, so a frame that waited in the queue still shows the newest
    /// state, and the level is chosen then: interactive while updates arrive, full once
    /// `settle` has passed since the last one.
    class Latest {
      public:
        void set(Snapshot s, std::optional<Clock::time_point> motion);
        struct Taken {
            Snapshot state;
            Clock::time_point last_motion{};
        };
        Taken take() const;

      private:
        mutable std::mutex mutex_;
        Snapshot state_;
        Clock::time_point last_motion_{};
    };
    struct StreamLevels {
        FrameSpec interactive;  // its preset and encoding
        FrameSpec full;
        std::chrono::milliseconds settle{150};
        /// Keep the pixels of every frame (not only full ones), to encode them again (tiers).
        bool keep_image = false;
    };
    /// A stream frame: at its start, takes the newest state from `latest` and renders it at
    /// `levels.interactive` when the last motion is more recent than `levels.settle`, else at
    /// `levels.full` (keeping the image for a lossless encode).
    void render_stream(std::shared_ptr<const Latest> latest, StreamLevels levels,
                       std::weak_ptr<const void> owner, FrameDone done);

    /// Encodes pixels already rendered (the lossless step of a still stream); `header` gives
    /// what the frame shows.
    void encode(std::shared_ptr<const Image> image, protocol::FrameHeader header, FrameSpec spec,
                Clock::time_point arrival, std::uint64_t version, std::weak_ptr<const void> owner,
                FrameDone done);

    /// Device bytes the backend holds (updated after every job on the render thread).
    std::uint64_t gpu_bytes() const { return gpu_bytes_.load(); }
    /// Jobs waiting for the render thread and for the encoders.
    std::size_t queued_renders() const;
    std::size_t queued_encodes() const;

    /// Stops the threads; queued jobs are dropped (their callbacks are never called).
    void stop();

    // ---- scheduling (docs/security.md, "Sharing the render thread") ----------------------------
    //
    // The render thread serves its queue fairly by cost: jobs are kept per owner (a connection, a
    // review session) and served by start-time fair queuing over their ray samples (each job is
    // tagged max(virtual time, its owner's last finish tag) and costs its samples; the job with
    // the smallest tag goes next). Owners that keep many frames queued share the thread equally
    // by cost. An owner with nothing queued and nothing rendering when it asks, nor when it
    // asked in the last second (a client that waits for each frame), is "sparse". Sparse jobs go
    // before the others (fq_codel's new flows), by their own fair queuing, so such a client
    // waits for the band being rendered, not behind everyone's queue. Only the first tile budget
    // of a frame is sparse, and while other jobs wait sparse ones get at most kSparseShare of
    // the render time (over about a second), so they cannot starve the others. The virtual time
    // moves with the others' jobs only. Loads' uploads and releases go first.
    //
    // Tiles: a frame is rendered in horizontal bands, each band one job, when its cost is over
    // the tile budget, or, while other owners are asking for frames (one queued, or asked or
    // served in the last second), over half of the smallest of their frames (in estimated
    // time: each owner's measured time per sample). So another connection waits for at most
    // about half of its own frame. Bands are at least 1/16 of the budget, and a band has at
    // most twice the rows of the band before it (the first rows are often empty background, and
    // cheap). A band's time per sample is expected to be the last band's, times the last rise
    // (1 to 4): where the rays enter the head each row costs more than the one before.

    /// A frame's cost, known before rendering: the ray samples it may take at most, i.e. the
    /// pixels rendered (the viewport at the quality's resolution scale) times the samples along
    /// the tensor grid's diagonal (samples_per_voxel per voxel), with the quality `spec.preset`
    /// forces if any.
    static double frame_samples(const Snapshot& state, const FrameSpec& spec);
    static double frame_samples(const Dataset& dataset, const protocol::Scene& scene,
                                std::optional<protocol::Preset> preset = std::nullopt);
    /// The tile budget (samples); 0 renders every frame whole.
    void set_tile_samples(double samples) { tile_samples_ = samples; }
    double tile_samples() const { return tile_samples_; }
    /// From now on a frame in tiles stops at its next tile and fails with `shutting_down`, and
    /// none starts (for a shutdown that must not wait behind a long frame).
    void abandon_tiled_frames() { abandon_tiled_ = true; }
    /// Tiled frames are rendered again (a service that outlives its server: tests).
    void resume_tiled_frames() { abandon_tiled_ = false; }
    /// Frames rendered in tiles, and tiles rendered, since start.
    std::uint64_t tiled_frames() const { return tiled_frames_.load(); }
    std::uint64_t tiles_rendered() const { return tiles_rendered_.load(); }
    /// Times a frame was deferred by the backend (a shader variant being prepared) and parked.
    std::uint64_t deferred_frames() const { return deferred_.load(); }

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
    using Job = std::function<void(RenderBackend&)>;
    /// Queues a job costing `cost` samples in `lane`'s queue (null: the service's own jobs,
    /// served first).
    /// `frame_samples` (when > 0) is the whole frame's cost, remembered for the tile sizes of
    /// other lanes' frames.
    void post(Job job, const void* lane = nullptr, double cost = 0.0, double frame_samples = 0.0);
    /// Queues the next part of a job at the front of its lane's queue, tagged as a new job of
    /// that lane (so the other lanes' jobs with earlier tags go first); `sparse`: it stays in the
    /// sparse class.
    void post_continuation(Job job, const void* lane, double cost, bool sparse);
    /// On the render thread: the samples a band of a frame of `lane` may cost now (see
    /// "Tiles" above).
    /// `own_ns` > 0: the time per sample to expect of this lane's next band (else its average).
    double band_budget(const void* lane, double own_ns = 0.0) const;
    /// How much of a frame is sparse (its first bands), in samples.
    double sparse_credit() const;
    /// The samples a frame job renders (the frame, or its first band).
    double job_cost(const Snapshot& state, const FrameSpec& spec) const;
    struct Tiled;
    void render_tile(RenderBackend& backend, std::shared_ptr<Tiled> t);
    void finish_frame(Image image, const BackendTimings& timings, const Snapshot& state,
                      const FrameSpec& spec, bool keep_image, double queue_ms,
                      std::weak_ptr<const void> owner, FrameDone done);
    void post_encode(std::function<void()> job);
    /// On the render thread: renders (or starts the frame's bands), then queues the encoding.
    /// False when the backend deferred the frame: `owner` and `done` are left as they were, for
    /// the caller to park its job.
    bool render_now(RenderBackend& backend, const Snapshot& state, const FrameSpec& spec,
                    bool keep_image, std::weak_ptr<const void>& owner, FrameDone& done);
    void frame_job(RenderBackend& backend, FrameRequest request, FrameDone done);
    void stream_job(RenderBackend& backend, std::shared_ptr<const Latest> latest,
                    StreamLevels levels, std::weak_ptr<const void> owner, FrameDone done);
    /// On the render thread: a job whose frame the backend deferred goes back to the front of
    /// `lane`'s queue after kDeferRetry (its other jobs keep their places; others' jobs are
    /// served meanwhile).
    void park(Job job, const void* lane, bool sparse);
    /// With mutex_ held: moves the parked jobs that are due back into their lanes; returns the
    /// earliest time one is due of those left (max() when none).
    Clock::time_point requeue_parked_locked(Clock::time_point now);
    void push_front_locked(Job job, const void* lane, double cost, bool sparse);

    DatasetStore& store_;
    BackendInfo info_;
    mutable std::mutex mutex_;
    std::condition_variable cv_;
    std::deque<Job> own_jobs_;  // uploads, releases: before any frame
    struct Tagged {
        double start = 0.0;  // start tag (virtual time)
        Job job;
        bool sparse = false;  // in the class served first
    };
    struct Lane {
        std::deque<Tagged> jobs;
        double last_finish = 0.0;  // the finish tag of its last job queued
    };
    std::unordered_map<const void*, Lane> lanes_;
    /// What each lane asked for lately, and how fast its jobs rendered (for band sizes).
    struct Recent {
        Clock::time_point posted{};
        double frame_samples = 0.0;  // its last frame's cost
        double ns_per_sample = 0.0;  // measured (moving average); 0: not yet
        Clock::time_point busy{};    // when it last asked with a job queued or rendering
        Clock::time_point served{};  // when a job of it last finished rendering
    };
    std::unordered_map<const void*, Recent> recent_;
    double ns_per_sample_ = 0.0;  // over all lanes' jobs (moving average)
    /// The most of the render time that sparse jobs take while other jobs wait.
    static constexpr double kSparseShare = 0.75;
    /// A band's target while others ask for frames: this share of the smallest of their frames.
    static constexpr double kBandShare = 0.5;
    double all_ms_ = 0.0, sparse_ms_ = 0.0;  // render time lately (decaying over ~1 s)
    Clock::time_point accounted_{};
    const void* serving_lane_ = nullptr;  // the lane whose job is rendering
    // Render thread only: the job being rendered.
    bool serving_sparse_ = false;
    double served_samples_ = 0.0;  // set by the frame job: the samples it rendered
    double virtual_time_ = 0.0;    // the start tag of the job last taken
    std::size_t queued_ = 0;       // frame jobs in lanes_
    struct Parked {
        Clock::time_point due;
        const void* lane = nullptr;
        bool sparse = false;
        Job job;
    };
    std::vector<Parked> parked_;  // deferred frames' jobs, waiting to be tried again
    static constexpr std::chrono::milliseconds kDeferRetry{20};
    std::atomic<std::uint64_t> deferred_{0};
    bool stopping_ = false;
    std::atomic<double> tile_samples_{32e6};
    std::atomic<bool> abandon_tiled_{false};
    std::atomic<std::uint64_t> tiled_frames_{0};
    std::atomic<std::uint64_t> tiles_rendered_{0};
    std::thread thread_;
    std::atomic<std::uint64_t> gpu_bytes_{0};

    std::unique_ptr<WorkQueue> encoders_;  // the encoder pool
};

}  // namespace tc
