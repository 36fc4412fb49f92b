"""bench gt --time: the agreement of two builds (plane within one, confidence class)."""

from __future__ import annotations

import numpy as np

from rigdata.bench.gt import agreement
from rigdata.geometry.planesweep import index_to_depth
from rigdata.io.images import write_exr
from rigdata.io.jsonio import write_json
from rigdata.io.layout import WorkLayout


def _work(root, planes: dict, confs: dict):
    lay = WorkLayout(root)
    for st in ("mvs", "confidence"):
        lay.stage(st).mkdir(parents=True)
    write_json(lay.record("mvs"), {"stats": {"views": sorted(planes)}})
    for v, idx in planes.items():
        depth = np.where(idx >= 0, index_to_depth(idx, 0.2, 100.0, 256), 0.0).astype(np.float32)
        write_exr(lay.depth(v), depth)
        write_exr(lay.conf(v), confs[v].astype(np.float32))
    return root


def test_agreement_counts_planes_within_one_and_the_confidence_class(tmp_path):
    rng = np.random.default_rng(0)
    idx = rng.uniform(0, 255, (2, 20, 30)).astype(np.float32)
    idx[0, :2] = -1  # unknown in both
    conf = rng.uniform(0, 1, (2, 20, 30)).astype(np.float32)
    a = _work(tmp_path / "a", {"v0": idx[0], "v1": idx[1]}, {"v0": conf[0], "v1": conf[1]})
    j = idx.copy()
    j[0, 5, :10] += 0.9  # within one plane: agrees
    j[0, 6, :10] += 3.0  # 10 pixels a plane off
    j[1, 0, :4] = -1  # 4 pixels unknown in one build only
    c = conf.copy()
    c[1, 10, :7] = np.where(conf[1, 10, :7] >= 0.5, 0.1, 0.9)  # 7 pixels change class
    b = _work(tmp_path / "b", {"v0": j[0], "v1": j[1]}, {"v0": c[0], "v1": c[1]})
    ag = agreement(a, b, 256, 0.2, 100.0)
    n = idx.size
    assert ag["views"] == 2
    assert np.isclose(ag["plane"], 1 - 14 / n)
    assert np.isclose(ag["conf_class"], 1 - 7 / n)
    assert np.isclose(ag["both"], 1 - 21 / n)
    assert 2.9 < ag["max_plane_diff"] < 3.1
    same = agreement(a, a, 256, 0.2, 100.0)
    assert same["both"] == 1.0 and same["max_plane_diff"] == 0.0


def test_the_second_build_runs_the_named_backend_on_the_cpu_or_the_first_devices():
    from rigdata import config
    from rigdata.bench.gt import backend_overrides

    gpu = ("mvs.backend=torch", "mvs.device=cuda", "confidence.backend=torch")
    gpu += ("confidence.device=cuda",)
    for name, want in (
        ("reference", ("reference", "cpu", "reference", "cpu")),
        ("numba", ("numba", "cpu", "numba", "cpu")),
        ("torch", ("torch", "cuda", "torch", "cuda")),
    ):
        c = config.build(None, gpu + backend_overrides(name))
        got = (c["mvs"].backend, c["mvs"].device, c["confidence"].backend, c["confidence"].device)
        assert got == want, name
    c = config.build(None, backend_overrides("torch"))  # from a CPU build: torch on the CPU
    assert (c["mvs"].device, c["confidence"].backend) == ("cpu", "torch")
