#include "net/metrics.hpp"

#include <fmt/format.h>
#include <gtest/gtest.h>

#include <cmath>
#include <cstdlib>
#include <limits>
#include <map>
#include <regex>
#include <set>
#include <sstream>
#include <thread>
#include <vector>

namespace tc {
namespace {

// ---------------------------------------------------------------------------------------------
// A strict reader of the text exposition format 0.0.4, as far as this registry writes it.

struct Sample {
    std::string name;
    std::vector<std::pair<std::string, std::string>> labels;  // unescaped values
    double value = 0;
    std::string label(const std::string& k) const {
        for (const auto& [key, v] : labels) {
            if (key == k)
                return v;
        }
        return "<none>";
    }
};
struct ParsedFamily {
    std::string name, help, type;
    std::vector<Sample> samples;
};

const std::regex metric_name(R"([a-zA-Z_:][a-zA-Z0-9_:]*)");
const std::regex label_name(R"([a-zA-Z_][a-zA-Z0-9_]*)");
const std::regex float_value(R"([+-]?(Inf|NaN|(\d+(\.\d*)?|\.\d+)([eE][+-]?\d+)?))");

/// Unescapes `\\`, `\n` and (when `quote`) `\"`; fails on any other escape.
std::optional<std::string> unescape(std::string_view s, bool quote) {
    std::string out;
    for (std::size_t i = 0; i < s.size(); ++i) {
        if (s[i] != '\\') {
            out += s[i];
            continue;
        }
        if (++i == s.size())
            return std::nullopt;
        if (s[i] == '\\')
            out += '\\';
        else if (s[i] == 'n')
            out += '\n';
        else if (quote && s[i] == '"')
            out += '"';
        else
            return std::nullopt;
    }
    return out;
}

std::expected<std::vector<ParsedFamily>, std::string> parse(const std::string& text) {
    std::vector<ParsedFamily> fams;
    if (!text.empty() && text.back() != '\n')
        return std::unexpected(std::string("no final newline"));
    std::istringstream in(text);
    std::string line;
    int n = 0;
    auto fail = [&](const std::string& why) {
        return std::unexpected(fmt::format("line {} \"{}\": {}", n, line, why));
    };
    while (std::getline(in, line)) {
        ++n;
        if (line.starts_with("# HELP ")) {
            const std::string rest = line.substr(7);
            const auto sp = rest.find(' ');
            if (sp == std::string::npos)
                return fail("HELP without text");
            const std::string name = rest.substr(0, sp);
            if (!std::regex_match(name, metric_name))
                return fail("bad name");
            const auto help = unescape(std::string_view(rest).substr(sp + 1), false);
            if (!help)
                return fail("bad escape in HELP");
            for (const auto& f : fams) {
                if (f.name == name)
                    return fail("second HELP");
            }
            fams.push_back({name, *help, "", {}});
        } else if (line.starts_with("# TYPE ")) {
            std::istringstream ws(line.substr(7));
            std::string name, type, extra;
            ws >> name >> type;
            if (ws >> extra)
                return fail("junk after TYPE");
            if (!std::regex_match(name, metric_name))
                return fail("bad name");
            if (type != "counter" && type != "gauge" && type != "histogram" && type != "summary" &&
                type != "untyped")
                return fail("bad type");
            if (!fams.empty() && fams.back().name == name && fams.back().type.empty() &&
                fams.back().samples.empty()) {
                fams.back().type = type;
            } else {
                for (const auto& f : fams) {
                    if (f.name == name)
                        return fail("second TYPE, or TYPE after HELP of another family");
                }
                fams.push_back({name, "", type, {}});
            }
        } else if (line.starts_with("#")) {
            return fail("unexpected comment");
        } else {
            Sample s;
            std::size_t i = 0;
            while (i < line.size() && line[i] != '{' && line[i] != ' ')
                ++i;
            s.name = line.substr(0, i);
            if (!std::regex_match(s.name, metric_name))
                return fail("bad sample name");
            if (i < line.size() && line[i] == '{') {
                ++i;
                while (i < line.size() && line[i] != '}') {
                    const auto eq = line.find('=', i);
                    if (eq == std::string::npos)
                        return fail("label without =");
                    const std::string key = line.substr(i, eq - i);
                    if (!std::regex_match(key, label_name))
                        return fail("bad label name");
                    i = eq + 1;
                    if (i >= line.size() || line[i] != '"')
                        return fail("label value not quoted");
                    const std::size_t start = ++i;
                    while (i < line.size() && line[i] != '"')
                        i += line[i] == '\\' ? 2 : 1;
                    if (i >= line.size())
                        return fail("unterminated label value");
                    const auto v = unescape(std::string_view(line).substr(start, i - start), true);
                    if (!v)
                        return fail("bad escape in label value");
                    for (const auto& [k2, v2] : s.labels) {
                        if (k2 == key)
                            return fail("label twice");
                    }
                    s.labels.emplace_back(key, *v);
                    ++i;
                    if (i < line.size() && line[i] == ',')
                        ++i;
                }
                if (i >= line.size())
                    return fail("unterminated label set");
                ++i;
            }
            if (i >= line.size() || line[i] != ' ')
                return fail("no space before the value");
            const std::string value = line.substr(i + 1);
            if (!std::regex_match(value, float_value))
                return fail("bad value");
            s.value = std::strtod(value.c_str(), nullptr);
            if (fams.empty() || fams.back().type.empty())
                return fail("sample before TYPE");
            ParsedFamily& f = fams.back();
            bool ours = s.name == f.name;
            if (f.type == "histogram") {
                ours = s.name == f.name + "_bucket" || s.name == f.name + "_sum" ||
                       s.name == f.name + "_count";
                if ((s.name == f.name + "_bucket") != (s.label("le") != "<none>"))
                    return fail("le only on buckets");
            }
            if (!ours)
                return fail("sample of another family");
            f.samples.push_back(std::move(s));
        }
    }
    // Histograms: per label set, buckets ascending in le, cumulative, +Inf last and equal to
    // _count.
    for (const auto& f : fams) {
        if (f.type != "histogram")
            continue;
        std::map<std::string, std::vector<const Sample*>> series;
        for (const auto& s : f.samples) {
            std::string key;
            for (const auto& [k, v] : s.labels) {
                if (k != "le")
                    key += k + "=" + v + ",";
            }
            series[key].push_back(&s);
        }
        for (const auto& [key, ss] : series) {
            double last_le = -std::numeric_limits<double>::infinity(), last_count = 0;
            std::optional<double> inf_count, count, sum;
            for (const Sample* s : ss) {
                if (s->name == f.name + "_bucket") {
                    if (count || sum)
                        return std::unexpected(f.name + ": bucket after _sum/_count");
                    const std::string le = s->label("le");
                    if (!std::regex_match(le, float_value))
                        return std::unexpected(f.name + ": bad le " + le);
                    const double b = std::strtod(le.c_str(), nullptr);
                    if (!(b > last_le))
                        return std::unexpected(f.name + ": le not increasing at " + le);
                    if (s->value < last_count)
                        return std::unexpected(f.name + ": buckets not cumulative at " + le);
                    last_le = b;
                    last_count = s->value;
                    if (std::isinf(b))
                        inf_count = s->value;
                } else if (s->name == f.name + "_sum") {
                    sum = s->value;
                } else {
                    count = s->value;
                }
            }
            if (!inf_count || !sum || !count)
                return std::unexpected(f.name + "{" + key + "}: +Inf, _sum or _count missing");
            if (*inf_count != *count)
                return std::unexpected(f.name + ": _count is not the +Inf bucket");
        }
    }
    return fams;
}

const ParsedFamily* find_family(const std::vector<ParsedFamily>& fams, const std::string& name) {
    for (const auto& f : fams) {
        if (f.name == name)
            return &f;
    }
    return nullptr;
}

// ---------------------------------------------------------------------------------------------

TEST(MetricsFormat, Values) {
    EXPECT_EQ(format_metric_value(0.0), "0");
    EXPECT_EQ(format_metric_value(1.0), "1");
    EXPECT_EQ(format_metric_value(-2.5), "-2.5");
    EXPECT_EQ(format_metric_value(0.005), "0.005");
    EXPECT_EQ(format_metric_value(0.1), "0.1");
    EXPECT_EQ(format_metric_value(1e-5), "1e-05");
    EXPECT_EQ(format_metric_value(1e21), "1e+21");
    EXPECT_EQ(format_metric_value(1234567.0), "1234567");
    EXPECT_EQ(format_metric_value(std::numeric_limits<double>::infinity()), "+Inf");
    EXPECT_EQ(format_metric_value(-std::numeric_limits<double>::infinity()), "-Inf");
    EXPECT_EQ(format_metric_value(std::nan("")), "NaN");
    // Every value reads back exactly and matches the grammar.
    for (const double v : {0.1, 1.0 / 3.0, 6.02214076e23, 5e-324, 1.7976931348623157e308,
                           123456789.123456789, -0.0}) {
        const std::string s = format_metric_value(v);
        EXPECT_TRUE(std::regex_match(s, float_value)) << s;
        EXPECT_EQ(std::strtod(s.c_str(), nullptr), v) << s;
    }
}

TEST(MetricsFormat, Escapes) {
    EXPECT_EQ(escape_label_value("plain"), "plain");
    EXPECT_EQ(escape_label_value("a\"b\\c\nd"), R"(a\"b\\c\nd)");
    EXPECT_EQ(escape_help("say \"x\"\\\n"), R"(say "x"\\\n)");
}

TEST(MetricsRegistry, RendersTheExpositionFormatExactly) {
    MetricsRegistry r;
    Counter& c = *r.counter("app_requests_total", "Requests.").value();
    Gauge& g = *r.gauge("app_temperature", "Line one\nline \\two").value();
    const double bounds[] = {0.005, 0.5, 1};
    Histogram& h = *r.histogram("app_latency_seconds", "Latency.", bounds).value();
    CounterFamily& by = *r.counter_family("app_hits_total", "", "path").value();
    c.inc();
    c.inc(41);
    g.set(-3.25);
    h.observe(0.005);  // on a bound: in that bucket
    h.observe(0.3);
    h.observe(7.0);
    by.with("/b").inc(2);
    by.with("/a \"q\"").inc();
    EXPECT_EQ(r.render(),
              "# HELP app_requests_total Requests.\n"
              "# TYPE app_requests_total counter\n"
              "app_requests_total 42\n"
              "# HELP app_temperature Line one\\nline \\\\two\n"
              "# TYPE app_temperature gauge\n"
              "app_temperature -3.25\n"
              "# HELP app_latency_seconds Latency.\n"
              "# TYPE app_latency_seconds histogram\n"
              "app_latency_seconds_bucket{le=\"0.005\"} 1\n"
              "app_latency_seconds_bucket{le=\"0.5\"} 2\n"
              "app_latency_seconds_bucket{le=\"1\"} 2\n"
              "app_latency_seconds_bucket{le=\"+Inf\"} 3\n"
              "app_latency_seconds_sum " +
                  format_metric_value(0.005 + 0.3 + 7.0) +
                  "\n"
                  "app_latency_seconds_count 3\n"
                  "# TYPE app_hits_total counter\n"
                  "app_hits_total{path=\"/a \\\"q\\\"\"} 1\n"
                  "app_hits_total{path=\"/b\"} 2\n");
    ASSERT_TRUE(parse(r.render())) << parse(r.render()).error();
}

TEST(MetricsRegistry, LabelledHistogram) {
    MetricsRegistry r;
    const double bounds[] = {1, 2};
    HistogramFamily& f = *r.histogram_family("x_seconds", "X.", "stage", bounds).value();
    f.with("b").observe(1.5);
    f.with("a").observe(std::chrono::milliseconds(500));
    f.with("a").observe(std::chrono::seconds(3));
    f.with("a").observe(std::nan(""));  // dropped
    const std::string text = r.render();
    EXPECT_NE(text.find("x_seconds_bucket{stage=\"a\",le=\"1\"} 1\n"
                        "x_seconds_bucket{stage=\"a\",le=\"2\"} 1\n"
                        "x_seconds_bucket{stage=\"a\",le=\"+Inf\"} 2\n"
                        "x_seconds_sum{stage=\"a\"} 3.5\n"
                        "x_seconds_count{stage=\"a\"} 2\n"
                        "x_seconds_bucket{stage=\"b\",le=\"1\"} 0\n"),
              std::string::npos)
        << text;
    const auto fams = parse(text);
    ASSERT_TRUE(fams) << fams.error();
    ASSERT_EQ(fams->size(), 1u);
    EXPECT_EQ((*fams)[0].samples.size(), 10u);
}

TEST(MetricsRegistry, HistogramBuckets) {
    const double bounds[] = {0.1, 1, 10};
    Histogram h(bounds);
    for (const double v : {-5.0, 0.1, 0.10000001, 1.0, 9.99, 10.0, 10.01, 1e300,
                           std::numeric_limits<double>::infinity()})
        h.observe(v);
    const auto s = h.snapshot();
    EXPECT_EQ(s.cumulative, (std::vector<std::uint64_t>{2, 4, 6, 9}));
    EXPECT_EQ(s.count, 9u);
    EXPECT_TRUE(std::isinf(s.sum));
    // Made directly, bad bounds are tidied rather than refused.
    const double messy[] = {5, std::nan(""), 1, 5, std::numeric_limits<double>::infinity()};
    Histogram m(messy);
    EXPECT_EQ(std::vector<double>(m.bounds().begin(), m.bounds().end()),
              (std::vector<double>{1, 5}));
}

TEST(MetricsRegistry, RefusesBadNamesAndClashes) {
    MetricsRegistry r;
    const double bounds[] = {1};
    ASSERT_TRUE(r.counter("ok_total", "x"));
    ASSERT_TRUE(r.histogram("lat", "x", bounds));
    const auto expect_error = [](const auto& result, const std::string& part) {
        ASSERT_FALSE(result);
        EXPECT_NE(result.error().find(part), std::string::npos) << result.error();
    };
    expect_error(r.counter("", "x"), "not valid");
    expect_error(r.counter("9lives", "x"), "not valid");
    expect_error(r.counter("a-b", "x"), "not valid");
    expect_error(r.gauge("ok_total", "x"), "already taken");
    expect_error(r.counter("lat_count", "x"), "already taken by metric lat");
    ASSERT_TRUE(r.histogram("ok", "x", bounds));  // "ok" itself is free
    expect_error(r.histogram("ok", "x", bounds), "already taken");
    expect_error(r.counter_family("f_total", "x", "bad-label"), "label name");
    expect_error(r.counter_family("f_total", "x", "__reserved"), "label name");
    expect_error(r.counter_family("f_total", "x", "a:b"), "label name");
    expect_error(r.histogram_family("h", "x", "le", bounds), "\"le\"");
    expect_error(r.histogram("h", "x", std::span<const double>{}), "no bucket bounds");
    const double down[] = {1, 0.5};
    expect_error(r.histogram("h", "x", down), "must increase");
    const double same[] = {1, 1};
    expect_error(r.histogram("h", "x", same), "must increase");
    const double inf[] = {1, std::numeric_limits<double>::infinity()};
    expect_error(r.histogram("h", "x", inf), "not finite");
    const double nan[] = {std::nan("")};
    expect_error(r.histogram("h", "x", nan), "not finite");
    EXPECT_TRUE(r.counter_family("f_total", "x", "le"));  // only histograms reserve le
    EXPECT_TRUE(parse(r.render()));
}

TEST(MetricsRegistry, FamilyCapsItsChildren) {
    MetricsRegistry r;
    CounterFamily& f = *r.counter_family("t_total", "x", "type", 3).value();
    f.with("a").inc();
    f.with("b").inc();
    f.with("c").inc();
    f.with("d").inc();  // beyond 3: "other"
    f.with("e").inc(2);
    f.with("a").inc();  // existing ones still count
    EXPECT_EQ(&f.with("d"), &f.with("other"));
    std::map<std::string, std::uint64_t> got;
    f.for_each([&](const std::string& v, const Counter& c) { got[v] = c.value(); });
    EXPECT_EQ(got,
              (std::map<std::string, std::uint64_t>{{"a", 2}, {"b", 1}, {"c", 1}, {"other", 3}}));
}

TEST(MetricsRegistry, CountersAreMonotonic) {
    FloatCounter f;
    f.inc(0.5);
    f.inc(-1.0);
    f.inc(std::nan(""));
    f.inc();
    EXPECT_DOUBLE_EQ(f.value(), 1.5);
    Counter c;
    c.inc(std::numeric_limits<std::uint64_t>::max());
    MetricsRegistry r;
    r.counter("big_total", "x").value()->inc(std::numeric_limits<std::uint64_t>::max());
    EXPECT_NE(r.render().find("big_total 18446744073709551615\n"), std::string::npos);
}

TEST(MetricsRegistry, ConcurrentUpdatesSumExactly) {
    MetricsRegistry r;
    Counter& c = *r.counter("c_total", "x").value();
    FloatCounter& fc = *r.float_counter("fc_total", "x").value();
    Gauge& g = *r.gauge("g", "x").value();
    CounterFamily& fam = *r.counter_family("fam_total", "x", "k").value();
    const double bounds[] = {0.25, 0.5, 0.75};
    Histogram& h = *r.histogram("h", "x", bounds).value();
    constexpr int threads = 8, each = 20000;
    std::atomic<bool> done{false};
    std::string parse_error;
    std::thread reader([&] {
        while (!done) {
            if (auto p = parse(r.render()); !p) {
                parse_error = p.error();
                return;
            }
        }
    });
    std::vector<std::thread> pool;
    for (int t = 0; t < threads; ++t) {
        pool.emplace_back([&] {
            for (int i = 0; i < each; ++i) {
                c.inc();
                fc.inc(0.5);
                g.add(2.0);
                g.sub(1.0);
                fam.with(std::to_string(i % 4)).inc();
                h.observe((i % 4) * 0.25);  // 0, 0.25, 0.5, 0.75: one per bucket below +Inf
            }
        });
    }
    for (auto& th : pool)
        th.join();
    done = true;
    reader.join();
    EXPECT_EQ(parse_error, "");
    constexpr std::uint64_t total = std::uint64_t{threads} * each;
    EXPECT_EQ(c.value(), total);
    EXPECT_EQ(fc.value(), 0.5 * total);  // exact: halves sum exactly in a double
    EXPECT_EQ(g.value(), static_cast<double>(total));
    std::uint64_t fam_sum = 0;
    fam.for_each([&](const std::string&, const Counter& x) {
        EXPECT_EQ(x.value(), total / 4);
        fam_sum += x.value();
    });
    EXPECT_EQ(fam_sum, total);
    const auto s = h.snapshot();
    EXPECT_EQ(s.cumulative, (std::vector<std::uint64_t>{total / 2, 3 * total / 4, total, total}));
    EXPECT_DOUBLE_EQ(s.sum, 0.375 * total);
}

TEST(ServerMetrics, RendersEveryFamilyParseably) {
    ServerMetrics m;
    m.frames_total.with("interactive").inc(3);
    m.render_seconds.observe(std::chrono::milliseconds(12));
    m.queue_seconds.observe(0.0001);
    m.server_seconds.observe(9.0);
    m.bytes_out_total.inc(1000);
    m.messages_in_total.with("update").inc();
    m.errors_total.with("busy").inc();
    m.rate_limited_total.inc();
    m.connections.inc();
    m.sessions.inc();
    m.datasets_resident.set(2);
    m.gpu_bytes.set(3.5 * 1024 * 1024 * 1024);
    m.cpu_bytes.add(1e6);
    m.loads_total.with("ok").inc();
    const std::string text = m.render();
    const auto fams = parse(text);
    ASSERT_TRUE(fams) << fams.error() << "\n" << text;

    const std::map<std::string, std::string> want = {
        {"tensorcast_frames_total", "counter"},
        {"tensorcast_frame_stage_seconds", "histogram"},
        {"tensorcast_frame_server_seconds", "histogram"},
        {"tensorcast_bytes_out_total", "counter"},
        {"tensorcast_messages_in_total", "counter"},
        {"tensorcast_errors_total", "counter"},
        {"tensorcast_rate_limited_total", "counter"},
        {"tensorcast_connections", "gauge"},
        {"tensorcast_sessions", "gauge"},
        {"tensorcast_datasets_resident", "gauge"},
        {"tensorcast_gpu_bytes", "gauge"},
        {"tensorcast_cpu_bytes", "gauge"},
        {"tensorcast_loads_total", "counter"},
        {"process_start_time_seconds", "gauge"},
        {"tensorcast_frames_replaced_total", "counter"},
        {"tensorcast_render_queue", "gauge"},
        {"tensorcast_encode_queue", "gauge"}};
    EXPECT_EQ(fams->size(), want.size());
    for (const auto& [name, type] : want) {
        const ParsedFamily* f = find_family(*fams, name);
        ASSERT_NE(f, nullptr) << name;
        EXPECT_EQ(f->type, type) << name;
        EXPECT_FALSE(f->help.empty()) << name;
    }

    // Made up front, so they show as 0 before the first event.
    const ParsedFamily* frames = find_family(*fams, "tensorcast_frames_total");
    std::map<std::string, double> levels;
    for (const auto& s : frames->samples)
        levels[s.label("level")] = s.value;
    EXPECT_EQ(levels, (std::map<std::string, double>{
                          {"full", 0}, {"interactive", 3}, {"lossless", 0}, {"on_demand", 0}}));
    std::set<std::string> stages, codes, types;
    for (const auto& s : find_family(*fams, "tensorcast_frame_stage_seconds")->samples)
        stages.insert(s.label("stage"));
    EXPECT_EQ(stages, (std::set<std::string>{"encode", "queue", "readback", "render"}));
    for (const auto& s : find_family(*fams, "tensorcast_errors_total")->samples)
        codes.insert(s.label("code"));
    EXPECT_TRUE(codes.contains("busy") && codes.contains("internal") && codes.contains("bad_json"));
    for (const auto& s : find_family(*fams, "tensorcast_messages_in_total")->samples)
        types.insert(s.label("type"));
    EXPECT_TRUE(types.contains("hello") && types.contains("render"));

    // Buckets from 1 ms to 5 s.
    const auto& b = ServerMetrics::kLatencyBuckets;
    EXPECT_EQ(b[0], 0.001);
    EXPECT_EQ(std::end(b)[-1], 5.0);
    EXPECT_NE(text.find("tensorcast_frame_stage_seconds_bucket{stage=\"queue\",le=\"0.001\"} 1\n"),
              std::string::npos);
    EXPECT_NE(text.find("tensorcast_frame_stage_seconds_bucket{stage=\"render\",le=\"0.015\"} 1\n"),
              std::string::npos);
    EXPECT_NE(text.find("tensorcast_frame_server_seconds_bucket{le=\"5\"} 0\n"), std::string::npos);
    EXPECT_NE(text.find("tensorcast_frame_server_seconds_count 1\n"), std::string::npos);
    EXPECT_NE(text.find("tensorcast_gpu_bytes 3758096384\n"), std::string::npos);

    const double start = find_family(*fams, "process_start_time_seconds")->samples.at(0).value;
    const double now =
        std::chrono::duration<double>(std::chrono::system_clock::now().time_since_epoch()).count();
    EXPECT_GT(start, now - 60);
    EXPECT_LE(start, now);
}

}  // namespace
}  // namespace tc
