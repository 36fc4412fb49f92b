"""The command-line options that the CLI (:mod:`rigdata.cli`) and the benchmarks
(:mod:`rigdata.bench`) share, defined once.

Layer: an entry-point helper (with ``bench`` and ``runner``); imports only click.
"""

from __future__ import annotations

from pathlib import Path

import click

__all__ = [
    "pipeline_opt",
    "set_opt",
    "work_arg",
    "force_opt",
    "preset_opt",
    "out_dir_opt",
    "parse_crop",
]

pipeline_opt = click.option(
    "--pipeline",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Pipeline TOML (e.g. pipelines/du2net.toml); defaults in code otherwise.",
)

set_opt = click.option(
    "--set",
    "overrides",
    multiple=True,
    metavar="STAGE.KEY=VALUE",
    help="Override a pipeline value, e.g. --set sfm.attempts=2 (repeatable).",
)

work_arg = click.argument("work", type=click.Path(file_okay=False, path_type=Path))

force_opt = click.option(
    "--force", is_flag=True, help="Redo the stage even if its record matches config and inputs."
)


def preset_opt(default: str = "small", help: str | None = None):
    """``--preset``: the simulator preset (paper: 1344x1008 views; small: 448x336; tiny: 160x120)."""
    return click.option(
        "--preset",
        "-p",
        default=default,
        show_default=True,
        type=click.Choice(["paper", "small", "tiny"]),
        help=help or "paper: 1344x1008 views, 1250x1000 DP (W x H); small: 448x336; tiny: 160x120.",
    )


def out_dir_opt(help: str):
    """``-o/--out``: the output folder a command fills (new, empty, or one it filled before)."""
    return click.option(
        "-o",
        "--out",
        "out",
        required=True,
        type=click.Path(file_okay=False, path_type=Path),
        help=help,
    )


def parse_crop(text: str) -> tuple[int, int]:
    """``--crop HxW`` -> (H, W), each a positive multiple of 8; else a usage error."""
    import re

    m = re.fullmatch(r"\s*(\d{1,5})\s*[xX]\s*(\d{1,5})\s*", text)
    if not m or any(int(v) <= 0 or int(v) % 8 for v in m.groups()):
        raise click.BadParameter(
            f"{text!r}: give HEIGHTxWIDTH in pixels, each a positive multiple of 8 (e.g. 128x192)",
            param_hint="--crop",
        )
    return int(m[1]), int(m[2])
