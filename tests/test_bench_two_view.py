"""``rigdata bench two-view`` on tiny captures: pairs built, a model fitted that the confidence
stage accepts, the square rule and the model scored on fit and test pairs."""

from __future__ import annotations

import json

from click.testing import CliRunner

from rigdata.cli import main
from rigdata.geometry import two_view_confidence as tvc
from rigdata.sim import simulate as sim
from rigdata.stages.confidence import _load_model

SMALL = ["--set", "mvs.width=160", "--set", "mvs.height=120", "--set", "mvs.num_planes=48"]


def test_bench_two_view_fits_a_model_the_stage_accepts(tiny_capture, tmp_path):
    other = sim.run(tmp_path / "caps", count=1, seed=11, preset="tiny", progress=False)[0]
    out = tmp_path / "B"
    r = CliRunner().invoke(
        main,
        ["bench", "two-view", "--out", str(out), "--fit", str(tiny_capture)]
        + ["--test", str(other), "--pairs", "1", "--samples", "2000", *SMALL],
    )
    assert r.exit_code == 0, r.output
    res = json.loads(r.output.strip().splitlines()[-1])
    for split in ("fit", "test"):
        s = res["splits"][split]
        assert s["pairs"] == 1 and s["pixels"] > 0
        for rule in ("square_rule", "model"):
            assert 0 <= s[rule]["density_c05"] <= 1 and 0 <= s[rule]["ece"] <= 1
    # fitted on the fit pair: calibrated there to within a few points (ECE)
    assert res["splits"]["fit"]["model"]["ece"] < 0.05, res["splits"]["fit"]
    model, keyed = _load_model(str(out / "model.json"))
    assert tuple(model["features"]) == tvc.FEATURES and keyed
    assert (out / "reliability.png").stat().st_size > 1000
    # a second run reuses the pairs' builds and refits to the same model
    again = CliRunner().invoke(
        main,
        ["bench", "two-view", "--out", str(out), "--fit", str(tiny_capture)]
        + ["--pairs", "1", "--samples", "2000", *SMALL],
    )
    assert again.exit_code == 0, again.output
    assert json.loads((out / "model.json").read_text())["coef"] == model["coef"]


def test_bench_two_view_refuses_a_folder_without_captures(tmp_path):
    (tmp_path / "empty").mkdir()
    r = CliRunner().invoke(
        main, ["bench", "two-view", "--out", str(tmp_path / "B"), "--fit", str(tmp_path / "empty")]
    )
    assert r.exit_code != 0 and "no simulated capture" in r.output and "Traceback" not in r.output
