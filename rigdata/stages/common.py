"""What every stage shares: hashing, the stage record, atomic stage folders, caching.

A stage writes into ``WORK/.rigdata-tmp-<stage>-<pid>``; :meth:`StageWriter.commit`
writes ``stage.json`` last (schema ``stage-record``) and renames the folder
into place, so a killed run never leaves a half stage that looks finished. A
rerun reuses a stage only when its record's algorithm version, config hash and
every input hash match (:func:`cached_record`); otherwise it is redone.

:class:`Stage` is a stage's entry in the registry (:mod:`rigdata.stages`): name, config class,
``run`` and the version of its algorithm, which each stage module declares as ``SPEC`` next
to its code. A record of another algorithm version is stale, and the stage is redone
(``rigdata run`` after an upgrade says so and recomputes). :func:`reuse` is the one cache
check of every stage; :class:`StageResult` what every ``run`` returns.
A stage folder that exists but has no rigdata record is never replaced.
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
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rigdata import __version__
from rigdata.errors import InputError
from rigdata.io.atomic import clean_leftovers, old_path, tmp_path
from rigdata.io.files import sha256_file
from rigdata.io.jsonio import read_json, schema_errors, write_json
from rigdata.io.layout import RECORD, STAGES, WorkLayout
from rigdata.io.ownership import check_removable, claim_work_dir

__all__ = [
    "config_dict",
    "config_sha256",
    "cached_record",
    "StageWriter",
    "versions",
    "Stage",
    "StageResult",
    "reuse",
    "stale_reason",
    "provenance_problems",
    "check_provenance",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Stage:
    """What the registry (:mod:`rigdata.stages`) knows of a stage: its name (its folder in a work
    folder, its pipeline table, its command), its frozen config class, its ``run`` and the
    version of its algorithm (bump it on any change of what the stage computes: a record of
    another version is stale, and the stage is redone). Each stage module declares its own
    ``SPEC`` next to its code."""

    name: str
    config: type
    run: Callable[..., StageResult]
    algorithm: str


@dataclass(frozen=True, kw_only=True)
class StageResult:
    """What every stage's ``run`` returns: the work folder, the stage's stats (as in its
    record) and whether an earlier result was reused. Each stage adds its output paths."""

    work: Path
    stats: dict = field(default_factory=dict)
    reused: bool = False


def reuse(spec: Stage, work: Path, cfg: Any, inputs: dict[str, Path], force: bool) -> dict | None:
    """The stage's record when its result can be reused (not ``force``, and the record is
    current: :func:`stale_reason`), logging so; else None. The one cache check of every stage."""
    if force:
        return None
    rec = cached_record(work, spec, cfg, inputs)
    if rec is not None:
        log.info("%s: %s is up to date, skipping", spec.name, WorkLayout(work).stage(spec.name))
    return rec


def config_dict(cfg: Any) -> dict:
    """A dataclass config (or dict) as plain JSON-able dict."""
    d = dataclasses.asdict(cfg) if dataclasses.is_dataclass(cfg) else dict(cfg)
    return json.loads(json.dumps(d, default=str))


def config_sha256(cfg: Any) -> str:
    return hashlib.sha256(json.dumps(config_dict(cfg), sort_keys=True).encode()).hexdigest()


def versions() -> dict[str, str]:
    """The versions that computed a stage's outputs. A module not imported yet is read from its
    package's metadata, not imported (importing open3d for its version took 1 s a process)."""
    import importlib.metadata
    import sys

    out = {"rigdata": __version__, "python": platform.python_version()}
    for mod, dist in (
        ("numpy", "numpy"),
        ("cv2", None),
        ("pycolmap", "pycolmap"),
        ("open3d", "open3d"),
    ):
        try:
            if mod in sys.modules or dist is None:
                out[mod] = str(__import__(mod).__version__)
            else:
                out[mod] = importlib.metadata.version(dist)
        except Exception:  # pragma: no cover - optional
            pass
    return out


def hash_inputs(inputs: dict[str, Path]) -> dict[str, str]:
    return {k: sha256_file(p) for k, p in sorted(inputs.items())}


