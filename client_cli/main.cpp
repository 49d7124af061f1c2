// tensorcast: the thin client. One subcommand per task; the table below is the whole list.

#include <fmt/format.h>

#include <exception>
#include <iostream>
#include <string_view>

#include "cli_common.hpp"
#include "commands.hpp"

namespace {

struct Command {
    std::string_view name;
    std::string_view summary;
    int (*run)(int argc, char** argv);
};

constexpr Command kCommands[] = {
    {"render", "render one frame of a scene to a file", tc::cli::render_main},
    {"script", "run a file of protocol steps and expectations (regression tests)",
     tc::cli::script_main},
    {"drive", "drive the view from the keyboard; frames in a window or saved", tc::cli::drive_main},
    {"bench", "a fixed camera path: fps and motion-to-photon latency percentiles",
     tc::cli::bench_main},
    {"datasets", "list the datasets the server offers", tc::cli::datasets_main},
    {"join", "join a review session: follow it, ask for the floor, or detach", tc::cli::join_main},
    {"watch", "watch a review session (no input): frames in a window or saved",
     tc::cli::watch_main},
};

void usage_text(std::ostream& os) {
    os << "Usage: tensorcast COMMAND [options]\n\nCommands:\n";
    for (const auto& c : kCommands)
        os << fmt::format("  {:<9} {}\n", c.name, c.summary);
    os << "\n'tensorcast COMMAND --help' tells each command's options.\n\n"
          "  --help     this text\n"
          "  --version  print the version\n\n"
       << tc::cli::connect_help() << "\n"
       << tc::cli::exit_codes_help();
}

}  // namespace

int main(int argc, char** argv) {
    const std::string_view cmd = argc > 1 ? argv[1] : "";
    for (const auto& c : kCommands) {
        if (c.name != cmd)
            continue;
        // Failures are std::expected values; this only keeps a surprise (a reply of an
        // unexpected JSON type, say) from aborting without a word. One thread: nothing crosses.
        try {
            return c.run(argc - 1, argv + 1);
        } catch (const std::exception& e) {
            std::cerr << "tensorcast " << cmd << ": unexpected: " << e.what() << "\n";
            return tc::cli::kExitProtocol;
        }
    }
    if (cmd == "--version" || cmd == "version") {
        std::cout << "tensorcast " TENSORCAST_VERSION "\n";
        return tc::cli::kExitOk;
    }
    if (cmd == "--help" || cmd == "-h" || cmd == "help") {
        usage_text(std::cout);
        return tc::cli::kExitOk;
    }
    std::cerr << (cmd.empty() ? std::string("tensorcast: a command is required\n")
                              : fmt::format("tensorcast: unknown command \"{}\"\n", cmd));
    usage_text(std::cerr);
    return tc::cli::kExitUsage;
}
