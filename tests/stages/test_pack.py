"""pack: what a sample's meta.json says of the capture's unknown masks."""

from __future__ import annotations

import json
import shutil
import tarfile

import numpy as np

from rigdata import config
from rigdata.io.images import write_png
from rigdata.io.jsonio import read_json
from rigdata.stages import build_gt, occlusion, pack, rectify
from tests.pipelines import TINY_CALIBRATED


def _meta(shards) -> dict:
    """The one sample's meta.json in the shard folder ``shards``."""
    (tar,) = sorted(shards.rglob("*.tar"))
    with tarfile.open(tar) as t:
        (m,) = [x for x in t.getmembers() if x.name.endswith("meta.json")]
        return json.loads(t.extractfile(m).read())


def test_a_masked_view_is_named_in_the_samples_meta(tiny_capture, tmp_path):
    """The centre right view's unknown mask (its upper half): its share in ``meta.json``'s
    ``unknown_mask_fraction``, and no other view named; a sample without masks has no such key
    (its bytes as before)."""
    cap = tmp_path / tiny_capture.name
    shutil.copytree(tiny_capture, cap)
    shutil.copy(cap / "truth/calibration.json", cap / "calibration.json")
    (tmp_path / "pipe.toml").write_text(TINY_CALIBRATED.format(test_fraction=0.0))
    cfgs = config.build(tmp_path / "pipe.toml")
    doc = read_json(cap / "capture.json")
    v = next(x for x in doc["views"] if x["id"] == "p2_wide")
    m = np.zeros((v["height"], v["width"]), np.uint8)
    m[: v["height"] // 2] = 255
    (cap / "masks").mkdir()
    write_png(cap / "masks/p2_wide.png", m)
    for masked in (False, True):
        if masked:
            v["unknown_mask"] = "masks/p2_wide.png"
            (cap / "capture.json").write_text(json.dumps(doc))
        w = tmp_path / f"w{int(masked)}"
        build_gt.run(cfgs, cap, w, progress=False)
        rectify.run(cfgs["rectify"], w, capture=cap)
        occlusion.run(cfgs["occlusion"], w)
        pack.run(cfgs["pack"], [w], tmp_path / f"s{int(masked)}")
        meta = _meta(tmp_path / f"s{int(masked)}")
        if not masked:
            assert "unknown_mask_fraction" not in meta
    assert meta["right"]["view"] == "p2_wide"
    assert abs(meta["unknown_mask_fraction"]["p2_wide"] - 0.5) < 0.02, meta
    assert set(meta["unknown_mask_fraction"]) == {"p2_wide"}
