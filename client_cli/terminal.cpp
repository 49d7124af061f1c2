#include "terminal.hpp"

#include <fmt/format.h>
#include <poll.h>
#include <signal.h>
#include <termios.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>

namespace tc::cli {

std::atomic<int> g_quit_signal{0};

namespace {

// The saved terminal state, for the destructor and the signal handlers (which may only call
// async-signal-safe functions: tcsetattr is one).
int g_fd = -1;
termios g_saved{};
termios g_raw{};
std::atomic<bool> g_active{false};

extern "C" void on_quit_signal(int sig) {
    g_quit_signal.store(sig);
}

extern "C" void on_stop_signal(int) {
    // Ctrl-Z: give the shell its terminal back, then stop for real.
    if (g_active.load())
        ::tcsetattr(g_fd, TCSAFLUSH, &g_saved);
    ::signal(SIGTSTP, SIG_DFL);
    ::raise(SIGTSTP);
}

extern "C" void on_continue_signal(int) {
    if (g_active.load())
        ::tcsetattr(g_fd, TCSAFLUSH, &g_raw);
    struct sigaction sa {};
    sa.sa_handler = on_stop_signal;
    ::sigemptyset(&sa.sa_mask);
    ::sigaction(SIGTSTP, &sa, nullptr);
}

}  // namespace

void handle_quit_signals() {
    struct sigaction sa {};
    sa.sa_handler = on_quit_signal;
    ::sigemptyset(&sa.sa_mask);
    for (int sig : {SIGINT, SIGTERM, SIGHUP})
        ::sigaction(sig, &sa, nullptr);
    ::signal(SIGPIPE, SIG_IGN);
}

std::expected<std::unique_ptr<RawTerminal>, std::string> RawTerminal::enter(int fd) {
    if (!::isatty(fd))
        return std::unexpected("not a terminal");
    if (::tcgetattr(fd, &g_saved) != 0)
        return std::unexpected(fmt::format("tcgetattr: {}", std::strerror(errno)));
    g_raw = g_saved;
    g_raw.c_lflag &= static_cast<tcflag_t>(~(ICANON | ECHO));  // ISIG stays: Ctrl-C works
    g_raw.c_iflag &= static_cast<tcflag_t>(~(IXON | ICRNL));
    g_raw.c_cc[VMIN] = 0;
    g_raw.c_cc[VTIME] = 0;
    if (::tcsetattr(fd, TCSAFLUSH, &g_raw) != 0)
        return std::unexpected(fmt::format("tcsetattr: {}", std::strerror(errno)));
    g_fd = fd;
    g_active.store(true);
    struct sigaction stop {};
    stop.sa_handler = on_stop_signal;
    ::sigemptyset(&stop.sa_mask);
    ::sigaction(SIGTSTP, &stop, nullptr);
    struct sigaction cont {};
    cont.sa_handler = on_continue_signal;
    ::sigemptyset(&cont.sa_mask);
    ::sigaction(SIGCONT, &cont, nullptr);
    return std::unique_ptr<RawTerminal>(new RawTerminal());
}

RawTerminal::~RawTerminal() {
    if (g_active.exchange(false))
        ::tcsetattr(g_fd, TCSAFLUSH, &g_saved);
    ::signal(SIGTSTP, SIG_DFL);
    ::signal(SIGCONT, SIG_DFL);
}

std::expected<std::string, std::string> read_available(int fd, int wait_ms, bool& eof) {
    eof = false;
    pollfd p{fd, POLLIN, 0};
    const int n = ::poll(&p, 1, wait_ms);
    if (n < 0) {
        if (errno == EINTR)
            return std::string();
        return std::unexpected(fmt::format("poll: {}", std::strerror(errno)));
    }
    if (n == 0)
        return std::string();
    char buf[256];
    const ssize_t got = ::read(fd, buf, sizeof buf);
    if (got < 0) {
        if (errno == EINTR || errno == EAGAIN)
            return std::string();
        return std::unexpected(fmt::format("read: {}", std::strerror(errno)));
    }
    if (got == 0) {
        eof = true;
        return std::string();
    }
    return std::string(buf, static_cast<std::size_t>(got));
}

}  // namespace tc::cli
