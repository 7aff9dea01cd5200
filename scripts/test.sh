#!/usr/bin/env bash
# Set up the locked environment and run the test suite (what CI runs).
set -euo pipefail
cd "$(dirname "$0")/.."
# The metrics tests scrape with a real Prometheus server: Debian's package.
if ! command -v prometheus >/dev/null 2>&1; then
  if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive \
      apt-get install -y -qq --no-install-recommends prometheus) >/dev/null
  else
    echo "note: install Debian's 'prometheus' package, or the metrics test will fail" >&2
  fi
fi
python3 -m pip install -q uv
python3 -m uv sync --locked
exec .venv/bin/python -m pytest "$@"
