"""Re-run confidence -> rectify -> occlusion on copies of finished `rigdata bench gt` work folders
with other settings, and print the benchmark's mean figures (the MVS is reused, not redone).

Usage: python3 scripts/sweep_confidence.py BENCH_BUILD_DIR PIPELINE.toml "stage.key=v;stage.key=v" ...
(BENCH_BUILD_DIR is `OUT/<label>` of a bench gt run; its captures are looked up in
`OUT/captures/`). One JSON line per setting. The README's ablation rows marked † came from it.
"""

from __future__ import annotations

import json
import logging
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

from rigdata import config
from rigdata.bench.gt import capture_metrics
from rigdata.io.layout import TruthLayout
from rigdata.stages import confidence, occlusion, rectify

KEYS = (
    "all_coverage",
    "all_within_plane",
    "right_coverage",
    "right_mae_px",
    "right_bad2",
    "left_coverage",
    "left_bad2",
    "occlusion_precision",
    "occlusion_recall",
    "right_coverage_at_99",
)


def main(build: Path, pipeline: Path, settings: list[list[str]]) -> None:
    caps = {
        p.name: p for p in (build.parent / "captures").glob("*/*") if (p / "capture.json").is_file()
    }
    for ov in settings:
        cf = config.build(pipeline, ov)
        rows = []
        for w in sorted((build / "work").iterdir()):
            tmp = Path(tempfile.mkdtemp()) / w.name
            shutil.copytree(
                w, tmp, ignore=shutil.ignore_patterns("confidence", "rectify", "occlusion")
            )
            confidence.run(cf["confidence"], tmp, progress=False)
            rectify.run(cf["rectify"], tmp, capture=caps[w.name])
            occlusion.run(cf["occlusion"], tmp)
            rows.append(capture_metrics(tmp, TruthLayout.of_capture(caps[w.name]).root))
            shutil.rmtree(tmp.parent)
        mean = {k: round(float(np.nanmean([r.get(k, np.nan) for r in rows])), 4) for k in KEYS}
        print(json.dumps({"settings": ov, **mean}), flush=True)


if __name__ == "__main__":
    logging.basicConfig(level=logging.ERROR)
    if len(sys.argv) < 4:
        sys.exit(__doc__)
    main(
        Path(sys.argv[1]), Path(sys.argv[2]), [[o for o in s.split(";") if o] for s in sys.argv[3:]]
    )
