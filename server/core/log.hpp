#pragma once
// Minimal thread-safe logging to stderr (stdout is reserved for the server's address line).

#include <fmt/format.h>
#include <string_view>

namespace tc {

enum class LogLevel { debug, info, warn, error };
void set_log_level(LogLevel level);
void log_line(LogLevel level, std::string_view text);

template <class... Args>
void log_info(fmt::format_string<Args...> fmt, Args&&... args) {
    log_line(LogLevel::info, fmt::format(fmt, std::forward<Args>(args)...));
}
template <class... Args>
void log_warn(fmt::format_string<Args...> fmt, Args&&... args) {
    log_line(LogLevel::warn, fmt::format(fmt, std::forward<Args>(args)...));
}
template <class... Args>
void log_error(fmt::format_string<Args...> fmt, Args&&... args) {
    log_line(LogLevel::error, fmt::format(fmt, std::forward<Args>(args)...));
}
template <class... Args>
void log_debug(fmt::format_string<Args...> fmt, Args&&... args) {
    log_line(LogLevel::debug, fmt::format(fmt, std::forward<Args>(args)...));
}

}  // namespace tc
