#!/usr/bin/env bash
# The demo: set up, simulate one capture, validate it, build its ground truth, rectify the centre pair,
# its occlusion masks, audit it, pack and verify it, export it (Middlebury), and import the same capture from the phones' raw layout.
#   PRESET=paper PIPELINE=pipelines/du2net.toml bash scripts/demo.sh   # the paper's settings
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
PRESET=${PRESET:-small}
PIPELINE=${PIPELINE:-pipelines/fast.toml}
OUT=${OUT:-demo}
rigdata simulate "$OUT/captures" --count 1 --seed 0 --preset "$PRESET"
CAP="$OUT/captures/sim-$PRESET-s0-0000"
rigdata validate "$CAP"
rigdata build-gt "$CAP" -o "$OUT/work" --pipeline "$PIPELINE"
rigdata rectify "$OUT/work" --pipeline "$PIPELINE"
rigdata occlusion "$OUT/work" --pipeline "$PIPELINE"
rigdata audit "$OUT/work" --truth "$CAP/truth"
rigdata pack "$OUT/work" -o "$OUT/shards"
rigdata verify "$OUT/shards"
rigdata export "$OUT/work" --format middlebury -o "$OUT/export"
# the same capture as the phones would give it, imported
rigdata simulate "$OUT/phones" --count 1 --seed 0 --preset "$PRESET" --layout phones
rigdata import "$OUT/phones/sim-$PRESET-s0" -o "$OUT/imported"
rigdata validate "$OUT"/imported/sim-"$PRESET"-s0-*
echo "demo: capture $CAP (preview: $CAP/truth/preview.png)"
echo "demo: shards in $OUT/shards (index.json); Middlebury-format export in $OUT/export"
echo "demo: the phones' raw layout in $OUT/phones, imported into $OUT/imported"
echo "demo: ground truth in $OUT/work: sfm/ mvs/ confidence/ rectify/ occlusion/ (each with preview.png)"
