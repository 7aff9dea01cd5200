#!/usr/bin/env bash
# Set up the locked environment and run the test suite (what CI runs).
set -euo pipefail
cd "$(dirname "$0")/.."
# Tests use real system programs from Debian's packages: a Prometheus server for
# the metrics tests, chromium for the teaching station's browser tests and openssl
# for the test CA of the TLS tests (deploy/tls/make-test-certs.sh).
missing=()
command -v prometheus >/dev/null 2>&1 || missing+=(prometheus)
command -v chromium >/dev/null 2>&1 || missing+=(chromium)
command -v openssl >/dev/null 2>&1 || missing+=(openssl)
if [ "${#missing[@]}" -gt 0 ]; then
  if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive \
      apt-get install -y -qq --no-install-recommends "${missing[@]}") >/dev/null
  else
    echo "note: install Debian's ${missing[*]} package(s), or their tests will fail" >&2
  fi
fi
python3 -m pip install -q uv
# Compiled once at install: where the environment forbids writing bytecode at import
# time, every service would otherwise recompile torch (tens of seconds per start).
python3 -m uv sync --locked --compile-bytecode
# Two workers, a test file each: most tests wait on the processes they start, and a
# file's module fixtures are then built once. EARLY_TEST_WORKERS=0 runs in one process.
workers="${EARLY_TEST_WORKERS:-2}"
if [ "$workers" = 0 ]; then
  exec .venv/bin/python -m pytest "$@"
fi
exec .venv/bin/python -m pytest -n "$workers" --dist loadfile "$@"
