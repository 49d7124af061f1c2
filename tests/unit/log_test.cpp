#include "core/log.hpp"

#include <gtest/gtest.h>
#include <unistd.h>

#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <regex>
#include <string>
#include <thread>
#include <vector>

namespace tc {
namespace {

using namespace std::chrono;

const std::string ts_pattern = R"(\d{4}-\d{2}-\d{2}T\d{2}:\d{2}:\d{2}\.\d{3}Z)";

/// Captures every line; restores the log's defaults afterwards.
class LogTest : public ::testing::Test {
  protected:
    void SetUp() override {
        set_log_sink([this](std::string_view line) { lines.emplace_back(line); });
    }
    void TearDown() override {
        set_log_sink({});
        set_log_level(LogLevel::info);
        set_log_format(LogFormat::text);
        ASSERT_TRUE(set_audit_file({}));
    }
    std::vector<std::string> lines;
};

std::vector<std::string> read_lines(const std::filesystem::path& path) {
    std::ifstream in(path);
    std::vector<std::string> out;
    for (std::string l; std::getline(in, l);)
        out.push_back(l);
    return out;
}

std::filesystem::path temp_file(const std::string& name) {
    const auto dir =
        std::filesystem::temp_directory_path() / ("tc_log_test_" + std::to_string(::getpid()));
    std::filesystem::create_directories(dir);
    const auto p = dir / name;
    std::filesystem::remove(p);
    return p;
}

TEST(LogTimestamp, Iso8601UtcWithMilliseconds) {
    const sys_days day = year{2026} / December / 12;
    EXPECT_EQ(format_log_timestamp(day + 21h + 30min + 0s + 123ms), "2026-12-12T21:30:00.123Z");
    EXPECT_EQ(format_log_timestamp(sys_days{year{2024} / February / 29} + 999ms),
              "2024-02-29T00:00:00.999Z");
    // Sub-millisecond parts are truncated, not rounded.
    EXPECT_EQ(format_log_timestamp(day + 1s + 999us), "2026-12-12T00:00:01.000Z");
    // Before the epoch the milliseconds still count forwards within the second.
    EXPECT_EQ(format_log_timestamp(system_clock::time_point{} - 1ms), "1969-12-31T23:59:59.999Z");
}

TEST(LogEscape, Json) {
    EXPECT_EQ(json_escape("plain"), "plain");
    EXPECT_EQ(json_escape(R"(a"b\c)"), R"(a\"b\\c)");
    EXPECT_EQ(json_escape("l1\nl2\r\t\b\f"), R"(l1\nl2\r\t\b\f)");
    EXPECT_EQ(json_escape(std::string_view("\x01\x1f\0", 3)), R"(\u0001\u001f\u0000)");
    EXPECT_EQ(json_escape("\xc3\xa9t\xc3\xa9 \xe2\x82\xac \xf0\x9f\x99\x82"),
              "\xc3\xa9t\xc3\xa9 \xe2\x82\xac \xf0\x9f\x99\x82");  // valid UTF-8 as is
    EXPECT_EQ(json_escape("a\xff"
                          "b"),
              R"(a\ufffdb)");
    EXPECT_EQ(json_escape("\xc3"), R"(\ufffd)");                      // truncated sequence
    EXPECT_EQ(json_escape("\xc0\xaf"), R"(\ufffd\ufffd)");            // overlong '/'
    EXPECT_EQ(json_escape("\xed\xa0\x80"), R"(\ufffd\ufffd\ufffd)");  // a surrogate
    EXPECT_EQ(json_escape("\xf4\x90\x80\x80"), R"(\ufffd\ufffd\ufffd\ufffd)");  // > U+10FFFF
    // Whatever the bytes, the result parses as a JSON string.
    std::string all;
    for (int c = 0; c < 256; ++c)
        all += static_cast<char>(c);
    const auto parsed = nlohmann::json::parse('"' + json_escape(all) + '"', nullptr, false);
    ASSERT_FALSE(parsed.is_discarded());
    EXPECT_TRUE(parsed.is_string());
}

TEST(LogEscape, Logfmt) {
    EXPECT_EQ(logfmt_value("dr-lee"), "dr-lee");
    EXPECT_EQ(logfmt_value("1.2.3.4:5"), "1.2.3.4:5");
    EXPECT_EQ(logfmt_value("\xc3\xa9"), "\xc3\xa9");
    EXPECT_EQ(logfmt_value(""), R"("")");
    EXPECT_EQ(logfmt_value("a b"), R"("a b")");
    EXPECT_EQ(logfmt_value("a=b"), R"("a=b")");
    EXPECT_EQ(logfmt_value(R"(say "hi")"), R"("say \"hi\"")");
    EXPECT_EQ(logfmt_value(R"(c:\x)"), R"("c:\\x")");
    EXPECT_EQ(logfmt_value("two\nlines"), R"("two\nlines")");
    // DEL, C1 controls (NEL, CSI) and the line and paragraph separators are escaped: readers
    // may break lines at them or terminals act on them.
    EXPECT_EQ(logfmt_value("\x7f"), R"("\u007f")");
    EXPECT_EQ(logfmt_value("a\xc2\x85"
                           "b"),
              R"("a\u0085b")");
    EXPECT_EQ(logfmt_value("\xe2\x80\xa8"), R"("\u2028")");
}

TEST_F(LogTest, TextLineHasTimestampAndLevel) {
    log_info("hello {}", 42);
    ASSERT_EQ(lines.size(), 1u);
    EXPECT_TRUE(std::regex_match(lines[0], std::regex(ts_pattern + " info hello 42\n")))
        << lines[0];
    log_warn("w");
    log_error("e");
    ASSERT_EQ(lines.size(), 3u);
    EXPECT_TRUE(std::regex_match(lines[1], std::regex(ts_pattern + " warn w\n"))) << lines[1];
    EXPECT_TRUE(std::regex_match(lines[2], std::regex(ts_pattern + " error e\n"))) << lines[2];
}

TEST_F(LogTest, TimestampIsNow) {
    const auto before = format_log_timestamp(system_clock::now());
    log_info("x");
    const auto after = format_log_timestamp(system_clock::now());
    ASSERT_EQ(lines.size(), 1u);
    const std::string ts = lines[0].substr(0, before.size());
    EXPECT_LE(before, ts);  // same width, so the strings order as the times
    EXPECT_LE(ts, after);
}

TEST_F(LogTest, TextEscapesControlCharactersSoARecordStaysOneLine) {
    log_info("a\nfake 2026-01-01T00:00:00.000Z error line\r\x1b[31m\tx");
    ASSERT_EQ(lines.size(), 1u);
    const std::string& l = lines[0];
    EXPECT_EQ(l.find('\n'), l.size() - 1);
    EXPECT_NE(l.find(R"( info a\nfake 2026-01-01T00:00:00.000Z error line\r\x1b[31m)"
                     "\tx\n"),
              std::string::npos)
        << l;
}

TEST_F(LogTest, LevelFilters) {
    log_debug("d1");
    set_log_level(LogLevel::debug);
    EXPECT_EQ(log_level(), LogLevel::debug);
    log_debug("d2");
    set_log_level(LogLevel::warn);
    log_info("i");
    log_warn("w");
    set_log_level(LogLevel::error);
    log_warn("w2");
    log_error("e");
    ASSERT_EQ(lines.size(), 3u);
    EXPECT_NE(lines[0].find(" debug d2"), std::string::npos);
    EXPECT_NE(lines[1].find(" warn w"), std::string::npos);
    EXPECT_NE(lines[2].find(" error e"), std::string::npos);
}

TEST_F(LogTest, JsonLines) {
    set_log_format(LogFormat::json);
    EXPECT_EQ(log_format(), LogFormat::json);
    log_warn("say \"{}\"\n\\ \x01 \xff", "hi");
    ASSERT_EQ(lines.size(), 1u);
    ASSERT_EQ(lines[0].back(), '\n');
    EXPECT_EQ(lines[0].find('\n'), lines[0].size() - 1);
    const auto j = nlohmann::json::parse(lines[0]);
    ASSERT_TRUE(j.is_object());
    EXPECT_EQ(j.size(), 3u);
    EXPECT_TRUE(std::regex_match(j.at("ts").get<std::string>(), std::regex(ts_pattern)));
    EXPECT_EQ(j.at("level"), "warn");
    EXPECT_EQ(j.at("msg"), "say \"hi\"\n\\ \x01 \xef\xbf\xbd");
    // Keys in this order, for people reading the raw lines.
    EXPECT_EQ(lines[0].rfind(R"({"ts":")", 0), 0u);
    EXPECT_NE(lines[0].find(R"(","level":"warn","msg":")"), std::string::npos);
}

TEST_F(LogTest, AuditTextIsLogfmtAndIgnoresTheLevel) {
    set_log_level(LogLevel::error);
    log_audit("dataset_open", {{"who", "dr-lee"},
                               {"role", "presenter"},
                               {"peer", "1.2.3.4:5"},
                               {"client", "x y"},
                               {"dataset", "phantom"}});
    ASSERT_EQ(lines.size(), 1u);
    EXPECT_TRUE(std::regex_match(
        lines[0], std::regex("ts=" + ts_pattern +
                             R"( audit event=dataset_open who=dr-lee role=presenter )"
                             R"(peer=1\.2\.3\.4:5 client="x y" dataset=phantom\n)")))
        << lines[0];
}

TEST_F(LogTest, AuditEscapesKeysAndValues) {
    log_audit("e v", {{"bad key=", "a\"b"}, {"event", "spoof"}, {"", "v"}, {"ok", ""}});
    ASSERT_EQ(lines.size(), 1u);
    EXPECT_NE(lines[0].find(R"( audit event="e v" bad_key_="a\"b" _event=spoof _=v ok="")"
                            "\n"),
              std::string::npos)
        << lines[0];
}

TEST_F(LogTest, AuditJson) {
    set_log_format(LogFormat::json);
    set_log_level(LogLevel::error);
    log_audit("auth_failed", {{"peer", "[::1]:4000"}, {"client", "a\"b\nc"}, {"ts", "x"}});
    ASSERT_EQ(lines.size(), 1u);
    const auto j = nlohmann::json::parse(lines[0]);
    EXPECT_TRUE(std::regex_match(j.at("ts").get<std::string>(), std::regex(ts_pattern)));
    EXPECT_EQ(j.at("audit"), true);
    EXPECT_EQ(j.at("event"), "auth_failed");
    EXPECT_EQ(j.at("peer"), "[::1]:4000");
    EXPECT_EQ(j.at("client"), "a\"b\nc");
    EXPECT_EQ(j.at("_ts"), "x");
    EXPECT_EQ(j.size(), 6u);
}

TEST_F(LogTest, AuditFileIsAppendedAndFlushedPerLine) {
    const auto path = temp_file("audit.log");
    { std::ofstream(path) << "earlier line\n"; }
    ASSERT_TRUE(set_audit_file(path));
    log_info("not audited");
    log_audit("one", {{"k", "v"}});
    // Flushed: readable before the file is closed.
    auto got = read_lines(path);
    ASSERT_EQ(got.size(), 2u);
    EXPECT_EQ(got[0], "earlier line");
    EXPECT_TRUE(std::regex_match(got[1], std::regex("ts=" + ts_pattern + " audit event=one k=v")))
        << got[1];
    set_log_format(LogFormat::json);
    log_audit("two", {});
    ASSERT_TRUE(set_audit_file({}));
    log_audit("three", {});  // closed: only the sink
    got = read_lines(path);
    ASSERT_EQ(got.size(), 3u);
    EXPECT_EQ(nlohmann::json::parse(got[2]).at("event"), "two");
    EXPECT_EQ(lines.size(), 4u);  // the sink saw everything

    // Reopening appends.
    ASSERT_TRUE(set_audit_file(path));
    log_audit("four", {});
    EXPECT_EQ(read_lines(path).size(), 4u);
    std::filesystem::remove(path);
}

TEST_F(LogTest, AuditFileThatCannotBeOpenedKeepsThePreviousOne) {
    const auto path = temp_file("audit2.log");
    ASSERT_TRUE(set_audit_file(path));
    const auto bad = path.parent_path() / "no such dir" / "audit.log";
    const auto r = set_audit_file(bad);
    ASSERT_FALSE(r);
    EXPECT_NE(r.error().find("no such dir"), std::string::npos) << r.error();
    EXPECT_NE(r.error().find("No such file"), std::string::npos) << r.error();
    log_audit("still", {});
    EXPECT_EQ(read_lines(path).size(), 1u);
    std::filesystem::remove(path);
}

TEST_F(LogTest, ConcurrentWritersNeverInterleave) {
    const auto path = temp_file("audit3.log");
    ASSERT_TRUE(set_audit_file(path));
    constexpr int threads = 8, each = 200;
    std::vector<std::thread> pool;
    for (int t = 0; t < threads; ++t) {
        pool.emplace_back([t] {
            for (int i = 0; i < each; ++i) {
                if (i % 2)
                    log_info("thread {} line {} {}", t, i, std::string(100, 'x'));
                else
                    log_audit("tick", {{"thread", std::to_string(t)}, {"i", std::to_string(i)}});
            }
        });
    }
    for (auto& th : pool)
        th.join();
    ASSERT_TRUE(set_audit_file({}));
    ASSERT_EQ(lines.size(), static_cast<std::size_t>(threads * each));
    const std::regex info(ts_pattern + R"( info thread \d line \d+ x{100}\n)");
    const std::regex audit("ts=" + ts_pattern + R"( audit event=tick thread=\d i=\d+\n)");
    for (const auto& l : lines)
        EXPECT_TRUE(std::regex_match(l, info) || std::regex_match(l, audit)) << l;
    const auto file = read_lines(path);
    EXPECT_EQ(file.size(), static_cast<std::size_t>(threads * each / 2));
    std::filesystem::remove(path);
}

}  // namespace
}  // namespace tc
