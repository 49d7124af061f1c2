// The worker queue (server/core/work_queue.hpp) behind the encoder pool, the dataset loader and
// the bookmark store: order, threads, throwing jobs, stop with and without draining, the idle
// chore, the exit step, and a queue destroyed from one of its own jobs.
#include <gtest/gtest.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <future>
#include <latch>
#include <memory>
#include <mutex>
#include <stdexcept>
#include <thread>
#include <vector>

#include "core/work_queue.hpp"

namespace tc {
namespace {

using namespace std::chrono_literals;

WorkQueue::Options one_thread(bool drain = false) {
    WorkQueue::Options o;
    o.name = "test";
    o.drain_on_stop = drain;
    return o;
}

TEST(WorkQueue, OneWorkerRunsTheJobsInTheOrderPosted) {
    std::vector<int> ran;
    std::promise<void> done;
    {
        WorkQueue q(one_thread());
        for (int i = 0; i < 100; ++i)
            ASSERT_TRUE(q.post([&ran, i] { ran.push_back(i); }));
        q.post([&done] { done.set_value(); });
        ASSERT_EQ(done.get_future().wait_for(10s), std::future_status::ready);
    }
    ASSERT_EQ(ran.size(), 100u);
    for (int i = 0; i < 100; ++i)
        EXPECT_EQ(ran[static_cast<std::size_t>(i)], i);
}

TEST(WorkQueue, SeveralWorkersRunJobsAtTheSameTime) {
    WorkQueue::Options o = one_thread();
    o.threads = 3;
    WorkQueue q(std::move(o));
    // Three jobs that each wait for all three to have started: done only if three run at once.
    std::latch all_started(3);
    std::atomic<int> finished{0};
    for (int i = 0; i < 3; ++i) {
        q.post([&] {
            all_started.arrive_and_wait();
            ++finished;
        });
    }
    const auto deadline = std::chrono::steady_clock::now() + 10s;
    while (finished < 3 && std::chrono::steady_clock::now() < deadline)
        std::this_thread::sleep_for(1ms);
    EXPECT_EQ(finished.load(), 3);
}

TEST(WorkQueue, AJobThatThrowsDoesNotEndItsWorker) {
    WorkQueue q(one_thread());
    std::promise<void> after;
    q.post([] { throw std::runtime_error("a failing job"); });
    q.post([] { throw 42; });
    q.post([&after] { after.set_value(); });
    EXPECT_EQ(after.get_future().wait_for(10s), std::future_status::ready);
}

TEST(WorkQueue, StopDropsTheQueuedJobsOrDrainsThemAndRefusesNewOnes) {
    for (const bool drain : {false, true}) {
        SCOPED_TRACE(drain ? "drain_on_stop" : "drop");
        std::atomic<int> ran{0};
        auto captured = std::make_shared<int>(0);
        std::weak_ptr<int> watch = captured;
        WorkQueue q(one_thread(drain));
        std::promise<void> release;
        auto gate = release.get_future().share();
        std::promise<void> blocking;
        q.post([gate, &blocking] {
            blocking.set_value();
            gate.wait();
        });
        blocking.get_future().wait();  // the worker is busy: the next jobs stay queued
        for (int i = 0; i < 5; ++i)
            q.post([&ran, captured] { ++ran; });
        captured.reset();
        EXPECT_EQ(q.queued(), 5u);
        EXPECT_FALSE(q.on_worker_thread());
        std::thread stopper([&q] { q.stop(); });
        // Until stop has begun (a post is refused); the no-op jobs posted meanwhile count for
        // nothing either way.
        while (q.post([] {}))
            std::this_thread::sleep_for(1ms);
        release.set_value();
        stopper.join();
        EXPECT_EQ(ran.load(), drain ? 5 : 0);
        EXPECT_TRUE(watch.expired()) << "a dropped job is destroyed at stop";
        EXPECT_FALSE(q.post([&ran] { ++ran; }));
        EXPECT_EQ(q.queued(), 0u);
        q.stop();  // again: nothing happens
    }
}

TEST(WorkQueue, TheIdleChoreRunsWhenNoJobComesForItsPeriod) {
    std::atomic<int> idle{0};
    WorkQueue::Options o = one_thread();
    o.idle_period = 10ms;
    o.on_idle = [&idle] { ++idle; };
    WorkQueue q(std::move(o));
    const auto deadline = std::chrono::steady_clock::now() + 10s;
    while (idle < 3 && std::chrono::steady_clock::now() < deadline)
        std::this_thread::sleep_for(1ms);
    EXPECT_GE(idle.load(), 3);
}

TEST(WorkQueue, TheExitStepRunsOnEveryWorkerAfterItsLastJob) {
    std::mutex m;
    std::vector<std::thread::id> exited;
    std::atomic<int> jobs{0};
    {
        WorkQueue::Options o = one_thread(/*drain=*/true);
        o.threads = 2;
        o.on_exit = [&] {
            std::lock_guard lock(m);
            exited.push_back(std::this_thread::get_id());
            EXPECT_EQ(jobs.load(), 10) << "after every queued job";
        };
        WorkQueue q(std::move(o));
        for (int i = 0; i < 10; ++i)
            q.post([&jobs] { ++jobs; });
    }
    ASSERT_EQ(exited.size(), 2u);
    EXPECT_NE(exited[0], exited[1]);
    EXPECT_EQ(std::ranges::count(exited, std::this_thread::get_id()), 0);
}

TEST(WorkQueue, KnowsItsOwnWorkers) {
    WorkQueue q(one_thread());
    EXPECT_FALSE(q.on_worker_thread());
    std::promise<bool> inside;
    q.post([&] { inside.set_value(q.on_worker_thread()); });
    EXPECT_TRUE(inside.get_future().get());
}

TEST(WorkQueue, MayBeDestroyedFromOneOfItsOwnJobs) {
    // The last owner lets go inside a job (a callback that held the last reference): that
    // worker cannot join itself; it finishes its job and its exit step on its own.
    std::promise<void> exited;
    std::atomic<bool> job_went_on{false};
    auto* q = new WorkQueue([&] {
        WorkQueue::Options o = one_thread();
        o.on_exit = [&exited] { exited.set_value(); };
        return o;
    }());
    q->post([q, &job_went_on] {
        delete q;
        job_went_on = true;  // the job goes on after the queue is gone
    });
    ASSERT_EQ(exited.get_future().wait_for(10s), std::future_status::ready);
    EXPECT_TRUE(job_went_on.load());
}

}  // namespace
}  // namespace tc