def stale_reason(work: Path, spec: Stage, cfg: Any, inputs: dict[str, Path]) -> str | None:
    """Why the stage's record in ``work`` cannot be reused (None = it is current): missing, from
    another algorithm version, another configuration, other inputs, or changed outputs."""
    rec_path = WorkLayout(work).record(spec.name)
    if not rec_path.is_file():
        return "not done yet"
    try:
        rec = read_json(rec_path)
    except Exception:
        return "unreadable stage record"
    if schema_errors(rec, "stage-record"):
        return "invalid stage record"
    want = spec.algorithm
    if rec.get("algorithm") != want:
        return (
            f"computed by other code (algorithm version {rec.get('algorithm', 'unrecorded')}, "
            f"this rigdata has {want})"
        )
    if rec["config_sha256"] != config_sha256(cfg):
        return "configuration changed"
    if set(rec["inputs"]) != set(inputs) or any(not Path(p).is_file() for p in inputs.values()):
        return "inputs changed"
    if rec["inputs"] != hash_inputs(inputs):
        return "input files changed"
    for rel, digest in rec["outputs"].items():
        p = Path(work) / rel
        if not p.is_file() or sha256_file(p) != digest:
            return f"output {rel} missing or changed"
    return None


def cached_record(work: Path, spec: Stage, cfg: Any, inputs: dict[str, Path]) -> dict | None:
    """The stage's record if it is complete and current (see :func:`stale_reason`), else None."""
    why = stale_reason(work, spec, cfg, inputs)
    if why is None:
        return read_json(WorkLayout(work).record(spec.name))
    if why != "not done yet":
        log.info("%s: %s, redoing", spec.name, why)
    return None


def _records(work: Path, stages) -> dict[str, dict]:
    out = {}
    for st in stages:
        p = WorkLayout(work).record(st)
        if p.is_file():
            try:
                rec = read_json(p)
            except InputError:
                continue
            if isinstance(rec, dict) and isinstance(rec.get("inputs"), dict):
                out[st] = rec
    return out


def provenance_problems(
    work: Path,
    records: dict[str, dict],
    capture_id: str | None = None,
    inputs: dict[str, str] | None = None,
    stage: str | None = None,
) -> list[str]:
    """What makes the stage records ``records`` (stage -> record) of ``work`` unfit to be used
    together, or together with a stage about to run on ``inputs`` (key -> sha256) for
    ``capture_id``: records of another capture; two records that name one capture file
    (``capture/...``) with different hashes (a file edited between the stages); a record whose
    input from an earlier stage is not that stage's recorded output (a stage redone since); an
    earlier stage's output changed on disk. Empty: the provenance chain holds."""
    probs: list[str] = []
    who = f"{stage}/" if stage else "the new stage"
    ids = {st: r["capture_id"] for st, r in records.items() if r.get("capture_id")}
    if capture_id:
        for st, cid in ids.items():
            if cid != capture_id:
                probs.append(
                    f"{st}/ was built from capture {cid!r}, but {who} is for capture "
                    f"{capture_id!r}: give the matching capture (--capture), or another work folder"
                )
    elif len(set(ids.values())) > 1:
        probs.append(
            "its stages were built from different captures: "
            + ", ".join(f"{st}/ from {cid!r}" for st, cid in ids.items())
        )
    seen: dict[str, tuple[str, str]] = {}  # capture file -> (sha256, the stage that used it)
    if inputs:
        seen |= {k: (d, who) for k, d in inputs.items() if k.startswith("capture/")}
    for st, rec in records.items():
        for key, digest in rec["inputs"].items():
            if key.startswith("capture/"):
                if key in seen and seen[key][0] != digest:
                    probs.append(
                        f"{st}/ was made from another {key.removeprefix('capture/')} than "
                        f"{seen[key][1]} (the file changed in between): rerun {st} and the stages "
                        "after it (or `rigdata run`)"
                    )
                seen.setdefault(key, (digest, f"{st}/"))
                continue
            src = key.split("/", 1)[0]
            if src in records and records[src].get("outputs", {}).get(key) != digest:
                probs.append(
                    f"{st}/ was made from another {key} than {src}/ holds now ({src} was redone "
                    f"since): rerun {st} and the stages after it (or `rigdata run`)"
                )
    for key, digest in (inputs or {}).items():
        src = key.split("/", 1)[0]
        if src in records and records[src].get("outputs", {}).get(key) != digest:
            probs.append(
                f"{key} is not the file {src}/ wrote (changed since, sha256 differs): rerun {src}"
            )
    return list(dict.fromkeys(probs))


