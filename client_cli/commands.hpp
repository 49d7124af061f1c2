#pragma once
// The subcommands of `tensorcast`. Each takes its own argv (argv[0] is its name) and returns
// the process's exit code (cli_common.hpp).

namespace tc::cli {

int render_main(int argc, char** argv);
int script_main(int argc, char** argv);
int drive_main(int argc, char** argv);
int bench_main(int argc, char** argv);
int datasets_main(int argc, char** argv);
int join_main(int argc, char** argv);
int watch_main(int argc, char** argv);

}  // namespace tc::cli
