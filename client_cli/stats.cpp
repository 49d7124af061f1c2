#include "stats.hpp"

#include <algorithm>
#include <cmath>
#include <limits>
#include <numeric>

namespace tc::cli {

double percentile(std::vector<double> values, double p) {
    if (values.empty())
        return std::numeric_limits<double>::quiet_NaN();
    std::sort(values.begin(), values.end());
    p = std::clamp(p, 0.0, 100.0);
    const auto n = values.size();
    // rank = ceil(p/100 * n), 1-based; p = 0 gives the minimum.
    auto rank = static_cast<std::size_t>(std::ceil(p / 100.0 * static_cast<double>(n) - 1e-9));
    rank = std::clamp<std::size_t>(rank, 1, n);
    return values[rank - 1];
}

Summary summarize(const std::vector<double>& values) {
    Summary s;
    if (values.empty())
        return s;
    s.count = values.size();
    s.min = *std::min_element(values.begin(), values.end());
    s.max = *std::max_element(values.begin(), values.end());
    s.mean = std::accumulate(values.begin(), values.end(), 0.0) / static_cast<double>(s.count);
    s.p50 = percentile(values, 50);
    s.p95 = percentile(values, 95);
    s.p99 = percentile(values, 99);
    return s;
}

nlohmann::json to_json(const Summary& s) {
    return {{"count", s.count}, {"min", s.min}, {"mean", s.mean}, {"p50", s.p50},
            {"p95", s.p95},     {"p99", s.p99}, {"max", s.max}};
}

void LatencyTracker::sent(std::uint64_t seq, Clock::time_point t) {
    pending_.emplace_back(seq, t);
    last_sent_ = std::max(last_sent_, seq);
}

std::vector<double> LatencyTracker::frame(std::uint64_t state_seq, Clock::time_point t) {
    std::vector<double> done;
    while (!pending_.empty() && pending_.front().first <= state_seq) {
        const double ms =
            std::chrono::duration<double, std::milli>(t - pending_.front().second).count();
        done.push_back(ms);
        all_.push_back(ms);
        pending_.pop_front();
    }
    return done;
}

void RateMeter::trim(Clock::time_point now) {
    while (!ticks_.empty() && now - ticks_.front() > window_)
        ticks_.pop_front();
}

void RateMeter::tick(Clock::time_point t) {
    ticks_.push_back(t);
    trim(t);
}

double RateMeter::rate(Clock::time_point now) {
    trim(now);
    if (ticks_.size() < 2)
        return 0.0;
    const double span = std::chrono::duration<double>(ticks_.back() - ticks_.front()).count();
    return span > 0.0 ? static_cast<double>(ticks_.size() - 1) / span : 0.0;
}

}  // namespace tc::cli
