#!/usr/bin/env bash
# Runs protocol/examples/tensorcast_client.py against a real server: wss:// with a development
# certificate and a token (the stream, the saved frame, a wrong token, plain ws:// to the TLS
# port, SIGTERM), then ws:// against an --open server.
# Usage: python_client_test.sh SERVER_BIN EXAMPLE_PY MAKE_DEV_CERT_SH
# Exits 77 (ctest SKIP_RETURN_CODE) when /usr/bin/python3 lacks the websockets module.
set -euo pipefail
server_bin=${1:?usage: python_client_test.sh SERVER_BIN EXAMPLE_PY MAKE_DEV_CERT_SH}
example=${2:?usage: python_client_test.sh SERVER_BIN EXAMPLE_PY MAKE_DEV_CERT_SH}
make_cert=${3:?usage: python_client_test.sh SERVER_BIN EXAMPLE_PY MAKE_DEV_CERT_SH}
python=/usr/bin/python3

if ! "$python" -c "import websockets" 2> /dev/null; then
    echo "SKIP: $python lacks the websockets module (apt-get install python3-websockets)"
    exit 77
fi

tmp=$(mktemp -d)
server_pid=
cleanup() {
    if [[ -n "$server_pid" ]] && kill -0 "$server_pid" 2> /dev/null; then
        kill -KILL "$server_pid" 2> /dev/null || true
    fi
    rm -rf "$tmp"
}
trap cleanup EXIT
fail() {
    echo "FAIL: $*" >&2
    for f in "$tmp"/*.out "$tmp"/*.err; do
        [[ -s "$f" ]] && { echo "--- $f" >&2; tail -n 40 "$f" >&2; }
    done
    exit 1
}

# start_server NAME ARGS...: starts the server, waits for its `ready` line, sets $port.
start_server() {
    local name=$1
    shift
    "$server_bin" serve --listen 127.0.0.1:0 "$@" > "$tmp/$name.out" 2> "$tmp/$name.err" &
    server_pid=$!
    for _ in $(seq 1 300); do
        grep -q '^ready' "$tmp/$name.out" 2> /dev/null && break
        kill -0 "$server_pid" 2> /dev/null || fail "$name server exited before ready"
        sleep 0.1
    done
    grep -q '^ready' "$tmp/$name.out" || fail "$name server not ready within 30 s"
    local first
    first=$(head -n 1 "$tmp/$name.out")
    [[ "$first" =~ ^tensorcast-server\ listening\ on\ (wss?)://127\.0\.0\.1:([0-9]+)/v1$ ]] ||
        fail "unexpected first line: $first"
    scheme=${BASH_REMATCH[1]}
    port=${BASH_REMATCH[2]}
}

# stop_server NAME: SIGTERM, then the server must exit 0 within 10 s.
stop_server() {
    kill -TERM "$server_pid"
    local rc=0
    for _ in $(seq 1 100); do
        kill -0 "$server_pid" 2> /dev/null || break
        sleep 0.1
    done
    kill -0 "$server_pid" 2> /dev/null && fail "$1 server still running 10 s after SIGTERM"
    wait "$server_pid" || rc=$?
    server_pid=
    [[ $rc -eq 0 ]] || fail "$1 server exited $rc after SIGTERM"
}

# is_image FILE: the file starts with the PNG or JPEG signature.
is_image() {
    local magic
    magic=$(head -c 8 "$1" | od -An -tx1 | tr -d ' \n')
    [[ "$magic" == 89504e470d0a1a0a || "$magic" == ffd8ff* ]]
}

start=$SECONDS
"$python" "$example" --help > "$tmp/help.out" || fail "--help failed"
grep -q "TENSORCAST_TOKEN" "$tmp/help.out" || fail "--help does not mention TENSORCAST_TOKEN"

# --- wss:// with a token ---
bash "$make_cert" "$tmp/certs" > /dev/null 2>&1 || fail "make-dev-cert.sh failed"
"$server_bin" token script-author viewer > "$tmp/token.out" || fail "token failed"
token=$(sed -n 1p "$tmp/token.out")
entry=$(sed -n 2p "$tmp/token.out")
[[ -n "$token" && "$entry" == "{"* ]] || fail "token did not print a token and an entry"
echo "{\"tokens\":[$entry]}" > "$tmp/tokens.json"
start_server tls --tokens "$tmp/tokens.json" --tls-cert "$tmp/certs/cert.pem" \
    --tls-key "$tmp/certs/key.pem"
[[ "$scheme" == wss ]] || fail "the TLS server does not say wss://"
url="wss://127.0.0.1:$port/v1"

rc=0
TENSORCAST_TOKEN="$token" "$python" "$example" "$url" --ca "$tmp/certs/cert.pem" \
    --size 256x256 --seconds 2 --out "$tmp/frame.png" > "$tmp/client.out" 2> "$tmp/client.err" ||
    rc=$?
[[ $rc -eq 0 ]] || fail "the example exited $rc against $url"
out=$(cat "$tmp/client.out")
grep -q '^welcome: user=script-author role=viewer ' <<< "$out" || fail "no welcome as viewer"
grep -q '^dataset: phantom' <<< "$out" || fail "no phantom in the dataset list"
grep -q '^loaded: phantom' <<< "$out" || fail "no loaded"
grep -q '^progress: ' <<< "$out" || fail "no load progress"
grep -q '^render: frame [0-9]* lossless PNG 256x256 ' <<< "$out" || fail "no lossless 256x256 render"
[[ -s "$tmp/frame.png" ]] || fail "no saved frame"
is_image "$tmp/frame.png" || fail "the saved frame is not a PNG or JPEG"
# Interactive frames during the orbit, then the settled full and lossless frames of the last
# update.
grep -Eq '^interactive +[1-9][0-9]* ' <<< "$out" || fail "no interactive frames during the orbit"
grep -q '^final full: frame [0-9]* full JPEG 256x256 ' <<< "$out" || fail "no final full frame"
grep -q '^final lossless: frame [0-9]* lossless PNG 256x256 ' <<< "$out" ||
    fail "no final lossless frame"
# Every frame acked: the numbers run without gaps and more frames came than the 2 the server
# sends unacknowledged.
frames=$(sed -n 's/^frames: received \([0-9]*\), numbers .* without gaps, acked every frame up to [0-9]*$/\1/p' <<< "$out")
[[ -n "$frames" ]] || fail "frames line missing or with gaps"
((frames > 2)) || fail "only $frames stream frames (acks not taken?)"
[[ ! -s "$tmp/client.err" ]] || fail "the example wrote to stderr: $(cat "$tmp/client.err")"

# A wrong token: fatal unauthorized, close 4001, exit 1.
rc=0
TENSORCAST_TOKEN=not-a-token "$python" "$example" "$url" --ca "$tmp/certs/cert.pem" \
    --seconds 0 --out "$tmp/wrong.png" > "$tmp/wrong.out" 2> "$tmp/wrong.err" || rc=$?
[[ $rc -eq 1 ]] || fail "a wrong token exited $rc, not 1"
grep -Eq 'error: code=unauthorized( field=[a-z.]+)? fatal=true' "$tmp/wrong.err" || fail "no fatal unauthorized"
grep -q 'connection closed: code 4001' "$tmp/wrong.err" || fail "no close 4001"

# The token from --token-file works as the environment variable does.
printf '%s\n' "$token" > "$tmp/token.txt"
env -u TENSORCAST_TOKEN "$python" "$example" "$url" --ca "$tmp/certs/cert.pem" \
    --token-file "$tmp/token.txt" --seconds 0 --size 64x64 --out "$tmp/file.png" \
    > "$tmp/file.out" 2> "$tmp/file.err" || fail "--token-file failed"
grep -q '^welcome: user=script-author role=viewer ' "$tmp/file.out" || fail "--token-file: no welcome"

# Plain ws:// to the TLS port fails.
rc=0
TENSORCAST_TOKEN="$token" "$python" "$example" "ws://127.0.0.1:$port/v1" --seconds 0 \
    --timeout 5 --out "$tmp/plain.png" > "$tmp/plain.out" 2> "$tmp/plain.err" || rc=$?
[[ $rc -eq 1 ]] || fail "ws:// to the TLS port exited $rc, not 1"
grep -q '^welcome' "$tmp/plain.out" && fail "ws:// to the TLS port got a welcome"
grep -q 'tensorcast_client: ' "$tmp/plain.err" || fail "ws:// to the TLS port: no clear message"
# wss:// without --ca does not trust the self-signed certificate.
rc=0
TENSORCAST_TOKEN="$token" "$python" "$example" "$url" --seconds 0 --out "$tmp/untrusted.png" \
    > "$tmp/untrusted.out" 2> "$tmp/untrusted.err" || rc=$?
[[ $rc -eq 1 ]] || fail "an untrusted certificate exited $rc, not 1"
grep -qi 'certificate' "$tmp/untrusted.err" || fail "untrusted certificate: no clear message"

stop_server tls

# --- the simple case: ws:// to an --open server, no token ---
start_server open --open
[[ "$scheme" == ws ]] || fail "the open server does not say ws://"
env -u TENSORCAST_TOKEN "$python" "$example" "ws://127.0.0.1:$port/v1" --size 256x256 \
    --seconds 1 --out "$tmp/open.png" > "$tmp/open.out" 2> "$tmp/open.err" ||
    fail "the example failed against the --open server"
grep -q '^welcome: user=anonymous role=admin ' "$tmp/open.out" || fail "open: no anonymous admin"
grep -q '^final lossless: ' "$tmp/open.out" || fail "open: no final lossless frame"
is_image "$tmp/open.png" || fail "open: the saved frame is not an image"
stop_server open

echo "--- the example's output (wss://, token) ---"
cat "$tmp/client.out"
echo "python_client_test: all checks passed in $((SECONDS - start)) s"
