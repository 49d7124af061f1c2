#pragma once
// A small thread-safe Prometheus registry (text exposition format 0.0.4) and the server's set of
// metrics. Every metric can be bumped from any thread (relaxed atomics; a family's child lookup
// takes a lock, so hot paths keep the reference it returns).

#include <atomic>
#include <chrono>
#include <cstdint>
#include <expected>
#include <functional>
#include <map>
#include <memory>
#include <shared_mutex>
#include <span>
#include <string>
#include <string_view>
#include <vector>

namespace tc {

/// A monotonic integer counter.
class Counter {
  public:
    void inc(std::uint64_t n = 1) noexcept { value_.fetch_add(n, std::memory_order_relaxed); }
    std::uint64_t value() const noexcept { return value_.load(std::memory_order_relaxed); }

  private:
    std::atomic<std::uint64_t> value_{0};
};

/// A monotonic floating-point counter (e.g. seconds spent); negative and NaN increments are
/// ignored.
class FloatCounter {
  public:
    void inc(double v = 1.0) noexcept;
    double value() const noexcept { return value_.load(std::memory_order_relaxed); }

  private:
    std::atomic<double> value_{0.0};
};

/// A value that goes up and down.
class Gauge {
  public:
    void set(double v) noexcept { value_.store(v, std::memory_order_relaxed); }
    void add(double v) noexcept { value_.fetch_add(v, std::memory_order_relaxed); }
    void sub(double v) noexcept { value_.fetch_sub(v, std::memory_order_relaxed); }
    void inc() noexcept { add(1.0); }
    void dec() noexcept { sub(1.0); }
    double value() const noexcept { return value_.load(std::memory_order_relaxed); }

  private:
    std::atomic<double> value_{0.0};
};

/// Counts of observations at or below each fixed upper bound, plus +Inf, and their sum.
class Histogram {
  public:
    /// `bounds`: the upper bounds without +Inf. The registry refuses bounds that are not finite
    /// and strictly increasing (valid_histogram_bounds); made directly, non-finite bounds are
    /// dropped and the rest sorted and made unique.
    explicit Histogram(std::span<const double> bounds);

    /// NaN observations are dropped.
    void observe(double v) noexcept;
    template <class Rep, class Period>
    void observe(std::chrono::duration<Rep, Period> d) noexcept {
        observe(std::chrono::duration<double>(d).count());
    }

    struct Snapshot {
        std::vector<double> bounds;             // without +Inf
        std::vector<std::uint64_t> cumulative;  // bounds.size() + 1 entries, the last for +Inf
        double sum = 0.0;
        std::uint64_t count = 0;  // == cumulative.back()
    };
    Snapshot snapshot() const;
    std::span<const double> bounds() const { return bounds_; }

  private:
    std::vector<double> bounds_;
    std::unique_ptr<std::atomic<std::uint64_t>[]> buckets_;  // per bucket, not cumulative
    std::atomic<double> sum_{0.0};
};

/// Empty when `bounds` can be a histogram's: non-empty, finite, strictly increasing.
std::expected<void, std::string> valid_histogram_bounds(std::span<const double> bounds);

/// The value of one label for a family's children. Children are made on first use; after
/// `max_children` distinct values, new ones all go to the child "other" (a bound on what
/// unchecked input can add to the exposition).
template <class M>
class Family {
  public:
    using Factory = std::function<std::unique_ptr<M>()>;
    Family(std::string label, std::size_t max_children, Factory make);

    M& with(std::string_view label_value);
    const std::string& label() const { return label_; }

    /// The children in label-value order (for rendering and tests).
    void for_each(const std::function<void(const std::string&, const M&)>& f) const;

  private:
    std::string label_;
    std::size_t max_children_;
    Factory make_;
    mutable std::shared_mutex mutex_;
    std::map<std::string, std::unique_ptr<M>, std::less<>> children_;
};

using CounterFamily = Family<Counter>;
using FloatCounterFamily = Family<FloatCounter>;
using GaugeFamily = Family<Gauge>;
using HistogramFamily = Family<Histogram>;

extern template class Family<Counter>;
extern template class Family<FloatCounter>;
extern template class Family<Gauge>;
extern template class Family<Histogram>;

/// Metric families in registration order. Names must match [a-zA-Z_:][a-zA-Z0-9_:]* and be
/// unused (a histogram also takes NAME_bucket, NAME_sum and NAME_count); label names must match
/// [a-zA-Z_][a-zA-Z0-9_]*, not start with "__", and not be "le" for histograms. What is
/// returned lives as long as the registry.
class MetricsRegistry {
  public:
    static constexpr std::size_t kDefaultMaxChildren = 64;

    MetricsRegistry();
    ~MetricsRegistry();
    MetricsRegistry(const MetricsRegistry&) = delete;
    MetricsRegistry& operator=(const MetricsRegistry&) = delete;

