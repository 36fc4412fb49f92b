"""Tiny shards for the trainer tests, built once with `rigdata run`."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from tests.pipelines import TINY_CALIBRATED

PIPE = TINY_CALIBRATED.format(test_fraction=0.34)


@pytest.fixture(scope="session")
def tiny_shards(tmp_path_factory) -> Path:
    """3 tiny captures; seed 32 splits them 2 train / 1 test at test_fraction 0.34."""
    from rigdata import runner
    from rigdata.sim import simulate as sim

    root = tmp_path_factory.mktemp("trainshards")
    for c in sim.run(root / "caps", count=3, seed=32, preset="tiny", progress=False):
        shutil.copy(c / "truth/calibration.json", c / "calibration.json")
    (root / "pipe.toml").write_text(PIPE)
    r = runner.run(root / "pipe.toml", [root / "caps"], root / "out", workers=2, progress=False)
    assert not r.failed, r.failed
    return root / "out" / "shards"
