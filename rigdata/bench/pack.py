"""``rigdata bench pack``: packing throughput (MB/s of shard output)."""

from __future__ import annotations

import json
import logging
import tempfile
import time
from pathlib import Path

import click
import numpy as np

log = logging.getLogger(__name__)


def bench_pack(work: Path, copies: int = 24, repeat: int = 3) -> dict:
    """``rigdata pack`` throughput: ``copies`` copies of one finished work folder (each given
    its own capture id), packed ``repeat`` times; MB (10^6 bytes) of shard output per second."""
    import shutil

    from rigdata.io.jsonio import read_json, write_json
    from rigdata.io.layout import WorkLayout
    from rigdata.stages import pack

    tmp = Path(tempfile.mkdtemp(prefix="rigdata-bench-pack-"))
    try:
        works = tmp / "works"
        for i in range(copies):
            dst = works / f"copy{i:03d}"
            shutil.copytree(work, dst, ignore=shutil.ignore_patterns("sfm", "mvs", "confidence"))
            rec = read_json(WorkLayout(dst).record("rectify"))
            rec["capture_id"] = f"{rec.get('capture_id', 'capture')}-copy{i:03d}"
            write_json(WorkLayout(dst).record("rectify"), rec)
        secs, nbytes = [], 0
        for r in range(repeat):
            t0 = time.perf_counter()
            res = pack.run(
                pack.PackConfig(), [works], tmp / f"shards{r}", force=True, progress=False
            )
            secs.append(time.perf_counter() - t0)
            nbytes = res.bytes
            shutil.rmtree(tmp / f"shards{r}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    med = float(np.median(secs))
    return {
        "samples": copies,
        "shard_bytes": nbytes,
        "seconds_median": round(med, 3),
        "seconds": [round(s, 3) for s in secs],
        "throughput_MB_per_s": round(nbytes / 1e6 / med, 1),
    }


@click.command("pack")
@click.argument("work", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--copies", default=24, show_default=True)
@click.option("--repeat", default=3, show_default=True)
def pack_cmd(work, copies, repeat):
    """Pack throughput (MB/s of shard output) on copies of one finished WORK folder."""
    click.echo(json.dumps(bench_pack(work, copies, repeat)))
