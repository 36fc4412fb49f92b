#!/usr/bin/env bash
# The demo: set up, simulate one capture, validate it, and build what the pipeline can.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
PRESET=${PRESET:-small}
OUT=${OUT:-demo}
rigdata simulate "$OUT/captures" --count 1 --seed 0 --preset "$PRESET"
CAP="$OUT/captures/sim-$PRESET-s0-0000"
rigdata validate "$CAP"
echo "demo: capture in $CAP; preview: $CAP/truth/preview.png"
