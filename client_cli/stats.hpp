#pragma once
// Statistics for drive's status line and bench's report: percentiles, motion-to-photon latency
// from the frames' echoed state seq, and a frame rate over a sliding window.

#include <chrono>
#include <cstdint>
#include <deque>
#include <optional>
#include <utility>
#include <vector>

#include <nlohmann/json.hpp>

namespace tc::cli {

/// Nearest-rank percentile, p in [0, 100]: the smallest value with at least p % of the values
/// at or below it (p = 0: the minimum). NaN for no values. Monotonic in p.
double percentile(std::vector<double> values, double p);

struct Summary {
    std::size_t count = 0;
    double min = 0.0, mean = 0.0, p50 = 0.0, p95 = 0.0, p99 = 0.0, max = 0.0;
};
/// All zero for no values.
Summary summarize(const std::vector<double>& values);
nlohmann::json to_json(const Summary& s);

/// Motion-to-photon latency: the time from sending update seq S to receiving the first frame
/// whose state seq is S or later (a frame shows the newest state: it completes every update up
/// to its state seq at once).
class LatencyTracker {
  public:
    using Clock = std::chrono::steady_clock;
    /// An update with this seq was sent at t (seqs increase).
    void sent(std::uint64_t seq, Clock::time_point t);
    /// A frame showing `state_seq` arrived at t; returns the latencies (ms) it completed, oldest
    /// update first.
    std::vector<double> frame(std::uint64_t state_seq, Clock::time_point t);
    /// Updates sent and not yet shown by any frame.
    std::size_t pending() const { return pending_.size(); }
    /// The seq of the newest update sent (0: none).
    std::uint64_t last_sent() const { return last_sent_; }
    /// Every latency so far, in completion order.
    const std::vector<double>& latencies() const { return all_; }

  private:
    std::deque<std::pair<std::uint64_t, Clock::time_point>> pending_;
    std::vector<double> all_;
    std::uint64_t last_sent_ = 0;
};

/// Events per second over the last `window`.
class RateMeter {
  public:
    using Clock = std::chrono::steady_clock;
    explicit RateMeter(std::chrono::milliseconds window = std::chrono::milliseconds(2000))
        : window_(window) {}
    void tick(Clock::time_point t);
    /// Events in the window ending at `now`, per second of the time they span (0 with fewer
    /// than two).
    double rate(Clock::time_point now);

  private:
    void trim(Clock::time_point now);
    std::chrono::milliseconds window_;
    std::deque<Clock::time_point> ticks_;
};

}  // namespace tc::cli
