#!/usr/bin/env bash
# The test command: bootstrap, lint, then the whole suite (slow cases included).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/bootstrap.sh
.venv/bin/ruff check .
exec .venv/bin/python -m pytest -q -ra test "$@"
