"""``rigdata pack``: WebDataset tar shards of finished work folders, ``rigdata verify``.

One sample per capture, key = the capture id with dots replaced by ``_`` (WebDataset
splits member names at the first dot). Members (``<key>.<ext>``):

==================  ==========================================================
``left.png``        rectified left (tele) RGB, 8 bit
``right.png``       rectified right (wide) RGB, 8 bit
``dp_a.png``        dual-pixel half image a of the right view, 16 bit, *not* warped
``dp_b.png``        dual-pixel half image b
``disp_left.npy``   float32 (H, W), positive px (``x_right = x_left - disp_left``)
``disp_right.npy``  float32 (H, W) (``x_left = x_right + disp_right``)
``conf_left.npy``   float32 (H, W), C_gt 0..1; ``conf_right.npy`` likewise
``occ_left.npy``    float32 (H, W), C_occ 0..1; ``occ_right.npy`` likewise
``warp_left.npy``   float32 (H, W, 2): W_l, (x, y) in the tele image
``warp_right.npy``  float32 (H, W, 2): W_r, (x, y) in the wide image
``warp_right_dp.npy`` float32 (H, W, 2): W_r in the dual-pixel images' grid
``meta.json``       intrinsics, baseline, crop, split, SfM's flags and the rectification's
                    expected vertical error, the sources' sha256; where the capture gave
                    unknown masks, ``unknown_mask_fraction`` {view: share masked}
==================  ==========================================================

Written with ``webdataset.TarWriter``. Reproducible: members carry a fixed mtime and owner; samples are
ordered by the sha256 of their key; the split is by the hash of the capture id
(``u = int(sha256(id)[:8], 16) / 2**32``: ``u < test_fraction`` -> test, else
``u < test_fraction + val_fraction`` -> val, else train); the same inputs give
byte-identical shards. Shards are written into a temporary folder and renamed into
place, ``index.json`` (schema ``shard-index``) last.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import shutil
import tarfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from rigdata import __version__
from rigdata.checks import check_range
from rigdata.errors import InputError
from rigdata.io.atomic import claim_output_dir, clean_leftovers, tmp_path, write_marker
from rigdata.io.files import IMAGE_LIMIT, TEXT_LIMIT, read_limited, sha256_file
from rigdata.io.images import read_exr
from rigdata.io.jsonio import read_json, schema_errors, write_json
from rigdata.io.layout import RECTIFIED_FILES as RECTIFIED
from rigdata.io.layout import STAGES, ShardsLayout, WorkLayout
from rigdata.io.ownership import check_name, check_removable, replace_owned_dir
from rigdata.io.shards import (
    FEATURES,
    MEMBER_LIMIT,
    NPY_MEMBERS,
    OPTIONAL_FEATURES,
    PNG_MEMBERS,
    index_features,
    member_problems,
    sample_problems,
)
from rigdata.stages import algorithms
from rigdata.stages.common import config_dict, provenance_problems

__all__ = [
    "PackConfig",
    "PackResult",
    "run",
    "verify",
    "find_works",
    "sample_key",
    "split_of",
    "MTIME",
]

log = logging.getLogger(__name__)
MTIME = 1577836800  # 2020-01-01T00:00:00Z, fixed for reproducible tars


@dataclass(frozen=True, kw_only=True)
class PackConfig:
    """``[pack]``: ``shard_size_mb`` (MB = 10^6 bytes) caps a shard; ``test_fraction`` of the captures
    go to the test split (paper: 1077 of 4385, about 0.25); ``val_fraction`` to a validation
    split (``val``, for early stopping; 0 = none, the index then has no ``val`` list)."""

    shard_size_mb: float = 512.0
    test_fraction: float = 0.25
    val_fraction: float = 0.0
    # add truth_disp_right.npy to every sample: the simulator's exact disparity of the right view
    # through the sample's own rectification (0 = unknown), for training on or evaluating against
    # exact truth; needs each capture's truth/ (simulated captures only)
    truth_labels: bool = False

    def __post_init__(self) -> None:
        check_range(
            "pack",
            self,
            positive=("shard_size_mb",),
            at_least={"test_fraction": 0, "val_fraction": 0},
            at_most={"test_fraction": 1, "val_fraction": 1, "shard_size_mb": 100_000},
        )
        if self.test_fraction + self.val_fraction > 1:
            from rigdata.checks import config_error

            raise config_error(
                "pack",
                "val_fraction",
                self.val_fraction,
                f"test_fraction + val_fraction must be at most 1 (test_fraction is "
                f"{self.test_fraction})",
            )


@dataclass(frozen=True)
class PackResult:
    out: Path
    index: Path
    shards: list[Path]
    samples: int
    bytes: int
    seconds: float = 0.0
    reused: bool = False
    skipped: list[dict] = field(default_factory=list)


def sample_key(capture_id: str) -> str:
    return capture_id.replace(".", "_")


#: the splits a shard folder may hold, in the order their shards are listed
SPLITS = ("train", "val", "test")


def split_of(capture_id: str, test_fraction: float, val_fraction: float = 0.0) -> str:
    """``test``, ``val`` or ``train`` by the hash of the capture id (see the module docstring):
    a capture keeps its split whatever else is packed, and growing ``val_fraction`` never moves
    a test capture."""
    u = int(hashlib.sha256(capture_id.encode()).hexdigest()[:8], 16) / 2**32
    if u < test_fraction:
        return "test"
    return "val" if u < test_fraction + val_fraction else "train"


def _is_work(p: Path) -> bool:
    lay = WorkLayout(p)
    return lay.stage("sfm").is_dir() or lay.stage("rectify").is_dir()


def find_works(paths: list[Path]) -> list[Path]:
    """Work folders among ``paths``: each path is one (has ``sfm/``), or a folder of them."""
    out: list[Path] = []
    given: dict[Path, Path] = {}  # resolved -> as given
    for p in paths:
        p = Path(p)
        if not p.is_dir():
            raise InputError("not a directory", p)
        if _is_work(p):
            found = [p]
        else:
            found = sorted(d for d in p.iterdir() if d.is_dir() and _is_work(d))
            if not found:
                raise InputError("neither a work folder nor a folder of work folders", p)
        for w in found:
            r = w.resolve()
            if r in given:  # one folder twice (or through a link): refused, never dropped quietly
                raise InputError(
                    f"this work folder is given twice (also as {given[r]}): give each work folder once",
                    w,
                )
            given[r] = w
            out.append(w)
    return out


def unpackable_reason(work: Path) -> str | None:
    """Why ``work`` cannot be packed, or None: a stage missing, from other code, or computed from
    inputs that have changed since (e.g. ``mvs/`` rebuilt with other settings after ``rectify/``
    was made: packing it would ship the old data under the new settings)."""
    lay = WorkLayout(work)
    for st in ("rectify", "occlusion"):
        if not lay.record(st).is_file():
            return f"no finished {st} stage"
    for rel in list(PNG_MEMBERS.values()) + list(NPY_MEMBERS.values()):
        if not (work / rel).is_file():
            return f"missing {rel}"
    for st in STAGES:
        p = lay.record(st)
        if not p.is_file():
            continue
        try:
            rec = read_json(p)
        except InputError as e:
            return str(e)
        if rec.get("algorithm") != algorithms().get(st, rec.get("algorithm")):
            version = rec.get("algorithm", "unrecorded")
            return f"{st}/ was computed by other code (algorithm version {version}): rerun it"
        for key, digest in rec["inputs"].items():
            if key.split("/", 1)[0] not in STAGES:
                continue  # capture files: not part of the work folder
            f = work / key
            if not f.is_file() or sha256_file(f) != digest:
                return (
                    f"{st}/ is stale: it was made from another {key} than the one there now; rerun "
                    f"{st} and the stages after it (or `rigdata run`)"
                )
    recs = {st: read_json(lay.record(st)) for st in STAGES if lay.record(st).is_file()}
    probs = provenance_problems(work, recs)
    if probs:
        return probs[0]
    for st, rec in recs.items():
        cid = rec.get("capture_id")
        if cid is not None and not isinstance(cid, str):
            return f"{st}/stage.json: capture_id is not a string"
    maps = {rel: read_exr(work / rel) for rel in NPY_MEMBERS.values()}
    for rel, a in maps.items():
        if not np.all(np.isfinite(a)):  # every float member is packed: none may be inf or NaN
            return f"{rel} has non-finite values (inf or NaN): rerun its stage; nothing non-finite is packed"
    maps = {n: maps[_REL_RECT[n]] for n in ("disp_right", "conf_right", "disp_left", "conf_left")}
    if not np.any(maps["conf_right"] >= 0.5):
        return "no pixel of the right view has confidence >= 0.5: the sample has no usable ground truth"
    return None


_REL_RECT = {n: WorkLayout(Path()).rel(WorkLayout(Path()).rectified(n)) for n in RECTIFIED}


def _npy_bytes(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(arr, dtype=np.float32), allow_pickle=False)
    return buf.getvalue()


def _sources(work: Path) -> dict[str, str]:
    """sha256 of every source file of a sample, from the stage records (verified on read)."""
    out = {}
    for st in ("rectify", "occlusion"):
        out.update(read_json(WorkLayout(work).record(st))["outputs"])
    return {
        rel: out[rel]
        for rel in sorted(set(PNG_MEMBERS.values()) | set(NPY_MEMBERS.values()))
        if rel in out
    }


def _unknown_fractions(work: Path, views: tuple[str, ...]) -> dict:
    """``{view: share of its MVS grid its unknown mask covers}`` for those of ``views`` whose
    capture gave an unknown mask (``mvs/stage.json``'s ``unknown_mask_fraction``)."""
    per = read_json(WorkLayout(work).record("mvs")).get("stats", {}).get("per_view", {})
    return {
        v: per[v]["unknown_mask_fraction"]
        for v in views
        if isinstance(per.get(v), dict) and "unknown_mask_fraction" in per[v]
    }


def _sfm_flags(work: Path) -> dict:
    """SfM's verdict on the sample's calibration: ``uncertain`` (kept by ``sfm.accept_uncertain``
    although a figure was out of bounds), the ``flags`` naming those figures, the
    ``timing_flags`` (unsynchronised phones, a rig that moved during the readout), and the largest
    standard deviations of a camera's centre (mm) and rotation (deg)."""
    st = read_json(WorkLayout(work).record("sfm")).get("stats", {})
    unc = (st.get("uncertainty") or {}).get("max") or {}
    return {
        "uncertain": bool(st.get("uncertain", False)),
        "flags": list(st.get("flags", [])),
        "timing_flags": list(st.get("timing_flags", [])),
        "max_centre_sigma_mm": unc.get("centre_mm"),
        "max_rotation_sigma_deg": unc.get("rotation_deg"),
    }


def _truth_right(work: Path, doc: dict, cid: str) -> tuple[np.ndarray, dict]:
    """The exact disparity of the sample's rectified right view (:func:`rigdata.geometry.truth.
    rectified_truth_disparity`) from its capture's ``truth/`` (found through the sfm record),
    and the sha256 of the truth files it read. :class:`InputError` without a truth, or with
    one of another capture."""
    from rigdata.geometry.camera import Pose, camera_from_json
    from rigdata.geometry.truth import rectified_truth_disparity
    from rigdata.io.images import read_exr
    from rigdata.io.layout import TruthLayout

    lay = WorkLayout(work)
    cap = read_json(lay.record("sfm")).get("stats", {}).get("capture_dir")
    tl = TruthLayout.of_capture(Path(cap)) if cap else None
    if tl is None or not tl.calibration.is_file():
        raise InputError(
            "pack.truth_labels needs the simulator's truth of the capture (truth/calibration.json): "
            f"none at {tl.calibration if tl else 'the capture sfm/stage.json names'}",
            work,
        )
    calib = read_json(tl.calibration)
    if calib.get("capture_id") not in (None, cid):
        raise InputError(
            f"the truth is of capture {calib.get('capture_id')!r}, not {cid!r}", tl.calibration
        )
    views = calib["views"]
    right, left = doc["right"], doc["left"]

    def cam(v):
        return camera_from_json(views[v]["intrinsics"]), Pose.from_json(views[v]["cam_from_world"])

    files = [tl.calibration, tl.depth(right["view"]), tl.depth(left["view"])]
    d, _, _ = rectified_truth_disparity(
        read_exr(lay.rectified("warp_right")),
        read_exr(files[1]),
        *cam(right["view"]),
        *cam(left["view"]),
        read_exr(files[2]),
        np.asarray(left["rect_to_source_homography"]),
        "right",
        est_cam_o=camera_from_json(left["source_intrinsics"])
        if "source_intrinsics" in left
        else None,
    )
    return d, {f"truth/{f.relative_to(tl.root).as_posix()}": sha256_file(f) for f in files}


def _sample(work: Path, split: str, truth: bool = False) -> tuple[str, dict[str, bytes], dict]:
    lay = WorkLayout(work)
    rec = read_json(lay.record("rectify"))
    cid = rec.get("capture_id") or work.name
    key = check_name(sample_key(cid), "the sample key of capture", work)
    doc = read_json(lay.rectified("doc"))
    members: dict[str, bytes] = {}
    sources = _sources(work)
    for name, rel in PNG_MEMBERS.items():
        data = read_limited(work / rel, IMAGE_LIMIT, "the image")
        if rel in sources and hashlib.sha256(data).hexdigest() != sources[rel]:
            raise InputError(
                "file changed since its stage wrote it (sha256 mismatch): rerun the stage",
                work / rel,
            )
        members[name] = data
    for name, rel in NPY_MEMBERS.items():
        if rel in sources and sha256_file(work / rel) != sources[rel]:
            raise InputError(
                "file changed since its stage wrote it (sha256 mismatch): rerun the stage",
                work / rel,
            )
        members[name] = _npy_bytes(read_exr(work / rel))
    meta = {
        "capture_id": cid,
        "key": key,
        "split": split,
        "width": doc["width"],
        "height": doc["height"],
        "K": doc["K"],
        "focal_px": doc["focal_px"],
        "baseline_m": doc["baseline_m"],
        "crop": doc["crop"],
        "left": {k: doc["left"][k] for k in ("view", "source_intrinsics", "rect_from_source")},
        "right": {k: doc["right"][k] for k in ("view", "source_intrinsics", "rect_from_source")},
        "dual_pixel": doc.get("dual_pixel"),
        "conventions": doc["conventions"],
        "disparity_px": doc.get("disparity_px"),
        # the rectification's expected vertical misalignment, from SfM's covariance
        "expected_vertical_error": doc.get("expected_vertical_error"),
        "sfm": _sfm_flags(work),
        "sources_sha256": sources,
    }
    masked = _unknown_fractions(work, (doc["left"]["view"], doc["right"]["view"]))
    if masked:  # only where the capture gave unknown masks: other samples' bytes unchanged
        meta["unknown_mask_fraction"] = masked
    if truth:
        d, hashes = _truth_right(work, doc, cid)
        members["truth_disp_right.npy"] = _npy_bytes(d)
        meta["truth_sha256"] = hashes
    members["meta.json"] = json.dumps(meta, sort_keys=True, indent=1).encode()
    return key, members, meta


def _pipeline(works: list[Path]) -> dict:
    """The pipeline that built every work folder of ``works``: ``{stage: config}`` from their
    stage records, a valid pipeline file (``schemas/pipeline.schema.json``) that reproduces the
    build. Work folders built with different settings make no one dataset: refused, naming
    the first difference."""
    first: dict[str, tuple[dict, Path]] = {}
    for w in works:
        lay = WorkLayout(w)
        for st in STAGES:
            cfg = read_json(lay.record(st))["config"]
            if st not in first:
                first[st] = (cfg, w)
            elif cfg != first[st][0]:
                other, w0 = first[st]
                diff = sorted(k for k in set(cfg) | set(other) if cfg.get(k) != other.get(k))
                raise InputError(
                    f"work folders built with different [{st}] settings cannot make one dataset: "
                    f"{', '.join(f'{st}.{k}' for k in diff[:5])} differ between {w0} and {w}; rebuild "
                    "them with one pipeline (`rigdata run --pipeline P.toml`) or pack them apart",
                    w,
                )
    return {st: first[st][0] for st in STAGES if st in first}


def pipeline_toml(pipeline: dict) -> str:
    """The ``pipeline`` block of an index as pipeline TOML (``SHARDS/pipeline.toml``)."""
    import tomli_w

    return tomli_w.dumps(
        {
            "pipeline": {
                "name": "from a shard index",
                "description": "the settings every packed sample was built with",
            },
            **pipeline,
        }
    )


def _digest(cfg: PackConfig, works: list[Path]) -> str:
    h = hashlib.sha256(json.dumps(config_dict(cfg), sort_keys=True).encode())
    h.update(__version__.encode())
    for w in sorted(works, key=lambda p: str(p)):
        h.update(json.dumps(_sources(w), sort_keys=True).encode())
    return h.hexdigest()


class _Shards:
    """Rolls tar shards of at most ``limit`` bytes per split, named ``<split>-NNNNNN.tar``."""

    def __init__(self, dir: Path, split: str, limit: int):
        self.dir, self.split, self.limit = dir, split, limit
        self.done: list[dict] = []
        self._tar = None
        self._n = 0

    def _open(self):
        # imported here: webdataset imports torch (1.2 s), which build-gt and the runner's
        # other stages do not need
        import webdataset as wds

        name = f"{self.split}-{len(self.done):06d}.tar"
        self._path = self.dir / name
        self._f = open(self._path, "wb")
        # webdataset's writer; encoder=False: members are bytes already (PNG files as written by
        # their stage, .npy encoded here), so nothing is re-encoded and the bytes are reproducible
        self._tar = wds.TarWriter(
            self._f, user="rigdata", group="rigdata", mode=0o444, encoder=False, mtime=MTIME
        )
        self._keys: list[str] = []

    def write(self, key: str, members: dict[str, bytes]) -> None:
        size = sum(512 + (len(v) + 511) // 512 * 512 for v in members.values())
        if self._tar is not None and self._keys and self._f.tell() + size + 1024 > self.limit:
            self.close()
        if self._tar is None:
            self._open()
        self._tar.write({"__key__": key, **members})
        self._keys.append(key)

    def abort(self) -> None:
        """Drop the shard being written after an error (a full disk): its file is closed
        without the tar stream's final flush, which would fail again (and print a traceback
        from the stream's finaliser); the temporary folder is removed by the caller."""
        if self._tar is None:
            return
        stream = getattr(getattr(self._tar, "tarstream", None), "fileobj", None)
        if stream is not None:
            stream.closed = True  # tarfile._Stream: nothing more is written at finalisation
        tarstream = getattr(self._tar, "tarstream", None)
        if tarstream is not None:
            tarstream.closed = True
        try:
            self._f.close()
        except OSError:
            pass
        self._tar = None

    def close(self) -> None:
        if self._tar is None:
            return
        self._tar.close()
        self._f.close()
        self.done.append(
            {
                "name": self._path.name,
                "split": self.split,
                "sha256": sha256_file(self._path),
                "samples": len(self._keys),
                "bytes": self._path.stat().st_size,
                "keys": list(self._keys),
            }
        )
        self._tar = None


def _write_shards(
    tmp: Path, keys, ids, split, limit: int, progress: bool, truth: bool = False
) -> list[dict]:
    """Every sample into the rolling tar shards of its split in ``tmp``; their index entries.
    On any error the shard being written is dropped (:meth:`_Shards.abort`)."""
    writers = {s: _Shards(tmp, s, limit) for s in SPLITS}
    try:
        for k in tqdm(keys, desc="pack", unit="capture", disable=not progress):
            key, members, _ = _sample(ids[k][1], split[k], truth)
            writers[split[k]].write(key, members)
        for wr in writers.values():
            wr.close()
    except BaseException:
        for wr in writers.values():
            wr.abort()
        raise
    return [d for s in SPLITS for d in writers[s].done]


def _index(config, keys, ids, split, digest: str, shards, pipeline: dict, limit: int) -> dict:
    """``index.json`` (schema ``shard-index``) of the packed shards."""
    return {
        "schema_version": "1.0",
        "created_by": f"rigdata {__version__}",
        "samples": len(keys),
        "source_digest": digest,
        "shards": shards,
        "split": {
            "method": "u = int(sha256(capture_id)[:8], 16) / 2^32; u < test_fraction -> test"
            + (", u < test_fraction + val_fraction -> val" if config.val_fraction else ""),
            "test_fraction": config.test_fraction,
            "train": sorted(ids[k][0] for k in keys if split[k] == "train"),
            "test": sorted(ids[k][0] for k in keys if split[k] == "test"),
        }
        | (
            {
                "val_fraction": config.val_fraction,
                "val": sorted(ids[k][0] for k in keys if split[k] == "val"),
            }
            if config.val_fraction
            else {}
        ),
        "features": FEATURES | (OPTIONAL_FEATURES if config.truth_labels else {}),
        "pipeline": pipeline,
        "shard_size_bytes": limit,
    }


def _packable(all_works: list[Path], given) -> tuple[list[Path], dict, list[dict]]:
    """The work folders that can be packed (:func:`unpackable_reason`), their samples by key
    (``{key: (capture id, work)}``; a capture id in several work folders is packed from none of
    them) and the skipped ones with their reasons. Nothing packable is :class:`InputError`."""
    ok, skipped = [], []
    for w in all_works:
        why = unpackable_reason(w)
        if why:
            skipped.append({"work": str(w), "reason": why})
            log.warning("pack: skipping %s: %s", w, why)
        else:
            ok.append(w)
    if not ok:
        why = "; ".join(f"{sk['work']}: {sk['reason']}" for sk in skipped[:3]) + (
            " ..." if len(skipped) > 3 else ""
        )
        raise InputError(f"nothing to pack: no work folder can be packed ({why})", Path(given[0]))
    by_key: dict[str, list[tuple[str, Path]]] = {}
    for w in ok:
        cid = read_json(WorkLayout(w).record("rectify")).get("capture_id") or w.name
        by_key.setdefault(sample_key(cid), []).append((cid, w))
    ids = {}
    for k, entries in by_key.items():
        if len(entries) == 1:
            ids[k] = entries[0]
            continue
        for cid, w in entries:  # which copy is right is unknown: none is packed
            why = (
                f"capture id {cid!r} (sample key {k}) is in {len(entries)} work folders: "
                + ", ".join(str(e[1]) for e in entries)
            )
            skipped.append({"work": str(w), "reason": why})
            log.warning("pack: skipping %s: %s", w, why)
    if not ids:
        raise InputError(
            "nothing to pack: every finished work folder shares its capture id with another",
            Path(given[0]),
        )
    return ok, ids, skipped


def _up_to_date(out: Path, digest: str, skipped: list[dict]) -> PackResult | None:
    """The earlier pack in ``out`` when it was made from the same sources and configuration
    (``digest``) and its shards are all there; else None."""
    idx_path = ShardsLayout(out).index
    if not idx_path.is_file():
        return None
    try:
        old = read_json(idx_path)
        if old.get("source_digest") == digest and all(
            (out / s["name"]).is_file() for s in old["shards"]
        ):
            log.info("pack: %s is up to date (same sources and configuration), skipping", out)
            return PackResult(
                out,
                idx_path,
                [out / s["name"] for s in old["shards"]],
                old["samples"],
                sum(s["bytes"] for s in old["shards"]),
                0.0,
                True,
                skipped,
            )
    except Exception:
        pass
    return None


def run(
    config: PackConfig,
    works: list[str | Path],
    out: str | Path,
    force: bool = False,
    progress: bool = True,
) -> PackResult:
    """Pack the finished work folders ``works`` (or folders of them) into ``out``."""
    import time

    t0 = time.perf_counter()
    out = Path(out)
    if not 0 <= config.test_fraction <= 1:
        raise InputError(f"pack.test_fraction = {config.test_fraction}: must be within 0..1")
    if config.shard_size_mb <= 0:
        raise InputError(f"pack.shard_size_mb = {config.shard_size_mb}: must be positive")
    all_works = find_works([Path(w) for w in works])
    for w in all_works:
        if out.resolve() == w.resolve() or out.resolve() in w.resolve().parents:
            raise InputError(
                f"the shard folder would replace the work folder {w}: give another -o", out
            )
    # before any work: never replace a user's folder, nor a user's file inside rigdata's
    claim_output_dir(out, "shards", "the shard folder (pack -o)")
    check_removable(out, "the shard folder (pack -o)")
    ok, ids, skipped = _packable(all_works, works)
    digest = _digest(config, ok)
    if not force and (old := _up_to_date(out, digest, skipped)) is not None:
        return old
    keys = sorted(ids, key=lambda k: hashlib.sha256(k.encode()).hexdigest())
    # refused before any writing
    pipeline = _pipeline([ids[k][1] for k in keys]) | {"pack": config_dict(config)}
    split = {k: split_of(ids[k][0], config.test_fraction, config.val_fraction) for k in keys}
    out.parent.mkdir(parents=True, exist_ok=True)
    clean_leftovers(out)  # what a killed earlier pack left
    tmp = tmp_path(out)
    tmp.mkdir()
    try:
        write_marker(tmp, "shards")
        limit = int(config.shard_size_mb * 1e6)
        shards = _write_shards(tmp, keys, ids, split, limit, progress, config.truth_labels)
        index = _index(config, keys, ids, split, digest, shards, pipeline, limit)
        errs = schema_errors(index, "shard-index")
        if errs:  # pragma: no cover - a bug, not bad input
            raise RuntimeError(f"index does not match its schema: {errs[:3]}")
        (tmp / ShardsLayout(out).pipeline.name).write_text(pipeline_toml(pipeline))
        write_json(tmp / ShardsLayout(out).index.name, index)
        # out was claimed above: empty, missing or rigdata's shards (checked again: files a user
        # added while packing are not deleted either)
        replace_owned_dir(tmp, out, "the shard folder (pack -o)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    total = sum(s["bytes"] for s in shards)
    secs = time.perf_counter() - t0
    log.info(
        "pack: %d samples in %d shards, %.1f MB, %.1f s (%.0f MB/s)",
        len(keys),
        len(shards),
        total / 1e6,
        secs,
        total / 1e6 / max(secs, 1e-9),
    )
    return PackResult(
        out,
        ShardsLayout(out).index,
        [out / s["name"] for s in shards],
        len(keys),
        total,
        secs,
        False,
        skipped,
    )


def verify(shards_dir: str | Path, progress: bool = True) -> list[str]:
    """Every problem of a shard folder: index schema, shard sha256/bytes, every sample decoded."""

    d = Path(shards_dir)
    idx_path = ShardsLayout(d).index
    if not idx_path.is_file():
        return [f"{idx_path}: no index (not a rigdata shard folder, or packing did not finish)"]
    try:
        index = read_json(idx_path)
    except Exception as e:
        return [f"{idx_path}: unreadable index: {e}"]
    errs = [f"{idx_path}: {e}" for e in schema_errors(index, "shard-index")]
    if errs:
        return errs
    problems = []
    seen = 0
    try:
        features = index_features(index, idx_path)
    except InputError as e:
        return problems + [str(e)]
    where_key: dict[str, str] = {}  # sample key -> the shard that holds it
    indexed = {s["name"] for s in index["shards"]}
    for stray in sorted(p.name for p in d.glob("*.tar") if p.name not in indexed):
        problems.append(f"{d / stray}: a shard that index.json does not list")
    toml_path = ShardsLayout(d).pipeline
    if toml_path.is_file():  # a shard folder from before pipeline.toml existed has none
        import tomllib

        try:
            doc = tomllib.loads(read_limited(toml_path, TEXT_LIMIT, "pipeline.toml").decode())
            doc.pop("pipeline", None)
            if doc != index["pipeline"]:
                problems.append(f"{toml_path}: differs from index.json's pipeline block")
        except (tomllib.TOMLDecodeError, UnicodeDecodeError, OSError, InputError) as e:
            problems.append(f"{toml_path}: unreadable ({e})")
    for i, a in enumerate(SPLITS):
        for b in SPLITS[i + 1 :]:
            in_both = sorted(set(index["split"].get(a, ())) & set(index["split"].get(b, ())))
            if in_both:
                problems.append(
                    f"{idx_path}: captures in both the {a} and the {b} split: {', '.join(in_both)}"
                )
    for s in tqdm(index["shards"], desc="verify", unit="shard", disable=not progress):
        p = d / s["name"]
        if not p.is_file():
            problems.append(f"{p}: missing")
            continue
        if p.stat().st_size != s["bytes"]:
            problems.append(f"{p}: {p.stat().st_size} bytes, index says {s['bytes']}")
        if sha256_file(p) != s["sha256"]:
            problems.append(f"{p}: sha256 mismatch (the shard changed or is corrupt)")
        if not s["name"].startswith(f"{s['split']}-"):
            problems.append(f"{p}: a {s['split']} shard whose name says otherwise")
        samples = _read_shard(p, problems)
        if samples is None:
            continue
        if sorted(samples) != sorted(s["keys"]):
            problems.append(
                f"{p}: samples {sorted(samples)} differ from the index's {sorted(s['keys'])}"
            )
        for key, members in samples.items():
            seen += 1
            if key in where_key:
                problems.append(f"{p}: sample {key} is also in {where_key[key]}")
            where_key[key] = s["name"]
            problems += _sample_check(p, key, members, s["split"], features)
    if seen != index["samples"]:
        problems.append(f"{idx_path}: {seen} samples in the shards, index says {index['samples']}")
    return problems


def _read_shard(p: Path, problems: list[str]) -> dict[str, dict[str, bytes]] | None:
    """The members of shard ``p`` by sample key (regular files within the size limit; the others
    are reported in ``problems``), or None when the tar cannot be read."""
    samples: dict[str, dict[str, bytes]] = {}
    try:
        with tarfile.open(p, "r") as tar:
            for m in tar:
                if not m.isfile():
                    problems.append(
                        f"{p}: member {m.name!r} is not a regular file (a link or a folder)"
                    )
                    continue
                if m.size > MEMBER_LIMIT:  # never read into memory
                    problems.append(f"{p}: member {m.name!r} has {m.size} bytes, over the limit")
                    continue
                key, _, ext = m.name.partition(".")
                samples.setdefault(key, {})[ext] = tar.extractfile(m).read()
    except (tarfile.TarError, OSError, EOFError) as e:
        problems.append(f"{p}: unreadable tar ({e})")
        return None
    return samples


def _sample_check(
    p: Path, key: str, members: dict[str, bytes], split: str, features: dict = FEATURES
) -> list[str]:
    """Every problem of one sample: missing or unexpected members, sizes (from the headers,
    before decoding), then each member decoded against its feature's dtype and shape."""
    import cv2

    problems = member_problems(str(p), key, list(members), features)
    header_probs = sample_problems(members)
    problems += [f"{p}: sample {key}: {e}" for e in header_probs]
    if header_probs:
        return problems
    for ext, data in members.items():
        spec = features.get(ext)
        where = f"{p}: sample {key}: {ext}"
        if spec is None:
            continue  # reported by member_problems
        try:
            if spec["format"] == "png":
                arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
                if arr is None:
                    raise ValueError("cannot decode PNG")
            elif spec["format"] == "npy":
                arr = np.load(io.BytesIO(data), allow_pickle=False)
            else:
                meta = json.loads(data)
                if isinstance(meta, dict) and meta.get("split") not in (None, split):
                    problems.append(
                        f"{where}: says split {meta.get('split')!r}, but it is in a {split} shard"
                    )
                continue
        except Exception as e:
            problems.append(f"{where}: {e}")
            continue
        if (
            str(arr.dtype) != spec["dtype"]
            or arr.ndim != len(spec["shape"])
            or any(n is not None and n != a for n, a in zip(spec["shape"], arr.shape))
        ):
            problems.append(
                f"{where}: {arr.dtype} {arr.shape}, index says {spec['dtype']} {spec['shape']}"
            )
        elif spec["format"] == "npy" and not np.all(np.isfinite(arr)):
            problems.append(f"{where}: non-finite values")
    return problems
