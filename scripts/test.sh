#!/usr/bin/env bash
# The test command: set up, lint, then run the default test suite (slow tests excluded; run them
# with: python3 -m pytest -m slow).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
PY=${PYTHON:-python3}
# the lint gate (configured in pyproject.toml): ruff's checks, and the code as ruff formats it
"$PY" -m ruff check .
"$PY" -m ruff format --check --quiet . || { echo "ruff format: the files above need \`ruff format .\`" >&2; exit 1; }
exec "$PY" -m pytest -q "$@"
