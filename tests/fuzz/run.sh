#!/usr/bin/env bash
# Builds the libFuzzer targets (tests/fuzz) with clang 19 in their own build folder and runs each
# for a fixed time from a scratch copy of its seed corpus. Exits non-zero when a target finds a
# crash, a leak, undefined behaviour or a timeout; the reproducer's path is printed.
#   TENSORCAST_FUZZ_BUILD_DIR   build folder (default build-fuzz)
#   TENSORCAST_FUZZ_SECONDS     seconds per target (default 15: six targets, two at a time, keep
#                               the whole run at about a minute on two cores)
#   TENSORCAST_FUZZ_TARGETS     which targets (default: all six)
#   TENSORCAST_FUZZ_JOBS        targets fuzzed at the same time (default: the number of cores;
#                               each libFuzzer process but fuzz_server_session is single-threaded;
#                               the server's threads mostly wait on the network)
#   TENSORCAST_FUZZ_RUNS        also stop a target after this many executions (default: none)
#   TENSORCAST_FUZZ_KEEP        1: keep the scratch folder (grown corpora, logs) even on success
# A long run (docs/fuzzing.md): TENSORCAST_FUZZ_SECONDS=600 TENSORCAST_FUZZ_RUNS=10000000
#   TENSORCAST_FUZZ_JOBS=1 TENSORCAST_FUZZ_KEEP=1 nice -n 19 bash tests/fuzz/run.sh
# docs/fuzzing.md: the targets, their input formats, long runs and what they found.
# With --build-only it configures and builds the targets and stops (deploy/test.sh builds them
# alongside its other builds, then runs this script again for the fuzzing).
# Reproduce a finding: build-fuzz/tests/fuzz/<target> <artifact file>
set -euo pipefail
build_only=0
[[ ${1:-} == --build-only ]] && build_only=1
cd "$(dirname "$0")/../.."
root=$PWD
build=${TENSORCAST_FUZZ_BUILD_DIR:-build-fuzz}
seconds=${TENSORCAST_FUZZ_SECONDS:-15}
all_targets="fuzz_nifti_header fuzz_nrrd_header fuzz_gradients fuzz_messages fuzz_scene_patch"
all_targets+=" fuzz_server_session"
read -r -a targets <<<"${TENSORCAST_FUZZ_TARGETS:-$all_targets}"
parallel=${TENSORCAST_FUZZ_JOBS:-$(nproc)}
max_runs=${TENSORCAST_FUZZ_RUNS:-}
keep=${TENSORCAST_FUZZ_KEEP:-0}

echo "fuzz: configuring $build (clang 19)"
CC=clang-19 CXX=clang++-19 cmake -S . -B "$build" -G Ninja -DTENSORCAST_FUZZ=ON \
    -DCMAKE_BUILD_TYPE=RelWithDebInfo >"$build.configure.log" 2>&1 ||
    { cat "$build.configure.log"; exit 1; }
rm -f "$build.configure.log"
cmake --build "$build" --target "${targets[@]}"
[[ $build_only -eq 1 ]] && exit 0

scratch=$(mktemp -d "${TMPDIR:-/tmp}/tensorcast-fuzz.XXXXXX")
echo "fuzz: scratch folder $scratch (corpora, logs, artifacts; kept on failure)"
export ASAN_OPTIONS=${ASAN_OPTIONS:-detect_leaks=1:strict_string_checks=1}
export UBSAN_OPTIONS=${UBSAN_OPTIONS:-print_stacktrace=1:halt_on_error=1}
# An explicit symbolizer: the leak suppressions match function names, so without one a known
# Teem leak would be reported. llvm-symbolizer-19 comes with Debian's llvm-19 (deploy/setup.sh).
sym=$(command -v llvm-symbolizer-19 || command -v llvm-symbolizer || true)
if [[ -z $sym ]]; then
    echo "fuzz: llvm-symbolizer not found (Debian package llvm-19; run bash deploy/setup.sh)" >&2
    exit 1
fi
export ASAN_SYMBOLIZER_PATH=${ASAN_SYMBOLIZER_PATH:-$(readlink -f "$sym")}
if [[ -s tests/fuzz/lsan.supp ]]; then
    export LSAN_OPTIONS=${LSAN_OPTIONS:-suppressions=$root/tests/fuzz/lsan.supp:print_suppressions=0}
fi

