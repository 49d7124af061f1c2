#pragma once
// tensorcast-server serve: its command line parsed and checked into a ServeConfig (the
// network server's ServerConfig, the GPU's and the dataset store's options, the catalogue,
// where to listen), and the server run from one.

#include <chrono>
#include <cstdint>
#include <expected>
#include <string>
#include <vector>

#include "data/datasets.hpp"
#include "gl/gl_backend.hpp"
#include "net/server.hpp"

namespace tc::serve {

// tensorcast-server's exit codes (its --help).
inline constexpr int kExitOk = 0;
inline constexpr int kExitUsage = 2;
inline constexpr int kExitNoGl = 3;
inline constexpr int kExitNetwork = 4;
inline constexpr int kExitData = 5;

struct ServeConfig {
    ServerConfig server;  // tokens, TLS, limits, the ladder, bookmarks, metrics
    gl::GpuOptions gpu;
    StoreOptions store;
    std::vector<DatasetEntry> catalogue;  // beyond the built-in phantom
    std::string host;
    std::uint16_t port = 0;
    unsigned threads = 2;          // network threads
    unsigned encoder_threads = 0;  // 0: one per core beyond the render thread
    std::chrono::milliseconds shutdown_grace{5000};
    std::string interactive_preset;  // its name, for the start-up line
};

/// Parses `serve`'s options (argv[0] is "serve"), checks them, loads the tokens, the TLS
/// certificate and the catalogue and opens the bookmark database. An error is the exit code
/// (the message printed); --help prints the help and gives kExitOk.
std::expected<ServeConfig, int> parse_serve_command_line(int argc, char** argv);

/// Listens, starts the render service on the GL backend, keeps the phantom resident, prints the
/// address and how to reach it, and serves until SIGINT or SIGTERM. The exit code.
int run_server(ServeConfig config);

}  // namespace tc::serve