def check_provenance(
    work: Path, stage: str, capture_id: str | None, inputs: dict[str, str]
) -> str | None:
    """Raise :class:`InputError` when the stages before ``stage`` in ``work`` do not fit the
    inputs it is about to use (:func:`provenance_problems`). Returns the capture id the
    earlier stages name (for a stage that has none of its own)."""
    before = STAGES[: STAGES.index(stage)] if stage in STAGES else ()
    recs = _records(work, before)
    probs = provenance_problems(work, recs, capture_id, inputs, stage)
    if probs:
        raise InputError(
            f"{stage}: {probs[0]}" + (f" (and {len(probs) - 1} more)" if len(probs) > 1 else ""),
            work,
        )
    ids = [r["capture_id"] for r in recs.values() if r.get("capture_id")]
    return capture_id or (ids[-1] if ids else None)


def is_stage_folder(path: Path, stage: str) -> bool:
    """True when ``path`` is a stage folder rigdata wrote (its record names the stage)."""
    try:
        return read_json(path / RECORD).get("stage") == stage
    except Exception:
        return False


class StageWriter:
    """Temporary folder for a stage's outputs, committed atomically with its record.

    ``with StageWriter(SPEC, work, cfg, inputs, capture_id) as w: ... w.commit(stats=...)``;
    leaving the block without ``commit`` (an exception) removes the temporary folder
    and leaves any earlier, complete result of the stage untouched.
    """

    def __init__(
        self,
        spec: Stage,
        work: str | Path,
        cfg: Any,
        inputs: dict[str, Path],
        capture_id: str | None = None,
    ):
        self.work = Path(work)
        self.spec = spec
        self.stage = stage = spec.name
        self.cfg = cfg
        self.inputs = dict(inputs)
        self.capture_id = capture_id
        self.final = WorkLayout(self.work).stage(stage)
        self.dir = tmp_path(self.final)
        self.started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        self._t0 = time.perf_counter()
        self.skipped: list[dict] = []

    def __enter__(self) -> StageWriter:
        claim_work_dir(self.work)  # rigdata writes only into a work folder it claimed
        if self.final.exists() and not is_stage_folder(self.final, self.stage):
            raise InputError(
                f"{self.final.name}/ exists but was not written by rigdata's {self.stage} stage (no "
                "stage.json): rigdata never replaces what it did not write; move it or give another work folder",
                self.final,
            )
        if self.final.exists():  # a user's file put into rigdata's stage folder is never deleted
            check_removable(self.final, f"{self.final.name}/")
        self.work.mkdir(parents=True, exist_ok=True)
        clean_leftovers(self.final)  # what a killed earlier run of this stage left
        if self.dir.exists():
            shutil.rmtree(self.dir)
        self.dir.mkdir(parents=True)
        self._input_hashes = hash_inputs(self.inputs)  # hashed before work: what was used
        # the earlier stages' records must fit these inputs: same capture, same capture files,
        # their outputs unchanged (never mix captures or stale inputs)
        self.capture_id = check_provenance(
            self.work, self.stage, self.capture_id, self._input_hashes
        )
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if self.dir.exists():
            shutil.rmtree(self.dir, ignore_errors=True)

    def out(self, path: Path) -> Path:
        """Where the final path ``path`` (inside ``WORK/<stage>/``, from :class:`WorkLayout`) is
        written while the stage runs: the same name inside the temporary folder."""
        return self.dir / Path(path).relative_to(self.final)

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
            "algorithm": self.spec.algorithm,
            "inputs": self._input_hashes,
            "outputs": outputs,
            "versions": versions(),
            "timings": {
                "started": self.started,
                "seconds": round(time.perf_counter() - self._t0, 3),
            },
            "skipped": self.skipped,
            "stats": stats or {},
        }
        if self.capture_id:
            rec["capture_id"] = self.capture_id
        write_json(self.dir / RECORD, rec)
        old = old_path(self.final)
        if self.final.exists():
            check_removable(self.final, f"{self.final.name}/")  # again: files added meanwhile
            os.replace(self.final, old)
        os.replace(self.dir, self.final)
        if old.exists():
            shutil.rmtree(old, ignore_errors=True)
        return rec
