"""Benchmarks: ``rigdata bench mvs | sfm | gt | real | two-view | run | pack | train | train-value`` (also
``python -m rigdata.bench ...``). One module per benchmark, each with its function and its
click command; :data:`group` is the click group the CLI registers. The last line each prints is
a JSON object with its figures.

- :mod:`~rigdata.bench.gt`: ground-truth quality on simulated captures (``bench gt``);
- :mod:`~rigdata.bench.real`: a real pair with real ground truth (Middlebury Aloe);
- :mod:`~rigdata.bench.two_view`: fits and scores the calibrated two-view confidence on
  simulated pairs (``bench two-view``);
- :mod:`~rigdata.bench.mvs`: the exact bilateral filter against the fast grid;
- :mod:`~rigdata.bench.sfm`: SfM success, attempts, time and accuracy;
- :mod:`~rigdata.bench.run`: the scaling of ``rigdata run``;
- :mod:`~rigdata.bench.pack`: packing throughput; :mod:`~rigdata.bench.train`: a training step;
- :mod:`~rigdata.bench.train_value`: models trained on rigdata's labels against SGBM
  pseudo-labels and the exact truth (``bench train-value``).

Layer: an entry point (with ``runner``); it imports everything below and :mod:`rigdata.options`,
never :mod:`rigdata.cli`.
"""

from __future__ import annotations

import click

from rigdata.bench import gt, mvs, pack, real, run, sfm, train, train_value, two_view

__all__ = ["group"]


@click.group("bench")
def group() -> None:
    """Benchmarks: mvs | sfm | gt | real | two-view | run | pack | train | train-value; `rigdata bench SUB --help` lists
    each one's options. The last line printed is a JSON object with the figures."""


for _cmd in (
    mvs.mvs_cmd,
    sfm.sfm_cmd,
    gt.gt_cmd,
    real.real_cmd,
    run.run_cmd,
    pack.pack_cmd,
    train.train_cmd,
    train_value.train_value_cmd,
    two_view.two_view_cmd,
):
    group.add_command(_cmd)
