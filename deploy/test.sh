#!/usr/bin/env bash
# Quick start (2): set up this machine, build, and run the whole test suite:
#   - style check (clang-format),
#   - a warnings-as-errors build with every test: unit, protocol, GL (llvmpipe), end to end,
#     and a benchmark smoke run,
#   - an AddressSanitizer + UndefinedBehaviorSanitizer build of everything that needs no GL
#     context (unit and protocol tests), run under the sanitizers,
#   - a short libFuzzer run of the volume header and gradient-table parsers (tests/fuzz/run.sh).
set -euo pipefail
cd "$(dirname "$0")/.."
bash deploy/setup.sh

echo "== style (clang-format)"
mapfile -t sources < <(git ls-files '*.cpp' '*.hpp' 2>/dev/null || find . -path ./build\* -prune -o \( -name '*.cpp' -o -name '*.hpp' \) -print)
clang-format --dry-run -Werror "${sources[@]}"

jobs=$(nproc)
echo "== build (warnings are errors)"
bash deploy/build.sh -DTENSORCAST_WERROR=ON
echo "== build with ASan + UBSan (GL-free targets)"
TENSORCAST_BUILD_DIR=build-asan bash deploy/build.sh -DTENSORCAST_WERROR=ON -DTENSORCAST_SANITIZE=ON \
    -DCMAKE_BUILD_TYPE=Debug -DTENSORCAST_BUILD_BENCHMARKS=OFF

# GL tests must not skip here: the suite is only meaningful with a real context.
export TENSORCAST_REQUIRE_GL=1
echo "== tests under ASan + UBSan"
ctest --test-dir build-asan --output-on-failure -j "$jobs" --timeout 300
echo "== fuzz (libFuzzer, clang 19: NIfTI/NRRD headers, gradient tables; ~1 min)"
bash tests/fuzz/run.sh
echo "== all tests"
ctest --test-dir build --output-on-failure -j "$jobs" --timeout 300
