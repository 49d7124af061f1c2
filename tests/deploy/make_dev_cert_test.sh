#!/usr/bin/env bash
# Tests deploy/make-dev-cert.sh: runs it into a temporary folder and checks the certificate.
# Usage: make_dev_cert_test.sh PATH/TO/make-dev-cert.sh
set -euo pipefail
script=${1:?usage: make_dev_cert_test.sh PATH/TO/make-dev-cert.sh}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
fail() {
    echo "FAIL: $*" >&2
    exit 1
}

bash "$script" --help | grep -q "Usage:" || fail "--help prints no usage"
if bash "$script" > /dev/null 2>&1; then fail "no DIR accepted"; fi
if bash "$script" --bogus "$tmp/x" > /dev/null 2>&1; then fail "unknown option accepted"; fi

dir="$tmp/certs"
bash "$script" "$dir" > "$tmp/out" 2> "$tmp/err" || fail "the script failed: $(cat "$tmp/err")"
grep -q "cert.pem" "$tmp/out" || fail "does not say what it wrote"
grep -qi "development only" "$tmp/err" || fail "no development-only warning"
[[ -f "$dir/cert.pem" && -f "$dir/key.pem" ]] || fail "cert.pem or key.pem missing"
[[ $(stat -c %a "$dir/key.pem") == 600 ]] || fail "key.pem is not private (mode $(stat -c %a "$dir/key.pem"))"
[[ -z $(find "$dir" -name '.*' -type f) ]] || fail "temporary files left behind"

text=$(openssl x509 -in "$dir/cert.pem" -noout -text)
grep -q "Subject: CN *= *localhost" <<< "$text" || fail "subject is not CN=localhost"
grep -q "Issuer: CN *= *localhost" <<< "$text" || fail "not self-signed"
grep -q "DNS:localhost" <<< "$text" || fail "no DNS:localhost in subjectAltName"
grep -q "IP Address:127.0.0.1" <<< "$text" || fail "no IP:127.0.0.1 in subjectAltName"
grep -Eq "IP Address:(0:0:0:0:0:0:0:1|::1)" <<< "$text" || fail "no IP:::1 in subjectAltName"
grep -Eq "NIST CURVE: P-256|ASN1 OID: prime256v1" <<< "$text" || fail "not EC P-256"
openssl verify -CAfile "$dir/cert.pem" "$dir/cert.pem" > /dev/null || fail "signature does not verify"
# Valid now and for (about) 30 days: still valid in 29, expired in 31.
openssl x509 -in "$dir/cert.pem" -noout -checkend $((29 * 86400)) > /dev/null ||
    fail "expires within 29 days"
if openssl x509 -in "$dir/cert.pem" -noout -checkend $((31 * 86400)) > /dev/null; then
    fail "valid beyond 31 days"
fi
# The key belongs to the certificate.
[[ $(openssl x509 -in "$dir/cert.pem" -noout -pubkey) == $(openssl pkey -in "$dir/key.pem" -pubout) ]] ||
    fail "key.pem does not match cert.pem"

# Refuses to overwrite; --force does.
before=$(openssl x509 -in "$dir/cert.pem" -noout -fingerprint -sha256)
if bash "$script" "$dir" > /dev/null 2> "$tmp/err"; then fail "overwrote existing files"; fi
grep -q -- "--force" "$tmp/err" || fail "the refusal does not mention --force"
[[ $(openssl x509 -in "$dir/cert.pem" -noout -fingerprint -sha256) == "$before" ]] ||
    fail "the refusal changed cert.pem"
rm "$dir/cert.pem"
if bash "$script" "$dir" > /dev/null 2>&1; then fail "overwrote an existing key.pem"; fi
bash "$script" --force "$dir" > /dev/null 2>&1 || fail "--force failed"
after=$(openssl x509 -in "$dir/cert.pem" -noout -fingerprint -sha256)
[[ "$after" != "$before" ]] || fail "--force did not make a new certificate"
echo "make-dev-cert: all checks passed"
