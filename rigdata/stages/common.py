"""What every stage shares: hashing, the stage record, atomic stage folders, caching.

A stage writes into ``WORK/.<stage>.tmp-<pid>``; :meth:`StageWriter.commit`
writes ``stage.json`` last (schema ``stage-record``) and renames the folder
into place, so a killed run never leaves a half stage that looks finished. A
rerun reuses a stage only when its record's config hash and every input hash
match (:func:`cached_record`); otherwise it is redone.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import platform
import shutil
import time
from pathlib import Path
from typing import Any

from rigdata import __version__
from rigdata.io.jsonio import read_json, schema_errors, write_json

__all__ = ["sha256_file", "config_dict", "config_sha256", "cached_record", "StageWriter", "versions"]

log = logging.getLogger(__name__)


def sha256_file(path: str | Path, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while b := f.read(chunk):
            h.update(b)
    return h.hexdigest()


def config_dict(cfg: Any) -> dict:
    """A dataclass config (or dict) as plain JSON-able dict."""
    d = dataclasses.asdict(cfg) if dataclasses.is_dataclass(cfg) else dict(cfg)
    return json.loads(json.dumps(d, default=str))


def config_sha256(cfg: Any) -> str:
    return hashlib.sha256(json.dumps(config_dict(cfg), sort_keys=True).encode()).hexdigest()


def versions() -> dict[str, str]:
    out = {"rigdata": __version__, "python": platform.python_version()}
    for mod in ("numpy", "cv2", "pycolmap", "open3d"):
        try:
            out[mod] = str(__import__(mod).__version__)
        except Exception:  # pragma: no cover - optional
            pass
    return out


def hash_inputs(inputs: dict[str, Path]) -> dict[str, str]:
    return {k: sha256_file(p) for k, p in sorted(inputs.items())}


def cached_record(work: Path, stage: str, cfg: Any, inputs: dict[str, Path]) -> dict | None:
    """The stage's record if it is complete and matches ``cfg`` and ``inputs``, else None."""
    rec_path = Path(work) / stage / "stage.json"
    if not rec_path.is_file():
        return None
    try:
        rec = read_json(rec_path)
    except Exception:
        return None
    if schema_errors(rec, "stage-record"):
        log.warning("%s: invalid stage record, redoing %s", rec_path, stage)
        return None
    if rec["config_sha256"] != config_sha256(cfg):
        log.info("%s: configuration changed, redoing", stage)
        return None
    if set(rec["inputs"]) != set(inputs) or any(not Path(p).is_file() for p in inputs.values()):
        log.info("%s: inputs changed, redoing", stage)
        return None
    if rec["inputs"] != hash_inputs(inputs):
        log.info("%s: input files changed, redoing", stage)
        return None
    for rel, digest in rec["outputs"].items():
        p = Path(work) / rel
        if not p.is_file() or sha256_file(p) != digest:
            log.info("%s: output %s missing or changed, redoing", stage, rel)
            return None
    return rec


class StageWriter:
    """Temporary folder for a stage's outputs, committed atomically with its record.

    ``with StageWriter(work, "sfm", cfg, inputs, capture_id) as w: ... w.commit(stats=...)``;
    leaving the block without ``commit`` (an exception) removes the temporary folder
    and leaves any earlier, complete result of the stage untouched.
    """

    def __init__(self, work: str | Path, stage: str, cfg: Any, inputs: dict[str, Path], capture_id: str | None = None):
        self.work = Path(work)
        self.stage = stage
        self.cfg = cfg
        self.inputs = dict(inputs)
        self.capture_id = capture_id
        self.dir = self.work / f".{stage}.tmp-{os.getpid()}"
        self.final = self.work / stage
        self.started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        self._t0 = time.perf_counter()
        self.skipped: list[dict] = []

    def __enter__(self) -> "StageWriter":
        self.work.mkdir(parents=True, exist_ok=True)
        if self.dir.exists():
            shutil.rmtree(self.dir)
        self.dir.mkdir(parents=True)
        self._input_hashes = hash_inputs(self.inputs)  # hashed before work: what was used
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if self.dir.exists():
            shutil.rmtree(self.dir, ignore_errors=True)

    def skip(self, item: str, reason: str) -> None:
        """Record an item (e.g. a view) that the stage skipped on purpose."""
        log.warning("%s: skipping %s: %s", self.stage, item, reason)
        self.skipped.append({"item": item, "reason": reason})

    def commit(self, stats: dict | None = None) -> dict:
        outputs = {
            f"{self.stage}/{p.relative_to(self.dir).as_posix()}": sha256_file(p)
            for p in sorted(self.dir.rglob("*"))
            if p.is_file()
        }
        rec = {
            "schema_version": "1.0",
            "stage": self.stage,
            "status": "done",
            "config": config_dict(self.cfg),
            "config_sha256": config_sha256(self.cfg),
            "inputs": self._input_hashes,
            "outputs": outputs,
            "versions": versions(),
            "timings": {"started": self.started, "seconds": round(time.perf_counter() - self._t0, 3)},
            "skipped": self.skipped,
            "stats": stats or {},
        }
        if self.capture_id:
            rec["capture_id"] = self.capture_id
        write_json(self.dir / "stage.json", rec)
        old = self.work / f".{self.stage}.old-{os.getpid()}"
        if self.final.exists():
            os.replace(self.final, old)
        os.replace(self.dir, self.final)
        if old.exists():
            shutil.rmtree(old, ignore_errors=True)
        return rec
