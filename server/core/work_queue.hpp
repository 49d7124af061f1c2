#pragma once
// Worker threads that run posted jobs in order: the encoder pool (render/render_service.cpp),
// the dataset loader (data/datasets.cpp) and the bookmark store's database thread
// (net/bookmarks.cpp). The render thread keeps its own queue: it serves connections by fair
// queuing, not in order.
//
// Nothing a job throws ends its thread (it is logged). The queue may be destroyed, or stopped,
// from one of its own jobs: that worker then finishes on its own and the queue's state lives
// until it has (no thread joins itself).

#include <chrono>
#include <cstddef>
#include <functional>
#include <memory>
#include <string>

namespace tc {

class WorkQueue {
  public:
    using Job = std::function<void()>;

    struct Options {
        /// For the log ("encoder", "dataset loader", ...).
        std::string name = "worker";
        unsigned threads = 1;
        /// At stop: the jobs already queued run first (true), or are dropped without running
        /// (false: destroyed outside the queue's lock, after the workers have ended).
        bool drain_on_stop = false;
        /// Runs on a worker when no job has come for `idle_period` (a periodic chore); and
        /// `on_exit` on each worker after its last job. Either may be empty.
        std::chrono::milliseconds idle_period{0};
        Job on_idle;
        Job on_exit;
    };

    explicit WorkQueue(Options options);
    /// stop(): joins the workers, except one that is destroying the queue from a job.
    ~WorkQueue();
    WorkQueue(const WorkQueue&) = delete;
    WorkQueue& operator=(const WorkQueue&) = delete;

    /// Queues a job; false (and the job is not run) once stopping.
    bool post(Job job);
    /// No more jobs are taken; the workers end after the queued jobs (drain_on_stop) or at
    /// once, and are joined. Idempotent; safe from a job (that worker is not joined).
    void stop();
    /// Jobs queued and not yet started.
    std::size_t queued() const;
    /// Whether the calling thread is one of the workers.
    bool on_worker_thread() const;

  private:
    struct State;
    std::shared_ptr<State> state_;
};

}  // namespace tc
