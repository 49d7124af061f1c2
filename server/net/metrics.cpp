#include "net/metrics.hpp"

#include <fmt/format.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <mutex>
#include <variant>

#include <tensorcast/protocol/messages.hpp>

namespace tc {

// ---------------------------------------------------------------------------------------------
// Metrics

void FloatCounter::inc(double v) noexcept {
    if (!(v > 0.0))
        return;  // negative, zero or NaN
    value_.fetch_add(v, std::memory_order_relaxed);
}

Histogram::Histogram(std::span<const double> bounds) {
    for (const double b : bounds) {
        if (std::isfinite(b))
            bounds_.push_back(b);
    }
    std::sort(bounds_.begin(), bounds_.end());
    bounds_.erase(std::unique(bounds_.begin(), bounds_.end()), bounds_.end());
    buckets_ = std::make_unique<std::atomic<std::uint64_t>[]>(bounds_.size() + 1);
}

void Histogram::observe(double v) noexcept {
    if (std::isnan(v))
        return;
    // The first bound >= v: a bucket counts the observations at or below its bound ("le").
    const auto i = static_cast<std::size_t>(std::lower_bound(bounds_.begin(), bounds_.end(), v) -
                                            bounds_.begin());
    buckets_[i].fetch_add(1, std::memory_order_relaxed);
    sum_.fetch_add(v, std::memory_order_relaxed);
}

Histogram::Snapshot Histogram::snapshot() const {
    Snapshot s;
    s.bounds = bounds_;
    s.cumulative.resize(bounds_.size() + 1);
    std::uint64_t total = 0;
    for (std::size_t i = 0; i <= bounds_.size(); ++i) {
        total += buckets_[i].load(std::memory_order_relaxed);
        s.cumulative[i] = total;
    }
    s.count = total;
    s.sum = sum_.load(std::memory_order_relaxed);
    return s;
}

std::expected<void, std::string> valid_histogram_bounds(std::span<const double> bounds) {
    if (bounds.empty())
        return std::unexpected(std::string("no bucket bounds"));
    for (std::size_t i = 0; i < bounds.size(); ++i) {
        if (!std::isfinite(bounds[i]))
            return std::unexpected(fmt::format("bucket bound {} is not finite (+Inf is implied)",
                                               format_metric_value(bounds[i])));
        if (i > 0 && !(bounds[i] > bounds[i - 1]))
            return std::unexpected(fmt::format("bucket bounds must increase: {} after {}",
                                               format_metric_value(bounds[i]),
                                               format_metric_value(bounds[i - 1])));
    }
    return {};
}

template <class M>
Family<M>::Family(std::string label, std::size_t max_children, Factory make)
    : label_(std::move(label)), max_children_(max_children), make_(std::move(make)) {}

template <class M>
M& Family<M>::with(std::string_view label_value) {
    {
        std::shared_lock lock(mutex_);
        if (const auto it = children_.find(label_value); it != children_.end())
            return *it->second;
    }
    std::unique_lock lock(mutex_);
    if (const auto it = children_.find(label_value); it != children_.end())
        return *it->second;
    if (children_.size() >= max_children_) {
        label_value = "other";
        if (const auto it = children_.find(label_value); it != children_.end())
            return *it->second;
    }
    auto [it, inserted] = children_.emplace(std::string(label_value), make_());
    return *it->second;
}

template <class M>
void Family<M>::for_each(const std::function<void(const std::string&, const M&)>& f) const {
    std::shared_lock lock(mutex_);
    for (const auto& [value, child] : children_)
        f(value, *child);
}

template class Family<Counter>;
template class Family<FloatCounter>;
template class Family<Gauge>;
template class Family<Histogram>;

// ---------------------------------------------------------------------------------------------
// Formatting

std::string format_metric_value(double v) {
    if (std::isnan(v))
        return "NaN";
    if (std::isinf(v))
        return v > 0 ? "+Inf" : "-Inf";
    return fmt::format("{}", v);  // shortest representation that reads back the same
}

std::string escape_label_value(std::string_view v) {
    std::string out;
    out.reserve(v.size());
    for (const char c : v) {
        if (c == '\\')
            out += "\\\\";
        else if (c == '"')
            out += "\\\"";
        else if (c == '\n')
            out += "\\n";
        else
            out += c;
    }
    return out;
}

std::string escape_help(std::string_view v) {
    std::string out;
    out.reserve(v.size());
    for (const char c : v) {
        if (c == '\\')
            out += "\\\\";
        else if (c == '\n')
            out += "\\n";
        else
            out += c;
    }
    return out;
}

namespace {

bool valid_metric_name(std::string_view n) {
    if (n.empty())
        return false;
    for (std::size_t i = 0; i < n.size(); ++i) {
        const char c = n[i];
        const bool alpha = (c >= 'a' && c <= 'z') || (c >= 'A' && c <= 'Z') || c == '_' || c == ':';
        if (!alpha && !(i > 0 && c >= '0' && c <= '9'))
            return false;
    }
    return true;
}

bool valid_label_name(std::string_view n) {
    return valid_metric_name(n) && n.find(':') == std::string_view::npos && !n.starts_with("__");
}

/// `{label="value"}`, `{label="value",extra}`, `{extra}` or nothing.
std::string labels(std::string_view label, std::string_view value, std::string_view extra = {}) {
    std::string out;
    if (!label.empty())
        out = fmt::format("{}=\"{}\"", label, escape_label_value(value));
    if (!extra.empty()) {
        if (!out.empty())
            out += ',';
        out += extra;
    }
    return out.empty() ? out : '{' + out + '}';
}

void render_child(std::string& out, const std::string& name, std::string_view label,
                  std::string_view value, const Counter& c) {
    out += fmt::format("{}{} {}\n", name, labels(label, value), c.value());
}
void render_child(std::string& out, const std::string& name, std::string_view label,
                  std::string_view value, const FloatCounter& c) {
    out += fmt::format("{}{} {}\n", name, labels(label, value), format_metric_value(c.value()));
}
void render_child(std::string& out, const std::string& name, std::string_view label,
                  std::string_view value, const Gauge& g) {
    out += fmt::format("{}{} {}\n", name, labels(label, value), format_metric_value(g.value()));
}
void render_child(std::string& out, const std::string& name, std::string_view label,
                  std::string_view value, const Histogram& h) {
    const Histogram::Snapshot s = h.snapshot();
    for (std::size_t i = 0; i < s.cumulative.size(); ++i) {
        const std::string le = i < s.bounds.size() ? format_metric_value(s.bounds[i]) : "+Inf";
        out += fmt::format("{}_bucket{} {}\n", name, labels(label, value, "le=\"" + le + "\""),
                           s.cumulative[i]);
    }
    out += fmt::format("{}_sum{} {}\n", name, labels(label, value), format_metric_value(s.sum));
    out += fmt::format("{}_count{} {}\n", name, labels(label, value), s.count);
}

template <class T>
T& must(std::expected<T*, std::string> r) {
    if (!r) {
        // Only reachable through a programming error in the fixed names below (tests cover it).
        std::fprintf(stderr, "ServerMetrics: %s\n", r.error().c_str());
        std::abort();
    }
    return **r;
}

}  // namespace

// ---------------------------------------------------------------------------------------------
// Registry

struct MetricsRegistry::Entry {
    std::string name, help, type;
    bool histogram = false;
    std::variant<std::unique_ptr<CounterFamily>, std::unique_ptr<FloatCounterFamily>,
                 std::unique_ptr<GaugeFamily>, std::unique_ptr<HistogramFamily>>
        family;
};

MetricsRegistry::MetricsRegistry() = default;
MetricsRegistry::~MetricsRegistry() = default;

std::expected<MetricsRegistry::Entry*, std::string> MetricsRegistry::add(std::string_view name,
                                                                         std::string_view help,
                                                                         std::string_view type,
                                                                         std::string_view label,
                                                                         bool histogram) {
    if (!valid_metric_name(name))
        return std::unexpected(
            fmt::format("metric name \"{}\" is not valid (want [a-zA-Z_:][a-zA-Z0-9_:]*)", name));
    if (!label.empty() && !valid_label_name(label))
        return std::unexpected(fmt::format(
            "metric {}: label name \"{}\" is not valid (want [a-zA-Z_][a-zA-Z0-9_]*, not __*)",
            name, label));
    if (histogram && label == "le")
        return std::unexpected(
            fmt::format("metric {}: a histogram cannot have label \"le\"", name));
    const auto samples = [](std::string_view n, bool h) {
        std::vector<std::string> s{std::string(n)};
        if (h) {
            for (const char* suffix : {"_bucket", "_sum", "_count"})
                s.push_back(std::string(n) + suffix);
        }
        return s;
    };
    const auto mine = samples(name, histogram);
    for (const auto& e : entries_) {
        for (const auto& theirs : samples(e->name, e->histogram)) {
            if (std::find(mine.begin(), mine.end(), theirs) != mine.end())
                return std::unexpected(fmt::format(
                    "metric {}: the name {} is already taken by metric {}", name, theirs, e->name));
        }
    }
    auto e = std::make_unique<Entry>();
    e->name = name;
    e->help = help;
    e->type = type;
    e->histogram = histogram;
    entries_.push_back(std::move(e));
    return entries_.back().get();
}

namespace {

template <class M, class Make>
std::unique_ptr<Family<M>> make_family(std::string_view label, std::size_t max_children,
                                       Make make) {
    return std::make_unique<Family<M>>(std::string(label), max_children, std::move(make));
}

}  // namespace

std::expected<CounterFamily*, std::string> MetricsRegistry::counter_family(
    std::string_view name, std::string_view help, std::string_view label,
    std::size_t max_children) {
    std::unique_lock lock(mutex_);
    auto e = add(name, help, "counter", label, false);
    if (!e)
        return std::unexpected(e.error());
    auto f = make_family<Counter>(label, max_children, [] { return std::make_unique<Counter>(); });
    auto* p = f.get();
    (*e)->family = std::move(f);
    return p;
}

std::expected<FloatCounterFamily*, std::string> MetricsRegistry::float_counter_family(
    std::string_view name, std::string_view help, std::string_view label,
    std::size_t max_children) {
    std::unique_lock lock(mutex_);
    auto e = add(name, help, "counter", label, false);
    if (!e)
        return std::unexpected(e.error());
    auto f = make_family<FloatCounter>(label, max_children,
                                       [] { return std::make_unique<FloatCounter>(); });
    auto* p = f.get();
    (*e)->family = std::move(f);
    return p;
}

std::expected<GaugeFamily*, std::string> MetricsRegistry::gauge_family(std::string_view name,
                                                                       std::string_view help,
                                                                       std::string_view label,
                                                                       std::size_t max_children) {
    std::unique_lock lock(mutex_);
    auto e = add(name, help, "gauge", label, false);
    if (!e)
        return std::unexpected(e.error());
    auto f = make_family<Gauge>(label, max_children, [] { return std::make_unique<Gauge>(); });
    auto* p = f.get();
    (*e)->family = std::move(f);
    return p;
}

std::expected<HistogramFamily*, std::string> MetricsRegistry::histogram_family(
    std::string_view name, std::string_view help, std::string_view label,
    std::span<const double> bounds, std::size_t max_children) {
    if (auto ok = valid_histogram_bounds(bounds); !ok)
        return std::unexpected(fmt::format("metric {}: {}", name, ok.error()));
    std::unique_lock lock(mutex_);
    auto e = add(name, help, "histogram", label, true);
    if (!e)
        return std::unexpected(e.error());
    std::vector<double> b(bounds.begin(), bounds.end());
    auto f = make_family<Histogram>(label, max_children,
                                    [b = std::move(b)] { return std::make_unique<Histogram>(b); });
    auto* p = f.get();
    (*e)->family = std::move(f);
    return p;
}

std::expected<Counter*, std::string> MetricsRegistry::counter(std::string_view name,
                                                              std::string_view help) {
    auto f = counter_family(name, help, {}, 1);
    if (!f)
        return std::unexpected(f.error());
    return &(*f)->with({});
}

std::expected<FloatCounter*, std::string> MetricsRegistry::float_counter(std::string_view name,
                                                                         std::string_view help) {
    auto f = float_counter_family(name, help, {}, 1);
    if (!f)
        return std::unexpected(f.error());
    return &(*f)->with({});
}

std::expected<Gauge*, std::string> MetricsRegistry::gauge(std::string_view name,
                                                          std::string_view help) {
    auto f = gauge_family(name, help, {}, 1);
    if (!f)
        return std::unexpected(f.error());
    return &(*f)->with({});
}

std::expected<Histogram*, std::string> MetricsRegistry::histogram(std::string_view name,
                                                                  std::string_view help,
                                                                  std::span<const double> bounds) {
    auto f = histogram_family(name, help, {}, bounds, 1);
    if (!f)
        return std::unexpected(f.error());
    return &(*f)->with({});
}

std::string MetricsRegistry::render() const {
    std::string out;
    std::shared_lock lock(mutex_);
    for (const auto& e : entries_) {
        if (!e->help.empty())
            out += fmt::format("# HELP {} {}\n", e->name, escape_help(e->help));
        out += fmt::format("# TYPE {} {}\n", e->name, e->type);
        std::visit(
            [&](const auto& family) {
                family->for_each([&](const std::string& value, const auto& child) {
                    render_child(out, e->name, family->label(), value, child);
                });
            },
            e->family);
    }
    return out;
}

// ---------------------------------------------------------------------------------------------
// The server's set

namespace {

CounterFamily& frames_family(MetricsRegistry& r) {
    auto& f = must(r.counter_family("tensorcast_frames_total", "Frames sent, by level.", "level"));
    for (const auto level : ServerMetrics::kFrameLevels)
        f.with(level);
    return f;
}

CounterFamily& messages_family(MetricsRegistry& r) {
    auto& f = must(r.counter_family("tensorcast_messages_in_total",
                                    "Client messages received, by type (\"other\": the types "
                                    "beyond the first 64 seen).",
                                    "type"));
#define TC_X(name, type) f.with(#name);
    TC_CLIENT_MESSAGES(TC_X)
#undef TC_X
    return f;
}

CounterFamily& errors_family(MetricsRegistry& r) {
    auto& f =
        must(r.counter_family("tensorcast_errors_total", "Protocol errors sent, by code.", "code"));
#define TC_X(code, fatal, text) f.with(protocol::to_string(protocol::ErrorCode::code));
    TC_PROTOCOL_ERRORS(TC_X)
#undef TC_X
    return f;
}

Gauge& start_time(MetricsRegistry& r) {
    auto& g = must(r.gauge("process_start_time_seconds",
                           "Start time of the process since the Unix epoch in seconds."));
    g.set(
        std::chrono::duration<double>(std::chrono::system_clock::now().time_since_epoch()).count());
    return g;
}

}  // namespace

ServerMetrics::ServerMetrics()
    : frames_total(frames_family(registry)),
      frame_stage_seconds(must(registry.histogram_family(
          "tensorcast_frame_stage_seconds",
          "Time a frame spent in each stage: queue (waiting before the render), render, "
          "readback, encode.",
          "stage", kLatencyBuckets))),
      queue_seconds(frame_stage_seconds.with("queue")),
      render_seconds(frame_stage_seconds.with("render")),
      readback_seconds(frame_stage_seconds.with("readback")),
      encode_seconds(frame_stage_seconds.with("encode")),
      server_seconds(must(registry.histogram(
          "tensorcast_frame_server_seconds",
          "Time from a render request's arrival to its frame being handed to the socket.",
          kLatencyBuckets))),
      bytes_out_total(must(registry.counter("tensorcast_bytes_out_total",
                                            "Bytes sent to clients (WebSocket payloads)."))),
      messages_in_total(messages_family(registry)),
      errors_total(errors_family(registry)),
      rate_limited_total(must(registry.counter("tensorcast_rate_limited_total",
                                               "Client messages refused by the rate limit."))),
      connections(must(registry.gauge("tensorcast_connections", "Open WebSocket connections."))),
      sessions(
          must(registry.gauge("tensorcast_sessions", "Open connections that have said hello."))),
      datasets_resident(
          must(registry.gauge("tensorcast_datasets_resident", "Datasets loaded in memory."))),
      gpu_bytes(must(registry.gauge("tensorcast_gpu_bytes", "GPU memory held by datasets."))),
      cpu_bytes(must(registry.gauge("tensorcast_cpu_bytes", "CPU memory held by datasets."))),
      loads_total(must(registry.counter_family("tensorcast_loads_total",
                                               "Dataset loads, by result.", "result"))),
      process_start_time_seconds(start_time(registry)),
      frames_replaced_total(must(registry.counter(
          "tensorcast_frames_replaced_total",
          "Stream frames dropped from a send queue because a newer frame replaced them."))),
      render_queue(
          must(registry.gauge("tensorcast_render_queue", "Jobs waiting for the render thread."))),
      encode_queue(
          must(registry.gauge("tensorcast_encode_queue", "Frames waiting for an encoder."))) {}

}  // namespace tc
