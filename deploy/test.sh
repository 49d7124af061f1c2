#!/usr/bin/env bash
# Quick start (2): set up this machine, build, and run the whole test suite:
#   - style check (clang-format),
#   - an AddressSanitizer + UndefinedBehaviorSanitizer build of everything that needs no GL
#     context, with the tests that need none (unit, numerics, protocol, schemas), run under the
#     sanitizers: those tests run there only,
#   - a short libFuzzer run of what reaches the server from outside: volume headers, gradient
#     tables, client messages, scene patches, whole server sessions (tests/fuzz/run.sh),
#   - a warnings-as-errors optimized build of everything, with the tests that need a GL context
#     (llvmpipe) or the built binaries: GL, end to end, benchmark smoke runs.
# Each phase's line gives the seconds since the start; a table of them closes the run.
set -euo pipefail
cd "$(dirname "$0")/.."

phases=()
phase_start=$SECONDS
phase_name=""
phase() {  # phase NAME: ends the running phase (if any) and starts NAME
    if [[ -n $phase_name ]]; then
        phases+=("$(printf '%5d s  %s' $((SECONDS - phase_start)) "$phase_name")")
    fi
    phase_name=$1
    phase_start=$SECONDS
    [[ -n $phase_name ]] && echo "== $phase_name (elapsed ${SECONDS} s)"
    return 0
}
summary() {
    local rc=$?
    phase ""
    echo "== phases (exit $rc after ${SECONDS} s)"
    printf '%s\n' "${phases[@]}"
}
trap summary EXIT

phase "setup (Debian packages)"
bash deploy/setup.sh

phase "style (clang-format)"
mapfile -t sources < <(git ls-files '*.cpp' '*.hpp' 2>/dev/null || find . -path ./build\* -prune -o \( -name '*.cpp' -o -name '*.hpp' \) -print)
clang-format --dry-run -Werror "${sources[@]}"

jobs=$(nproc)
# The three builds are independent, so they run at the same time: each one's last long compile
# then overlaps the others' work instead of leaving a core idle. Each writes its output to
# build*/build.log, printed when all are done.
#   build/        warnings as errors, every target but the GL-free tests (TENSORCAST_GL_FREE_TESTS
#                 off: build-asan has them); debug information is line tables only (-g1: enough
#                 for backtraces) instead of -g, which cost a quarter of its time
#   build-asan/   ASan + UBSan (Debug, -O0 -g1), warnings as errors, the GL-free targets and tests
#   build-fuzz/   the libFuzzer targets (clang 19), fuzzed below
# The GCC builds use precompiled headers (cmake/precompiled_headers.cmake), and ctest runs each
# GoogleTest binary whole (TENSORCAST_TEST_PER_CASE off: a test process costs ~0.4 s to start).
phase "builds: warnings as errors, ASan + UBSan (GL-free targets), libFuzzer; at once"
timed() {  # timed LOG CMD...: runs CMD with its output in LOG, and adds its time and status there
    local log=$1 start=$SECONDS rc=0
    shift
    "$@" >"$log" 2>&1 || rc=$?
    echo "(done in $((SECONDS - start)) s, exit $rc)" >>"$log"
    return $rc
}
mkdir -p build build-asan build-fuzz
timed build/build.log bash deploy/build.sh -DTENSORCAST_WERROR=ON -DTENSORCAST_PCH=ON \
    "-DCMAKE_CXX_FLAGS_RELWITHDEBINFO=-O2 -g1 -DNDEBUG" -DTENSORCAST_GL_FREE_TESTS=OFF \
    -DTENSORCAST_TEST_PER_CASE=OFF &
main_pid=$!
timed build-asan/build.log env TENSORCAST_BUILD_DIR=build-asan bash deploy/build.sh \
    -DTENSORCAST_WERROR=ON -DTENSORCAST_SANITIZE=ON -DCMAKE_BUILD_TYPE=Debug \
    "-DCMAKE_CXX_FLAGS_DEBUG=-O0 -g1" -DTENSORCAST_BUILD_BENCHMARKS=OFF -DTENSORCAST_PCH=ON \
    -DTENSORCAST_TEST_PER_CASE=OFF &
asan_pid=$!
timed build-fuzz/build.log bash tests/fuzz/run.sh --build-only &
fuzz_pid=$!
failed=()
for b in main:build asan:build-asan fuzz:build-fuzz; do
    pid_var=${b%%:*}_pid
    dir=${b#*:}
    echo "-- $dir/build.log"
    wait "${!pid_var}" || failed+=("$dir")
    cat "$dir/build.log"
done
if [[ ${#failed[@]} -gt 0 ]]; then
    echo "test.sh: build failed: ${failed[*]}"
    exit 1
fi

# GL tests must not skip here: the suite is only meaningful with a real context.
export TENSORCAST_REQUIRE_GL=1
phase "unit, numerics, protocol and schema tests under ASan + UBSan"
ctest --test-dir build-asan --output-on-failure -j "$jobs" --timeout 300
phase "fuzz (libFuzzer, clang 19: volume headers, gradients, messages, scene patches, server; ~1 min)"
bash tests/fuzz/run.sh
phase "GL, end-to-end and benchmark smoke tests"
ctest --test-dir build --output-on-failure -j "$jobs" --timeout 300
