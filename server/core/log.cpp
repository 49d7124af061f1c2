#include "core/log.hpp"

#include <atomic>
#include <chrono>
#include <cstdio>
#include <ctime>

#include <fmt/chrono.h>
#include <mutex>

namespace tc {
namespace {
std::atomic<LogLevel> g_level{LogLevel::info};
std::mutex g_mutex;
}  // namespace

void set_log_level(LogLevel level) {
    g_level = level;
}

void log_line(LogLevel level, std::string_view text) {
    if (level < g_level.load())
        return;
    static constexpr const char* names[] = {"debug", "info", "warn", "error"};
    const auto now = std::chrono::system_clock::now();
    const auto ms =
        std::chrono::duration_cast<std::chrono::milliseconds>(now.time_since_epoch()).count() %
        1000;
    const std::time_t t = std::chrono::system_clock::to_time_t(now);
    const std::string line = fmt::format("{:%H:%M:%S}.{:03} [{}] {}\n", fmt::localtime(t), ms,
                                         names[static_cast<int>(level)], text);
    std::lock_guard lock(g_mutex);
    std::fputs(line.c_str(), stderr);
    std::fflush(stderr);
}

}  // namespace tc
