#!/usr/bin/env bash
# Quick start (1): set up this machine, build, and run the server on the built-in phantom.
# Extra arguments go to `tensorcast-server serve`. Without any, it serves open (no tokens) on
# loopback, 127.0.0.1:8700; give e.g. `--tokens FILE --listen 0.0.0.0:8700` to serve others.
set -euo pipefail
cd "$(dirname "$0")/.."
bash deploy/setup.sh
bash deploy/build.sh
echo
if [[ $# -eq 0 ]]; then
    set -- --open --listen 127.0.0.1:8700
fi
exec build/server/tensorcast-server serve "$@"
