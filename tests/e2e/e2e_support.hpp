#pragma once
// Shared by the end-to-end tests: running a command line, the real tensorcast-server on a free
// loopback port, and temporary paths.

#include <signal.h>
#include <spawn.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <cstdio>
#include <filesystem>
#include <string>
#include <vector>

#include <fmt/format.h>

extern char** environ;

namespace tc::e2e {

struct CommandResult {
    int status = -1;
    std::string output;
};

/// Runs a command line through the shell, capturing stdout and stderr together.
inline CommandResult run(const std::string& cmd) {
    CommandResult r;
    FILE* p = ::popen((cmd + " 2>&1").c_str(), "r");
    if (!p)
        return r;
    char buf[4096];
    while (std::size_t n = std::fread(buf, 1, sizeof buf, p))
        r.output.append(buf, n);
    const int st = ::pclose(p);
    r.status = WIFEXITED(st) ? WEXITSTATUS(st) : -1;
    return r;
}

/// tensorcast-server serve on 127.0.0.1 and a free port; stopped (SIGTERM) when destroyed.
class Server {
  public:
    explicit Server(std::vector<std::string> extra = {}) {
        int out[2];
        if (::pipe(out) != 0)
            return;
        // Open (no tokens) on loopback, unless the test gives --tokens.
        const bool tokens = std::ranges::find(extra, "--tokens") != extra.end();
        std::vector<std::string> args{TENSORCAST_SERVER_BIN, "serve", "--listen", "127.0.0.1:0"};
        if (!tokens)
            args.push_back("--open");
        args.insert(args.end(), extra.begin(), extra.end());
        std::vector<char*> argv;
        for (auto& a : args)
            argv.push_back(a.data());
        argv.push_back(nullptr);
        posix_spawn_file_actions_t fa;
        posix_spawn_file_actions_init(&fa);
        posix_spawn_file_actions_adddup2(&fa, out[1], STDOUT_FILENO);
        posix_spawn_file_actions_addclose(&fa, out[0]);
        if (posix_spawn(&pid_, argv[0], &fa, nullptr, argv.data(), environ) != 0)
            pid_ = -1;
        posix_spawn_file_actions_destroy(&fa);
        ::close(out[1]);
        out_ = ::fdopen(out[0], "r");
        // The first line names the address; a second line says the server is ready.
        for (int line = 0; line < 2 && out_; ++line) {
            char buf[512];
            if (!std::fgets(buf, sizeof buf, out_))
                break;
            lines_.emplace_back(buf);
            if (line == 0) {
                const std::string l(buf);
                const auto colon = l.rfind(':');
                for (const char* scheme : {"ws", "wss"}) {
                    const std::string prefix =
                        fmt::format("tensorcast-server listening on {}://127.0.0.1:", scheme);
                    if (l.rfind(prefix, 0) == 0 && colon != std::string::npos) {
                        port_ = std::stoi(l.substr(colon + 1));
                        tls_ = std::string(scheme) == "wss";
                    }
                }
            }
            if (lines_.back().rfind("ready", 0) == 0)
                ready_ = true;
        }
    }
    ~Server() {
        if (pid_ > 0) {
            ::kill(pid_, SIGTERM);
            int st = 0;
            ::waitpid(pid_, &st, 0);
        }
        if (out_)
            std::fclose(out_);
    }
    Server(const Server&) = delete;
    Server& operator=(const Server&) = delete;
    /// Stops the server and returns its exit status (a clean SIGTERM shutdown is 0).
    int stop() {
        if (pid_ <= 0)
            return -1;
        ::kill(pid_, SIGTERM);
        int st = 0;
        ::waitpid(pid_, &st, 0);
        pid_ = -1;
        return WIFEXITED(st) ? WEXITSTATUS(st) : -1;
    }
    /// Kills the server at once (SIGKILL: no shutdown, nothing flushed), as a crash would.
    void kill_now() {
        if (pid_ <= 0)
            return;
        ::kill(pid_, SIGKILL);
        int st = 0;
        ::waitpid(pid_, &st, 0);
        pid_ = -1;
    }
    int port() const { return port_; }
    bool ready() const { return ready_; }
    /// ws://127.0.0.1:PORT, or wss:// for a server with a certificate.
    std::string url() const { return fmt::format("{}://127.0.0.1:{}", tls_ ? "wss" : "ws", port_); }
    const std::vector<std::string>& lines() const { return lines_; }

  private:
    pid_t pid_ = -1;
    FILE* out_ = nullptr;
    int port_ = 0;
    bool tls_ = false;
    bool ready_ = false;
    std::vector<std::string> lines_;
};

/// A path in the temporary folder, unique to this process.
inline std::string temp_path(const std::string& name) {
    return (std::filesystem::temp_directory_path() /
            fmt::format("tensorcast_e2e_{}_{}", ::getpid(), name))
        .string();
}

/// A fresh temporary folder, removed at the end of the test.
struct TempDir {
    explicit TempDir(const std::string& name) : path(temp_path(name)) {
        std::filesystem::remove_all(path);
        std::filesystem::create_directories(path);
    }
    ~TempDir() { std::filesystem::remove_all(path); }
    std::string operator/(const std::string& f) const {
        return (std::filesystem::path(path) / f).string();
    }
    std::string path;
};

/// How often `what` occurs in `text` (overlaps counted).
inline std::size_t count(const std::string& text, const std::string& what) {
    std::size_t n = 0;
    for (auto p = text.find(what); p != std::string::npos; p = text.find(what, p + 1))
        ++n;
    return n;
}

}  // namespace tc::e2e
