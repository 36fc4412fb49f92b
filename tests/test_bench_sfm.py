"""``rigdata bench sfm``: issue 29's figures (flags against the truth, the calibration of sigma)."""

from __future__ import annotations

import json

from click.testing import CliRunner

from rigdata.bench.sfm import _flagging, check_figures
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


def test_check_figures_are_each_checks_largest():
    st = {
        "uncertainty": {
            "views": {
                "p0_wide": {"centre_mm": 1.0, "rotation_deg": 0.02},
                "p1_tele": {"centre_mm": 2.0, "rotation_deg": 0.05},
            }
        },
        "split": {"views": {"p0_wide": {"centre_mm": 3.0, "rotation_deg": 0.1}}},
        "initial_scale_ratios": {"p0": 1.2, "p1": 0.1},
        "residuals": {
            "views": {
                "p0_wide": {"ratio": 1.0, "median_px": 0.1, "observations": 500},
                "p1_tele": {"ratio": 2.0, "median_px": 0.3, "observations": 80},
            }
        },
        "attempt_agreement": [{"views": {"p1_tele": {"centre_mm": 4.0, "rotation_deg": 0.01}}}],
    }
    f = check_figures(st)
    assert f["max_centre_sigma_mm"] == 2.0 and f["max_rotation_sigma_deg"] == 0.05
    assert f["max_scale_spread"] == 0.9  # |0.1 - 1|
    assert f["max_split_centre_mm"] == 3.0 and f["split_centre_sigmas"] == 3.0
    assert f["max_residual_ratio"] == 2.0 and f["max_attempt_centre_mm"] == 4.0
    # only the view 1.2x or more above its kind, with its excess over the kind's median
    assert f["residual_views"] == {"p1_tele": [2.0, 0.15, 80]}
    # a solution without a check says None, not 0
    assert check_figures({})["max_split_centre_mm"] is None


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
