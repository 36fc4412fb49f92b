"""The confidence rule for views with fewer partners than the paper's product needs."""

from __future__ import annotations

import json
import logging
import shutil

import numpy as np

from rigdata import config
from rigdata.io.layout import TruthLayout
from rigdata.stages import audit, build_gt
from rigdata.stages.confidence import view_confidence


def test_view_confidence_rules():
    a = np.array([[0.9, 0.2]], np.float32)
    b = np.array([[0.8, 0.9]], np.float32)
    c = np.array([[0.1, 0.5]], np.float32)
    two, rule2 = view_confidence([a, b, c], [np.array([1.0, 0, 0])] * 3, 0.0, a.shape)
    assert np.allclose(two, [[0.72, 0.45]]) and "two largest" in rule2
    one, rule1 = view_confidence([a], [np.array([1.0, 0, 0])], 0.0, a.shape)
    assert np.allclose(one, a * a) and "one partner" in rule1  # as strict as two equal partners
    none, rule0 = view_confidence([], [], 0.0, a.shape)
    assert none.shape == a.shape and not none.any() and "no partner" in rule0


def test_a_two_view_capture_gets_confidence_and_a_warning(small_capture, tmp_path, caplog):
    cap = tmp_path / small_capture.name
    shutil.copytree(small_capture, cap)
    m = json.loads((cap / "capture.json").read_text())
    m["views"] = [
        v for v in m["views"] if v["id"] in ("p1_wide", "p3_wide")
    ]  # two phones, 2x the baseline
    (cap / "capture.json").write_text(json.dumps(m))
    with caplog.at_level(logging.WARNING, logger="rigdata.stages.confidence"):
        r = build_gt.run(
            config.build(None),
            cap,
            tmp_path / "w",
            calibration=TruthLayout.of_capture(cap).calibration,
            progress=False,
        )
    warned = {
        v
        for v in ("p1_wide", "p3_wide")
        if any(v in rec.getMessage() and "1 partner" in rec.getMessage() for rec in caplog.records)
    }
    assert warned == {"p1_wide", "p3_wide"}
    for v, st in r.confidence.stats["per_view"].items():
        assert st["partners"] == 1 and "one partner" in st["rule"] and st["coverage_0.5"] > 0.1, (
            v,
            st,
        )
    # and what it calls confident is right: within one plane of the truth
    s = audit.mvs_errors(tmp_path / "w", TruthLayout.of_capture(cap).root)["summary"]
    assert s["within_plane"] > 0.85, s  # measured 0.89 (the ten-view build's wide views: 0.93-0.96)
