"""``rigdata bench sfm``: issue 29's figures (flags against the truth, the calibration of sigma)."""

from __future__ import annotations

import json

from click.testing import CliRunner

from rigdata.bench.sfm import _flagging
from rigdata.cli import main
from rigdata.io.images import read_png


def _cam(err_mm, sig_mm, err_deg=0.01, sig_deg=0.02):
    return {
        "view": "p0_wide",
        "centre_mm": err_mm,
        "sigma_centre_mm": sig_mm,
        "rotation_deg": err_deg,
        "sigma_rotation_deg": sig_deg,
    }


def test_flagging_counts_and_the_two_sigma_share():
    rows = [
        {"off_target": True, "uncertain": True, "cameras": [_cam(30, 1)]},  # caught
        {"off_target": True, "uncertain": False, "cameras": [_cam(6, 1)]},  # missed
        {"off_target": False, "uncertain": True, "cameras": [_cam(1, 1)]},  # a false alarm
        {"off_target": False, "uncertain": False, "cameras": [_cam(1, 1), _cam(3, 1, 0.05)]},
    ]
    f = _flagging(rows)
    assert (f["off_target"], f["off_target_flagged"], f["in_target"], f["in_target_flagged"]) == (
        2,
        1,
        2,
        1,
    )
    # the passed solutions' cameras only: 6 > 2, 1 <= 2, 3 > 2 (centre); rotation 0.05 > 0.04
    assert f["passed_cameras"] == 3
    assert abs(f["within_2sigma_centre"] - 1 / 3) < 1e-9
    assert abs(f["within_2sigma_rotation"] - 2 / 3) < 1e-9
    assert abs(f["within_2sigma"] - 1 / 3) < 1e-9


def test_bench_sfm_reports_flags_and_draws_the_calibration(small_capture, tmp_path):
    plot = tmp_path / "sigma.png"
    args = ["bench", "sfm", str(small_capture), "--plot", str(plot), "--set", "sfm.attempts=1"]
    r = CliRunner().invoke(main, [*args, "--set", "sfm.max_centre_sigma_mm=0.001"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.output.strip().splitlines()[-1])
    row = res["rows"][0]
    assert row["ok"] and row["uncertain"] and "sfm.max_centre_sigma_mm" in row["flags"][0]
    assert len(row["cameras"]) == 8  # the reference phone's two views are the gauge
    assert res["off_target_flagged"] + res["in_target_flagged"] == 1
    assert res["passed_cameras"] == 0 and res["within_2sigma"] is None
    assert read_png(plot).shape == (440, 900, 3)
    # never overwrites a file
    again = CliRunner().invoke(main, args)
    assert again.exit_code == 2 and "exists" in again.output
