#pragma once
// The terminal for `tensorcast drive`: raw (unbuffered, no echo) keyboard input that is
// restored on every way out (normal return, exceptions, SIGINT/SIGTERM/SIGHUP, and around
// Ctrl-Z), and a non-blocking read of what was typed (or piped in).

#include <atomic>
#include <expected>
#include <memory>
#include <string>

namespace tc::cli {

/// Set by SIGINT, SIGTERM and SIGHUP once handle_quit_signals() ran: the loop should end.
extern std::atomic<int> g_quit_signal;
/// Installs the handlers that set g_quit_signal (instead of killing the process).
void handle_quit_signals();

class RawTerminal {
  public:
    /// Puts the terminal on `fd` into raw mode (keys arrive one by one, no echo; Ctrl-C still
    /// sends SIGINT). Fails when fd is not a terminal.
    static std::expected<std::unique_ptr<RawTerminal>, std::string> enter(int fd);
    ~RawTerminal();
    RawTerminal(const RawTerminal&) = delete;
    RawTerminal& operator=(const RawTerminal&) = delete;

  private:
    RawTerminal() = default;
};

/// Reads what is available on `fd` without blocking (waits at most `wait_ms`). Returns the
/// bytes (possibly none); `eof` is set at end of input.
std::expected<std::string, std::string> read_available(int fd, int wait_ms, bool& eof);

}  // namespace tc::cli
