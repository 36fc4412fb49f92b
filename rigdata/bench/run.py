"""``rigdata bench run``: the scaling of ``rigdata run`` (2 workers against 1) in one process."""

from __future__ import annotations

import json
import logging
import tempfile
import time
from pathlib import Path

import click
import numpy as np

from rigdata.io.layout import TruthLayout
from rigdata.options import preset_opt

log = logging.getLogger(__name__)


SCALING_PIPELINE = Path(__file__).resolve().parents[2] / "pipelines" / "fast-calibrated.toml"


def bench_run(count: int = 4, preset: str = "small", repeat: int = 1) -> dict:
    """``rigdata run`` over ``count`` captures with 1 and with 2 workers, in one process.

    Each configuration starts from an empty OUT, after an untimed warm-up run (numba's
    compilation). Measured twice: with one native thread
    per worker in both (the runner's own scaling), and with the default native threads
    (cores / workers, what a user gets: one worker then already uses both cores).
    """
    import shutil

    from rigdata import runner
    from rigdata.sim import simulate as sim

    tmp = Path(tempfile.mkdtemp(prefix="rigdata-bench-run-"))
    try:
        caps = sim.run(tmp / "caps", count=count, seed=100, preset=preset, progress=False)
        for c in caps:
            shutil.copy(TruthLayout.of_capture(c).calibration, c / "calibration.json")
        # an untimed warm-up on one capture: on a checkout's first run numba compiles its kernels
        # into its on-disk cache (20-30 s), which would otherwise be charged to the configuration
        # that runs first (measured: 2.40x "scaling" cold against 1.57x warm)
        shutil.copytree(caps[0], tmp / "warm" / caps[0].name)
        warm = runner.run(
            SCALING_PIPELINE, [tmp / "warm"], tmp / "out-warm", workers=1, progress=False
        )
        if warm.failed:
            raise RuntimeError(
                f"bench run: {warm.failed[0].capture_id} failed: {warm.failed[0].reason}"
            )
        times: dict[str, list[float]] = {}
        for rep in range(repeat):
            for label, workers, nt in (
                ("w1_t1", 1, 1),
                ("w2_t1", 2, 1),
                ("w1_default", 1, 0),
                ("w2_default", 2, 0),
            ):
                out = tmp / f"out-{label}-{rep}"
                t0 = time.perf_counter()
                r = runner.run(
                    SCALING_PIPELINE,
                    [tmp / "caps"],
                    out,
                    workers=workers,
                    native_threads=nt,
                    progress=False,
                )
                times.setdefault(label, []).append(time.perf_counter() - t0)
                if r.failed:
                    raise RuntimeError(
                        f"bench run: {r.failed[0].capture_id} failed: {r.failed[0].reason}"
                    )
                shutil.rmtree(out, ignore_errors=True)
        med = {k: float(np.median(v)) for k, v in times.items()}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {
        "captures": count,
        "preset": preset,
        "repeat": repeat,
        "seconds": {k: round(v, 2) for k, v in med.items()},
        "scaling_one_thread_per_worker": round(med["w1_t1"] / med["w2_t1"], 3),
        "scaling_default_threads": round(med["w1_default"] / med["w2_default"], 3),
    }


@click.command("run")
@click.option("--count", default=4, show_default=True, help="Captures to simulate.")
@preset_opt("small")
@click.option(
    "--repeat",
    default=1,
    show_default=True,
    help="Repeat each configuration; medians reported.",
)
def run_cmd(count, preset, repeat):
    """Scaling of `rigdata run`: --workers 2 against --workers 1, in one process."""
    res = bench_run(count, preset, repeat)
    click.echo(json.dumps(res))
