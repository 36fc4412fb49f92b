#!/usr/bin/env bash
# The "dual pixels help" experiment of issue 7: a simulated dataset built with `rigdata run`,
# du2net and dc-only trained for the same steps, both evaluated on the test split.
#   OUT=dph N=64 STEPS=800 bash scripts/dp_helps.sh      (about 45 min on 2 cores)
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-dph}; N=${N:-64}; STEPS=${STEPS:-800}; LR=${LR:-5e-4}; PRESET=${PRESET:-tiny}
mkdir -p "$OUT"
rigdata -q simulate "$OUT/caps" -n "$N" -s 200 -p "$PRESET" > /dev/null
for c in "$OUT"/caps/*/; do cp "$c/truth/calibration.json" "$c/calibration.json"; done
rigdata -q run pipelines/fast-calibrated.toml "$OUT/caps" -o "$OUT/ds" --workers 2
for v in du2net dc-only; do
  rigdata -q train-reference "$OUT/ds/shards" --out "$OUT/run-$v" --variant "$v" --steps "$STEPS" --lr "$LR" \
    --log-every 20 --checkpoint-every 200
  rigdata -q evaluate --checkpoint "$OUT/run-$v/checkpoint.pt" "$OUT/ds/shards" --split test --prediction-dir "$OUT/pred-$v"
done