    std::expected<Counter*, std::string> counter(std::string_view name, std::string_view help);
    std::expected<FloatCounter*, std::string> float_counter(std::string_view name,
                                                            std::string_view help);
    std::expected<Gauge*, std::string> gauge(std::string_view name, std::string_view help);
    std::expected<Histogram*, std::string> histogram(std::string_view name, std::string_view help,
                                                     std::span<const double> bounds);

    std::expected<CounterFamily*, std::string> counter_family(
        std::string_view name, std::string_view help, std::string_view label,
        std::size_t max_children = kDefaultMaxChildren);
    std::expected<FloatCounterFamily*, std::string> float_counter_family(
        std::string_view name, std::string_view help, std::string_view label,
        std::size_t max_children = kDefaultMaxChildren);
    std::expected<GaugeFamily*, std::string> gauge_family(
        std::string_view name, std::string_view help, std::string_view label,
        std::size_t max_children = kDefaultMaxChildren);
    std::expected<HistogramFamily*, std::string> histogram_family(
        std::string_view name, std::string_view help, std::string_view label,
        std::span<const double> bounds, std::size_t max_children = kDefaultMaxChildren);

    /// The text exposition format 0.0.4 (Content-Type: text/plain; version=0.0.4).
    std::string render() const;

  private:
    struct Entry;
    std::expected<Entry*, std::string> add(std::string_view name, std::string_view help,
                                           std::string_view type, std::string_view label,
                                           bool histogram);
    mutable std::shared_mutex mutex_;
    std::vector<std::unique_ptr<Entry>> entries_;
};

/// Formatting as the exposition format needs it (exposed for tests and other writers).
/// A sample value: shortest round-trip decimal, `+Inf`, `-Inf`, `NaN`.
std::string format_metric_value(double v);
/// A label value's escapes: `\` -> `\\`, `"` -> `\"`, newline -> `\n`.
std::string escape_label_value(std::string_view v);
/// A HELP text's escapes: `\` -> `\\`, newline -> `\n`.
std::string escape_help(std::string_view v);

/// The server's metrics. Construct once (it registers into its own registry); bump from any
/// thread; serve render() at /metrics.
struct ServerMetrics {
    /// Latency bucket upper bounds in seconds, 1 ms .. 5 s.
    static constexpr double kLatencyBuckets[] = {0.001, 0.0025, 0.005, 0.0075, 0.01, 0.015,
                                                 0.02,  0.03,   0.05,  0.075,  0.1,  0.15,
                                                 0.25,  0.5,    1.0,   2.5,    5.0};
    static constexpr std::string_view kFrameLevels[] = {"interactive", "full", "lossless",
                                                        "on_demand"};

    ServerMetrics();
    ServerMetrics(const ServerMetrics&) = delete;
    ServerMetrics& operator=(const ServerMetrics&) = delete;

    MetricsRegistry registry;  // first: the references below point into it

    /// tensorcast_frames_total{level}: frames sent, by level (kFrameLevels made up front).
    CounterFamily& frames_total;
    /// tensorcast_frame_stage_seconds{stage}: the stages of a frame, each a child below.
    HistogramFamily& frame_stage_seconds;
    Histogram& queue_seconds;     // stage="queue": waiting before the render started
    Histogram& render_seconds;    // stage="render"
    Histogram& readback_seconds;  // stage="readback"
    Histogram& encode_seconds;    // stage="encode"
    /// tensorcast_frame_server_seconds: request in to frame handed to the socket.
    Histogram& server_seconds;
    Counter& bytes_out_total;  // tensorcast_bytes_out_total
    /// tensorcast_messages_in_total{type}: the protocol's client message types made up front.
    CounterFamily& messages_in_total;
    /// tensorcast_errors_total{code}: the protocol's error codes made up front.
    CounterFamily& errors_total;
    Counter& rate_limited_total;        // tensorcast_rate_limited_total
    Gauge& connections;                 // tensorcast_connections
    Gauge& sessions;                    // tensorcast_sessions: connections that said hello
    Gauge& datasets_resident;           // tensorcast_datasets_resident
    Gauge& gpu_bytes;                   // tensorcast_gpu_bytes
    Gauge& cpu_bytes;                   // tensorcast_cpu_bytes
    CounterFamily& loads_total;         // tensorcast_loads_total{result}
    Gauge& process_start_time_seconds;  // process_start_time_seconds (Unix time, set here)
    Counter& frames_replaced_total;     // stream frames replaced in a queue by a newer one
    Gauge& render_queue;                // jobs waiting for the render thread
    Gauge& encode_queue;                // frames waiting for an encoder

    std::string render() const { return registry.render(); }
};

}  // namespace tc
