#!/usr/bin/env bash
# Quick start (1): set up this machine, build, and run the server on the built-in phantom.
# Extra arguments go to `tensorcast-server serve` (default --listen 127.0.0.1:8700).
set -euo pipefail
cd "$(dirname "$0")/.."
bash deploy/setup.sh
bash deploy/build.sh
echo
exec build/server/tensorcast-server serve "$@"
