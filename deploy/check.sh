#!/usr/bin/env bash
# The fast loop for everyday work: the style of the changed files, an incremental build of the
# GL-free test binaries and a run of the unit, numerics and protocol tests (and the schema
# check), without sanitizers, each binary in one process and protocol_tests in shards, all at
# once. deploy/test.sh stays the gate: it adds
# the sanitizer build, the GL and end-to-end tests, the benchmark smoke runs and the fuzzers.
#
#   bash deploy/check.sh                      # build/ (or build-dev/, see below), everything
#   bash deploy/check.sh --gtest_filter=...   # passed to every test binary
#
# The build folder is $TENSORCAST_BUILD_DIR, else build/ unless deploy/test.sh configured it
# without the GL-free tests, else build-dev/ (configured here on first use, which takes a full
# build; later runs rebuild only what changed). Needs the packages of deploy/setup.sh.
# Logs: <build>/check/*.log, printed for the binaries that failed.
set -euo pipefail
cd "$(dirname "$0")/.."
start=$SECONDS

# Style of what changed since the last commit (deploy/test.sh checks every file).
mapfile -t changed < <({ git diff --name-only HEAD -- '*.cpp' '*.hpp'
    git ls-files --others --exclude-standard -- '*.cpp' '*.hpp'; } 2>/dev/null |
    while read -r f; do [[ -f $f ]] && echo "$f"; done)
if [[ ${#changed[@]} -gt 0 ]]; then
    clang-format --dry-run -Werror "${changed[@]}" || {
        echo "check: style: clang-format -i ${changed[*]}"
        exit 1
    }
fi

dir=${TENSORCAST_BUILD_DIR:-build}
if [[ -z ${TENSORCAST_BUILD_DIR:-} && -f build/CMakeCache.txt ]] &&
    grep -q '^TENSORCAST_GL_FREE_TESTS:BOOL=OFF' build/CMakeCache.txt; then
    dir=build-dev  # deploy/test.sh's build/ has no GL-free tests
fi
if [[ ! -f $dir/build.ninja ]]; then
    echo "check: configuring $dir (first use: a full build of the test binaries follows)"
    mkdir -p "$dir"
    cmake -S . -B "$dir" -G Ninja -DCMAKE_BUILD_TYPE=RelWithDebInfo -DTENSORCAST_PCH=ON \
        >"$dir/configure.log" 2>&1 || { cat "$dir/configure.log"; exit 1; }
fi

binaries=(unit_tests net_unit_tests spacemouse_tests client_unit_tests numerics_tests
    protocol_tests)
echo "check: building ${binaries[*]} scene_check in $dir"
cmake --build "$dir" --target "${binaries[@]}" scene_check
built=$SECONDS

logs=$dir/check
rm -rf "$logs"
mkdir -p "$logs"
shards=4  # protocol_tests mostly waits on sockets and timers: its shards overlap on two cores
pids=() names=()
run() {  # run NAME CMD...: in the background, output to $logs/NAME.log
    local name=$1
    shift
    "$@" >"$logs/$name.log" 2>&1 &
    pids+=($!)
    names+=("$name")
}
for b in "${binaries[@]}"; do
    [[ $b == protocol_tests ]] && continue
    run "$b" "$dir/tests/$b" --gtest_brief=1 "$@"
done
for ((i = 0; i < shards; ++i)); do
    run "protocol_tests.$i" env GTEST_TOTAL_SHARDS=$shards GTEST_SHARD_INDEX=$i \
        "$dir/tests/protocol_tests" --gtest_brief=1 "$@"
done
# Debian's python3, as tests/CMakeLists.txt uses (python3-jsonschema from deploy/setup.sh).
py=/usr/bin/python3
[[ -x $py ]] || py=python3
if [[ $# -eq 0 ]]; then
    if "$py" -c 'import jsonschema' 2>/dev/null; then
        run schema_agreement "$py" tests/protocol/schema_test.py \
            --scene-check "$dir/tests/scene_check" --protocol-dir protocol
    else
        echo "check: schema_agreement skipped (python3-jsonschema missing: bash deploy/setup.sh)"
    fi
fi

failed=()
for k in "${!pids[@]}"; do
    if ! wait "${pids[$k]}"; then
        failed+=("${names[$k]}")
    fi
done
for k in "${!names[@]}"; do
    summary=$(grep -E '^\[  PASSED  \]|^\[  FAILED  \].*tests?, listed|^\[  SKIPPED \].*tests?' \
        "$logs/${names[$k]}.log" | tr '\n' ' ' || true)
    [[ -n $summary ]] || summary=$(tail -n 1 "$logs/${names[$k]}.log")
    printf '  %-20s %s\n' "${names[$k]}" "$summary"
done
if [[ ${#failed[@]} -gt 0 ]]; then
    for n in "${failed[@]}"; do
        echo "== $n FAILED: $logs/$n.log"
        grep -E '^\[  FAILED  \]|Failure|error:' "$logs/$n.log" | head -40 || true
    done
    echo "check: FAILED (${failed[*]}) after $((SECONDS - start)) s (build $((built - start)) s)"
    exit 1
fi
echo "check: passed in $((SECONDS - start)) s (build $((built - start)) s, tests $((SECONDS - built)) s)"
