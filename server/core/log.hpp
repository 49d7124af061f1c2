#pragma once
// Thread-safe logging to stderr (stdout is reserved for the server's address line), one line per
// record, as text (`2026-12-12T21:30:00.123Z info message`) or JSON
// (`{"ts":"2026-12-12T21:30:00.123Z","level":"info","msg":"message"}`), plus audit records that
// are written whatever the level and may also be appended to an audit file.

#include <fmt/format.h>

#include <chrono>
#include <expected>
#include <filesystem>
#include <functional>
#include <initializer_list>
#include <string>
#include <string_view>
#include <utility>

namespace tc {

enum class LogLevel { debug, info, warn, error };
enum class LogFormat { text, json };

std::string_view to_string(LogLevel level);

void set_log_level(LogLevel level);
LogLevel log_level();
void set_log_format(LogFormat format);
LogFormat log_format();

/// Writes one record at `level` (dropped when below the level set). In text, control characters
/// in `text` are escaped (`\n`, `\r`, `\xHH`) so that one record stays one line.
void log_line(LogLevel level, std::string_view text);

/// Where the lines go: each call gets one complete line, with its trailing newline, under the
/// log's lock, so it must not log itself. An empty function restores the default (stderr).
/// Meant for tests.
using LogSink = std::function<void(std::string_view line)>;
void set_log_sink(LogSink sink);

/// Appends every audit record also to `path` (created if missing, flushed per line); an empty
/// path closes the audit file. The previous file stays in use when `path` cannot be opened.
std::expected<void, std::string> set_audit_file(const std::filesystem::path& path);

/// One field of an audit record: key (letters, digits, `_`, `-`, `.`; other characters become
/// `_`) and value.
using AuditField = std::pair<std::string_view, std::string>;

/// Writes an audit record whatever the level: text
/// `ts=2026-12-12T21:30:00.123Z audit event=dataset_open who=dr-lee client="a b"` (logfmt), or
/// JSON `{"ts":"...","audit":true,"event":"dataset_open","who":"dr-lee","client":"a b"}`. Field
/// keys `ts`, `audit` and `event` are written as `_ts`, `_audit` and `_event`.
void log_audit(std::string_view event, std::initializer_list<AuditField> fields);

/// The pieces, for tests and other writers.
/// `2026-12-12T21:30:00.123Z` (UTC, milliseconds).
std::string format_log_timestamp(std::chrono::system_clock::time_point t);
/// The inside of a JSON string (no quotes): `"`, `\` and control characters escaped, invalid
/// UTF-8 replaced by U+FFFD.
std::string json_escape(std::string_view s);
/// A logfmt value: as is when it is non-empty and has no space, `"`, `=`, `\` or control
/// character; otherwise quoted with JSON escapes.
std::string logfmt_value(std::string_view s);

template <class... Args>
void log_info(fmt::format_string<Args...> fmt, Args&&... args) {
    if (LogLevel::info >= log_level())
        log_line(LogLevel::info, fmt::format(fmt, std::forward<Args>(args)...));
}
template <class... Args>
void log_warn(fmt::format_string<Args...> fmt, Args&&... args) {
    if (LogLevel::warn >= log_level())
        log_line(LogLevel::warn, fmt::format(fmt, std::forward<Args>(args)...));
}
template <class... Args>
void log_error(fmt::format_string<Args...> fmt, Args&&... args) {
    if (LogLevel::error >= log_level())
        log_line(LogLevel::error, fmt::format(fmt, std::forward<Args>(args)...));
}
template <class... Args>
void log_debug(fmt::format_string<Args...> fmt, Args&&... args) {
    if (LogLevel::debug >= log_level())
        log_line(LogLevel::debug, fmt::format(fmt, std::forward<Args>(args)...));
}

}  // namespace tc
