#include "core/work_queue.hpp"

#include <algorithm>
#include <condition_variable>
#include <deque>
#include <mutex>
#include <thread>
#include <vector>

#include "core/log.hpp"

namespace tc {

struct WorkQueue::State {
    Options options;
    mutable std::mutex mutex;
    std::condition_variable wake;
    std::deque<Job> jobs;
    bool stopping = false;
    std::vector<std::thread> threads;  // until stop() takes them to join
    std::vector<std::thread::id> ids;  // the workers', for good

    void run_guarded(const Job& job, const char* what) {
        try {
            job();
        } catch (const std::exception& e) {
            log_error("{} thread: {} failed: {}", options.name, what, e.what());
        } catch (...) {
            log_error("{} thread: {} failed with an unknown exception", options.name, what);
        }
    }

    void work() {
        for (;;) {
            Job job;
            bool idle = false;
            {
                std::unique_lock lock(mutex);
                const auto ready = [&] { return stopping || !jobs.empty(); };
                if (options.idle_period.count() > 0 && options.on_idle)
                    idle = !wake.wait_for(lock, options.idle_period, ready);
                else
                    wake.wait(lock, ready);
                if (stopping && (jobs.empty() || !options.drain_on_stop))
                    break;
                if (!jobs.empty()) {
                    job = std::move(jobs.front());
                    jobs.pop_front();
                    idle = false;
                }
            }
            if (job)
                run_guarded(job, "a job");
            else if (idle)
                run_guarded(options.on_idle, "the idle chore");
        }
        if (options.on_exit)
            run_guarded(options.on_exit, "the exit step");
    }
};

WorkQueue::WorkQueue(Options options) : state_(std::make_shared<State>()) {
    state_->options = std::move(options);
    const unsigned n = std::max(1u, state_->options.threads);
    std::lock_guard lock(state_->mutex);  // the workers read `threads` (on_worker_thread)
    for (unsigned i = 0; i < n; ++i) {
        state_->threads.emplace_back([s = state_] { s->work(); });
        state_->ids.push_back(state_->threads.back().get_id());
    }
}

WorkQueue::~WorkQueue() {
    stop();
}

bool WorkQueue::post(Job job) {
    {
        std::lock_guard lock(state_->mutex);
        if (state_->stopping)
            return false;
        state_->jobs.push_back(std::move(job));
    }
    state_->wake.notify_one();
    return true;
}

void WorkQueue::stop() {
    std::deque<Job> dropped;
    std::vector<std::thread> threads;
    {
        std::lock_guard lock(state_->mutex);
        if (!state_->stopping) {
            state_->stopping = true;
            if (!state_->options.drain_on_stop)
                dropped.swap(state_->jobs);
        }
        threads.swap(state_->threads);
    }
    state_->wake.notify_all();
    const auto me = std::this_thread::get_id();
    for (auto& t : threads) {
        if (t.get_id() == me)
            t.detach();  // stopped from one of its own jobs: it ends on its own, holding state_
        else if (t.joinable())
            t.join();
    }
    dropped.clear();  // after the workers: a dropped job's captures may post elsewhere
}

std::size_t WorkQueue::queued() const {
    std::lock_guard lock(state_->mutex);
    return state_->jobs.size();
}

bool WorkQueue::on_worker_thread() const {
    std::lock_guard lock(state_->mutex);
    return std::ranges::find(state_->ids, std::this_thread::get_id()) != state_->ids.end();
}

}  // namespace tc
