#include "core/log.hpp"

#include <atomic>
#include <cerrno>
#include <cstdio>
#include <cstring>
#include <ctime>
#include <mutex>

namespace tc {
namespace {

std::atomic<LogLevel> g_level{LogLevel::info};
std::atomic<LogFormat> g_format{LogFormat::text};

// Guards the sink and the audit file; held while a line is written so lines never interleave.
std::mutex g_mutex;
LogSink g_sink;
std::FILE* g_audit_file = nullptr;

constexpr char hex_digits[] = "0123456789abcdef";

void append_hex_byte(std::string& out, unsigned char c) {
    out += hex_digits[c >> 4];
    out += hex_digits[c & 0xf];
}

/// Length of the valid UTF-8 sequence at s[i] (1..4), or 0 when the bytes there are not one.
std::size_t utf8_sequence_length(std::string_view s, std::size_t i) {
    const auto b = [&](std::size_t k) { return static_cast<unsigned char>(s[k]); };
    const unsigned char c = b(i);
    if (c < 0x80)
        return 1;
    std::size_t n = 0;
    unsigned char lo = 0x80, hi = 0xbf;  // the range of the second byte
    if (c >= 0xc2 && c <= 0xdf) {
        n = 2;
    } else if (c >= 0xe0 && c <= 0xef) {
        n = 3;
        if (c == 0xe0)
            lo = 0xa0;  // overlong
        if (c == 0xed)
            hi = 0x9f;  // surrogates
    } else if (c >= 0xf0 && c <= 0xf4) {
        n = 4;
        if (c == 0xf0)
            lo = 0x90;  // overlong
        if (c == 0xf4)
            hi = 0x8f;  // above U+10FFFF
    } else {
        return 0;
    }
    if (i + n > s.size())
        return 0;
    if (b(i + 1) < lo || b(i + 1) > hi)
        return 0;
    for (std::size_t k = 2; k < n; ++k) {
        if (b(i + k) < 0x80 || b(i + k) > 0xbf)
            return 0;
    }
    return n;
}

/// The message of a text line: control characters escaped so the record stays on one line.
/// The code point of a UTF-8 sequence that is a C1 control (U+0080..U+009F) or a line or
/// paragraph separator (U+2028, U+2029); -1 for anything else.
int line_breaking_code_point(std::string_view seq) {
    const auto b = [&](std::size_t k) { return static_cast<unsigned char>(seq[k]); };
    if (seq.size() == 2 && b(0) == 0xc2 && b(1) >= 0x80 && b(1) <= 0x9f)
        return b(1);
    if (seq.size() == 3 && b(0) == 0xe2 && b(1) == 0x80 && (b(2) == 0xa8 || b(2) == 0xa9))
        return 0x2000 | (b(2) - 0x80);
    return -1;
}

std::string text_escape(std::string_view s) {
    std::string out;
    out.reserve(s.size());
    for (std::size_t i = 0; i < s.size(); ++i) {
        const char ch = s[i];
        const auto c = static_cast<unsigned char>(ch);
        if (c == '\n') {
            out += "\\n";
        } else if (c == '\r') {
            out += "\\r";
        } else if ((c < 0x20 && c != '\t') || c == 0x7f) {
            out += "\\x";
            append_hex_byte(out, c);
        } else if (c >= 0xc2 && c <= 0xe2) {
            // C1 controls (U+0080..U+009F: NEL is a line break to many readers, CSI a terminal
            // escape) and U+2028/U+2029 (line and paragraph separators), as UTF-8.
            const std::size_t n = c == 0xe2 ? 3 : 2;
            const int u = i + n <= s.size() ? line_breaking_code_point(s.substr(i, n)) : -1;
            if (u >= 0) {
                out += fmt::format("\\u{:04x}", u);
                i += n - 1;
            } else {
                out += ch;
            }
        } else {
            out += ch;
        }
    }
    return out;
}

std::string audit_key(std::string_view key) {
    if (key.empty())
        return "_";
    std::string out;
    if (key == "ts" || key == "audit" || key == "event")
        out += '_';
    for (const char c : key) {
        const bool ok = (c >= 'a' && c <= 'z') || (c >= 'A' && c <= 'Z') ||
                        (c >= '0' && c <= '9') || c == '_' || c == '-' || c == '.';
        out += ok ? c : '_';
    }
    return out;
}

void write_locked(std::string_view line) {
    if (g_sink) {
        g_sink(line);
        return;
    }
    std::fwrite(line.data(), 1, line.size(), stderr);
    std::fflush(stderr);
}

}  // namespace

std::string_view to_string(LogLevel level) {
    switch (level) {
        case LogLevel::debug:
            return "debug";
        case LogLevel::info:
            return "info";
        case LogLevel::warn:
            return "warn";
        case LogLevel::error:
            return "error";
    }
    return "?";
}

void set_log_level(LogLevel level) {
    g_level = level;
}
LogLevel log_level() {
    return g_level.load(std::memory_order_relaxed);
}
void set_log_format(LogFormat format) {
    g_format = format;
}
LogFormat log_format() {
    return g_format.load(std::memory_order_relaxed);
}

void set_log_sink(LogSink sink) {
    std::lock_guard lock(g_mutex);
    g_sink = std::move(sink);
}

std::expected<void, std::string> set_audit_file(const std::filesystem::path& path) {
    std::FILE* f = nullptr;
    if (!path.empty()) {
        // "e": O_CLOEXEC, so child processes do not inherit the descriptor.
        f = std::fopen(path.c_str(), "ae");
        if (!f) {
            const int err = errno;
            return std::unexpected(
                fmt::format("audit file {}: {}", path.string(), std::strerror(err)));
        }
    }
    std::lock_guard lock(g_mutex);
    if (g_audit_file)
        std::fclose(g_audit_file);
    g_audit_file = f;
    return {};
}

std::string format_log_timestamp(std::chrono::system_clock::time_point t) {
    using namespace std::chrono;
    const auto ms_total = floor<milliseconds>(t).time_since_epoch().count();
    auto secs = ms_total / 1000;
    auto ms = ms_total % 1000;
    if (ms < 0) {
        ms += 1000;
        secs -= 1;
    }
    const std::time_t tt = static_cast<std::time_t>(secs);
    std::tm tm{};
    gmtime_r(&tt, &tm);
    return fmt::format("{:04}-{:02}-{:02}T{:02}:{:02}:{:02}.{:03}Z", tm.tm_year + 1900,
                       tm.tm_mon + 1, tm.tm_mday, tm.tm_hour, tm.tm_min, tm.tm_sec, ms);
}

std::string json_escape(std::string_view s) {
    std::string out;
    out.reserve(s.size() + 8);
    std::size_t i = 0;
    while (i < s.size()) {
        const auto c = static_cast<unsigned char>(s[i]);
        switch (c) {
            case '"':
                out += "\\\"";
                break;
            case '\\':
                out += "\\\\";
                break;
            case '\b':
                out += "\\b";
                break;
            case '\f':
                out += "\\f";
                break;
            case '\n':
                out += "\\n";
                break;
            case '\r':
                out += "\\r";
                break;
            case '\t':
                out += "\\t";
                break;
            default:
                if (c < 0x20 || c == 0x7f) {
                    out += "\\u00";
                    append_hex_byte(out, c);
                } else if (c >= 0x80) {
                    const std::size_t n = utf8_sequence_length(s, i);
                    if (n == 0) {
                        out += "\\ufffd";
                        ++i;
                    } else if (const int u = line_breaking_code_point(s.substr(i, n)); u >= 0) {
                        // C1 controls (NEL is a line break to many readers, CSI a terminal
                        // escape) and the line and paragraph separators: escaped.
                        out += fmt::format("\\u{:04x}", u);
                        i += n;
                    } else {
                        out.append(s.substr(i, n));
                        i += n;
                    }
                    continue;
                } else {
                    out += static_cast<char>(c);
                }
        }
        ++i;
    }
    return out;
}

std::string logfmt_value(std::string_view s) {
    std::string escaped = json_escape(s);
    // json_escape changes the length exactly when it escapes something, so an unchanged length
    // means no quote, backslash, control character or invalid UTF-8.
    const bool plain = !s.empty() && escaped.size() == s.size() &&
                       s.find_first_of(" =\x7f") == std::string_view::npos;
    if (plain)
        return escaped;
    return '"' + escaped + '"';
}

void log_line(LogLevel level, std::string_view text) {
    if (level < log_level())
        return;
    const std::string ts = format_log_timestamp(std::chrono::system_clock::now());
    std::string line;
    if (log_format() == LogFormat::json) {
        line = fmt::format("{{\"ts\":\"{}\",\"level\":\"{}\",\"msg\":\"{}\"}}\n", ts,
                           to_string(level), json_escape(text));
    } else {
        line = fmt::format("{} {} {}\n", ts, to_string(level), text_escape(text));
    }
    std::lock_guard lock(g_mutex);
    write_locked(line);
}

void log_audit(std::string_view event, std::initializer_list<AuditField> fields) {
    const std::string ts = format_log_timestamp(std::chrono::system_clock::now());
    std::string line;
    if (log_format() == LogFormat::json) {
        line =
            fmt::format("{{\"ts\":\"{}\",\"audit\":true,\"event\":\"{}\"", ts, json_escape(event));
        for (const auto& [key, value] : fields)
            line += fmt::format(",\"{}\":\"{}\"", audit_key(key), json_escape(value));
        line += "}\n";
    } else {
        line = fmt::format("ts={} audit event={}", ts, logfmt_value(event));
        for (const auto& [key, value] : fields)
            line += fmt::format(" {}={}", audit_key(key), logfmt_value(value));
        line += '\n';
    }
    std::lock_guard lock(g_mutex);
    write_locked(line);
    if (g_audit_file) {
        std::fwrite(line.data(), 1, line.size(), g_audit_file);
        std::fflush(g_audit_file);
    }
}

}  // namespace tc
