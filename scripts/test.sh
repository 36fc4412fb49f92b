#!/usr/bin/env bash
# The test command: set up, then run the default test suite (slow tests excluded; run them
# with: python3 -m pytest -m slow).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec "${PYTHON:-python3}" -m pytest -q "$@"