# fuzz_one TARGET: one libFuzzer run; writes "exit-status seconds" to $scratch/TARGET/result.
# (Always returns 0: the caller reads the result, and a failing background job must not end the
# script under set -e.)
fuzz_one() {
    local t=$1 pattern rc=0 start
    local corpus="$scratch/$t/corpus" artifacts="$scratch/$t/artifacts/" log="$scratch/$t/log.txt"
    mkdir -p "$corpus" "$artifacts"
    cp tests/fuzz/corpus/"$t"/* "$corpus"/
    # Past findings (tests/fuzz/crashes/) join the corpus, so every run replays them first:
    # *.nii, *.nrrd and *.txt (gradient tables) by their format, the others by the target's name
    # without "fuzz_" (messages_*, scene_patch_*, server_session_*).
    case $t in
        fuzz_nifti_header) pattern='*.nii' ;;
        fuzz_nrrd_header) pattern='*.nrrd' ;;
        fuzz_gradients) pattern='*.txt' ;;
        *) pattern="${t#fuzz_}_*" ;;
    esac
    # shellcheck disable=SC2086 # the pattern is a glob
    cp tests/fuzz/crashes/$pattern "$corpus"/ 2>/dev/null || true
    local args=(-max_total_time="$seconds" -rss_limit_mb=2048 -timeout=10 -max_len=4096
                -print_final_stats=1 -artifact_prefix="$artifacts")
    [[ -n $max_runs ]] && args+=(-runs="$max_runs")
    [[ -f tests/fuzz/$t.dict ]] && args+=(-dict="tests/fuzz/$t.dict")
    # The server's threads allocate and free across inputs, so libFuzzer's per-input leak check
    # would rerun and scan nearly every input (7x slower) and blame the wrong one; LeakSanitizer
    # still checks the whole process at exit.
    [[ $t == fuzz_server_session ]] && args+=(-detect_leaks=0)
    start=$SECONDS
    TMPDIR="$scratch/$t" "$build/tests/fuzz/$t" "${args[@]}" "$corpus" >"$log" 2>&1 || rc=$?
    echo "$rc $((SECONDS - start))" >"$scratch/$t/result"
    return 0
}

# Up to $parallel targets at a time, each for the full $seconds.
for t in "${targets[@]}"; do
    while [[ $(jobs -rp | wc -l) -ge $parallel ]]; do
        wait -n || true
    done
    echo "== fuzz: $t for ${seconds} s"
    fuzz_one "$t" &
done
wait

status=0
summary=()
for t in "${targets[@]}"; do
    artifacts="$scratch/$t/artifacts/"
    log="$scratch/$t/log.txt"
    rc=1 elapsed=?
    [[ -s $scratch/$t/result ]] && read -r rc elapsed <"$scratch/$t/result"
    # (|| true: a run that fails at once prints no coverage line, and that must still be
    # reported below rather than end the script under pipefail.)
    runs=$(sed -n 's/^stat::number_of_executed_units: *//p' "$log" | tail -1 || true)
    rate=$(sed -n 's/^stat::average_exec_per_sec: *//p' "$log" | tail -1 || true)
    cov=$( (grep -aEo 'cov: [0-9]+ ft: [0-9]+' "$log" || true) | tail -1 |
        sed 's/cov: //; s/ ft: / ft /')
    line="$t: ${runs:-?} runs in $elapsed s (${rate:-?}/s), cov ${cov:-?}"
    if [[ $rc -ne 0 ]]; then
        status=1
        echo "-- $t: last lines of $log"
        tail -n 60 "$log"
        found=$(ls "$artifacts" 2>/dev/null | sed "s|^|$artifacts|" | tr '\n' ' ')
        # Replay each reproducer once with full (slow-unwound) allocation stacks: Teem and
        # nifticlib have no frame pointers, so the stacks above stop at the library.
        for a in $found; do
            echo "-- replay of $a"
            TMPDIR="$scratch/$t" ASAN_OPTIONS=$ASAN_OPTIONS:fast_unwind_on_malloc=0 \
                timeout 120 "$build/tests/fuzz/$t" "$a" 2>&1 |
                grep -a -A40 -m1 -E 'ERROR:|runtime error|invariant broken' || true
        done
        line+=" -- FAILED (exit $rc); artifact: ${found:-none}; log: $log"
    fi
    echo "$line"
    summary+=("$line")
done

echo "== fuzz summary"
printf '%s\n' "${summary[@]}"
if [[ $status -eq 0 && $keep != 1 ]]; then
    rm -rf "$scratch"
elif [[ $status -eq 0 ]]; then
    echo "fuzz: the scratch folder $scratch is kept (TENSORCAST_FUZZ_KEEP=1)"
else
    echo "fuzz: FAILED; the scratch folder $scratch is kept"
fi
exit $status
