#!/usr/bin/env bash
# Writes a self-signed TLS certificate for development: DIR/cert.pem and DIR/key.pem.
# EC P-256, valid 30 days, CN=localhost, subjectAltName DNS:localhost, IP:127.0.0.1, IP:::1.
# Browsers and clients will not trust it unless told to; never use it in production.
set -euo pipefail

usage() {
    cat <<USAGE
Usage: $(basename "$0") [--force] DIR

Writes DIR/cert.pem and DIR/key.pem: a self-signed certificate for development only
(EC P-256, 30 days, CN=localhost, subjectAltName DNS:localhost, IP:127.0.0.1, IP:::1).
DIR is created if missing. Existing files are not overwritten unless --force is given.

  --force   overwrite DIR/cert.pem and DIR/key.pem if they exist
  -h, --help  show this help
USAGE
}

force=0
dir=
while [[ $# -gt 0 ]]; do
    case "$1" in
        -h | --help)
            usage
            exit 0
            ;;
        --force)
            force=1
            ;;
        --)
            shift
            break
            ;;
        -*)
            echo "make-dev-cert: unknown option $1" >&2
            usage >&2
            exit 2
            ;;
        *)
            if [[ -n "$dir" ]]; then
                echo "make-dev-cert: one DIR only" >&2
                usage >&2
                exit 2
            fi
            dir=$1
            ;;
    esac
    shift
done
if [[ $# -gt 0 && -z "$dir" ]]; then
    dir=$1
    shift
fi
if [[ -z "$dir" || $# -gt 0 ]]; then
    usage >&2
    exit 2
fi

if ! command -v openssl > /dev/null; then
    echo "make-dev-cert: openssl not found (apt-get install openssl)" >&2
    exit 1
fi

cert="$dir/cert.pem"
key="$dir/key.pem"
if [[ $force -eq 0 ]]; then
    for f in "$cert" "$key"; do
        if [[ -e "$f" ]]; then
            echo "make-dev-cert: $f exists; not overwriting it (use --force)" >&2
            exit 1
        fi
    done
fi

mkdir -p "$dir"
# Write into temporary files first, so a failure leaves no half-made pair behind; the key is
# private to its owner from the start.
tmp_key=$(mktemp "$dir/.key.XXXXXX")
tmp_cert=$(mktemp "$dir/.cert.XXXXXX")
trap 'rm -f "$tmp_key" "$tmp_cert"' EXIT
chmod 600 "$tmp_key"

if ! out=$(openssl req -x509 -new -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes \
    -keyout "$tmp_key" -out "$tmp_cert" -days 30 -sha256 \
    -subj "/CN=localhost" \
    -addext "subjectAltName=DNS:localhost,IP:127.0.0.1,IP:::1" \
    -addext "basicConstraints=critical,CA:FALSE" \
    -addext "keyUsage=critical,digitalSignature" \
    -addext "extendedKeyUsage=serverAuth" 2>&1); then
    echo "$out" >&2
    echo "make-dev-cert: openssl req failed" >&2
    exit 1
fi
chmod 644 "$tmp_cert"
mv -f "$tmp_key" "$key"
mv -f "$tmp_cert" "$cert"
trap - EXIT

echo "make-dev-cert: wrote $cert and $key"
openssl x509 -in "$cert" -noout -subject -enddate -fingerprint -sha256 | sed 's/^/  /'
echo "make-dev-cert: WARNING: a self-signed certificate for development only; do not use it in" \
    "production (clients must be told to trust it)." >&2
