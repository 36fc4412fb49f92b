"""Reading rigdata shards: the index, checksums, and a ``webdataset`` pipeline of decoded samples.

A decoded sample is a dict: ``key`` (str), ``meta`` (dict), ``left``/``right`` uint8
(H, W, 3) RGB, ``dp_a``/``dp_b`` uint16 (h, w), and float32 arrays ``disp_left``,
``disp_right``, ``conf_left``, ``conf_right``, ``occ_left``, ``occ_right`` (H, W) and
``warp_left``, ``warp_right``, ``warp_right_dp`` (H, W, 2). See :mod:`rigdata.stages.pack`.
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import cv2
import numpy as np

from rigdata.errors import InputError
from rigdata.io.jsonio import read_json, schema_errors
from rigdata.stages.common import sha256_file

__all__ = ["load_index", "shard_paths", "decode_sample", "webdataset", "check_shards"]


def load_index(shards_dir: str | Path) -> dict:
    p = Path(shards_dir) / "index.json"
    if not p.is_file():
        raise InputError("no shard index (run `rigdata pack`, or packing did not finish)", p)
    doc = read_json(p)
    errs = schema_errors(doc, "shard-index")
    if errs:
        raise InputError(f"invalid shard index: {errs[0]}", p)
    return doc


def shard_paths(shards_dir: str | Path, split: str | None = None) -> list[Path]:
    d = Path(shards_dir)
    idx = load_index(d)
    return [d / s["name"] for s in idx["shards"] if split is None or s["split"] == split]


def check_shards(shards_dir: str | Path, split: str | None = None) -> None:
    """Raise :class:`InputError` if a shard's sha256 or size differs from the index."""
    d = Path(shards_dir)
    for s in load_index(d)["shards"]:
        if split is not None and s["split"] != split:
            continue
        p = d / s["name"]
        if not p.is_file() or p.stat().st_size != s["bytes"] or sha256_file(p) != s["sha256"]:
            raise InputError("shard missing or its sha256 differs from index.json (run `rigdata verify`)", p)


def decode_sample(raw: dict) -> dict:
    """A raw webdataset sample (``__key__`` + member bytes) -> numpy arrays (see module doc)."""
    out = {"key": raw["__key__"]}
    for ext, data in raw.items():
        if ext.startswith("__"):
            continue
        name, _, kind = ext.rpartition(".")
        if kind == "png":
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
            out[name] = np.ascontiguousarray(img[..., ::-1]) if img.ndim == 3 else img
        elif kind == "npy":
            out[name] = np.load(io.BytesIO(data), allow_pickle=False)
        elif kind == "json":
            out[name] = json.loads(data)
    return out


def webdataset(shards_dir: str | Path, split: str | None = "train", verify: bool = True, shuffle: int = 0, **kw):
    """A ``webdataset.WebDataset`` of decoded samples of ``split`` (checksums verified first)."""
    import webdataset as wds

    if verify:
        check_shards(shards_dir, split)
    urls = [str(p) for p in shard_paths(shards_dir, split)]
    if not urls:
        raise InputError(f"no {split} shards", Path(shards_dir) / "index.json")
    ds = wds.WebDataset(urls, shardshuffle=False, empty_check=False, **kw)
    if shuffle:
        ds = ds.shuffle(shuffle)
    return ds.map(decode_sample)
