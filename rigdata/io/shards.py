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
from rigdata.io.files import sha256_file
from rigdata.io.jsonio import read_json, schema_errors
from rigdata.io.layout import ShardsLayout, WorkLayout

__all__ = [
    "disparity_max",
    "load_index",
    "shard_paths",
    "decode_sample",
    "webdataset",
    "check_shards",
    "FEATURES",
    "PNG_MEMBERS",
    "NPY_MEMBERS",
    "member_problems",
    "OPTIONAL_FEATURES",
    "index_features",
    "member_shape",
    "sample_problems",
    "MEMBER_LIMIT",
]

# sample members (``<key>.<name>``) and the work-folder file each is made from
_REL = WorkLayout(Path())  # paths relative to a work folder, as stage records name them
PNG_MEMBERS = {f"{n}.png": _REL.rel(_REL.rectified(n)) for n in ("left", "right", "dp_a", "dp_b")}
NPY_MEMBERS = {
    **{
        f"{n}.npy": _REL.rel(_REL.rectified(n))
        for n in ("disp_left", "disp_right", "conf_left", "conf_right")
    },
    **{f"occ_{s}.npy": _REL.rel(_REL.occlusion(s)) for s in ("left", "right")},
    **{
        f"{n}.npy": _REL.rel(_REL.rectified(n))
        for n in ("warp_left", "warp_right", "warp_right_dp")
    },
}
FEATURES = {
    "left.png": {"format": "png", "dtype": "uint8", "shape": [None, None, 3]},
    "right.png": {"format": "png", "dtype": "uint8", "shape": [None, None, 3]},
    "dp_a.png": {"format": "png", "dtype": "uint16", "shape": [None, None]},
    "dp_b.png": {"format": "png", "dtype": "uint16", "shape": [None, None]},
    **{
        k: {
            "format": "npy",
            "dtype": "float32",
            "shape": [None, None] + ([2] if k.startswith("warp") else []),
        }
        for k in NPY_MEMBERS
    },
    "meta.json": {"format": "json", "dtype": "object", "shape": []},
}


#: members a shard folder may add to every sample (``pack.truth_labels``): the simulator's exact
#: disparity of the right view through the sample's rectification (0 = unknown)
OPTIONAL_FEATURES = {
    "truth_disp_right.npy": {"format": "npy", "dtype": "float32", "shape": [None, None]},
}


def index_features(index: dict, where) -> dict:
    """The members every sample of a shard folder holds: :data:`FEATURES`, with the optional
    ones its ``index.json`` declares. An index declaring anything else is :class:`InputError`
    (a crafted index cannot make rigdata accept arbitrary members)."""
    declared = index.get("features") or FEATURES
    extra = set(declared) - set(FEATURES)
    if extra - set(OPTIONAL_FEATURES) or any(
        declared[k] != (FEATURES | OPTIONAL_FEATURES)[k] for k in declared
    ):
        raise InputError(
            f"index.json declares features rigdata does not write: {sorted(declared)}", where
        )
    return FEATURES | {k: OPTIONAL_FEATURES[k] for k in sorted(extra)}


def member_problems(
    where: str, key: str, names: list[str], features: dict | None = None
) -> list[str]:
    """What is wrong with the member names of one sample: missing or unexpected members
    (``features``: the shard folder's, :func:`index_features`; default :data:`FEATURES`)."""
    features = FEATURES if features is None else features
    out = []
    missing = set(features) - set(names)
    extra = sorted(set(names) - set(features))
    if missing:
        out.append(f"{where}: sample {key}: missing members {sorted(missing)}")
    if extra:
        out.append(f"{where}: sample {key}: unexpected members {extra}")
    return out


def load_index(shards_dir: str | Path) -> dict:
    p = ShardsLayout(shards_dir).index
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
    """Raise :class:`InputError` if a shard's sha256 or size differs from the index, or its tar
    holds other samples or members than the index and the format say (e.g. a shard resealed
    by hand), or members that are not regular files: checked before any step reads one."""
    import tarfile

    d = Path(shards_dir)
    index = load_index(d)
    features = index_features(index, ShardsLayout(d).index)
    for s in index["shards"]:
        if split is not None and s["split"] != split:
            continue
        p = d / s["name"]
        if not p.is_file() or p.stat().st_size != s["bytes"] or sha256_file(p) != s["sha256"]:
            raise InputError(
                "shard missing or its sha256 differs from index.json (run `rigdata verify`)", p
            )
        samples: dict[str, list[str]] = {}
        try:
            with tarfile.open(p, "r") as tar:
                for m in tar:
                    if not m.isfile():
                        raise InputError(
                            f"member {m.name!r} is not a regular file (run `rigdata verify`)", p
                        )
                    if m.size > MEMBER_LIMIT:
                        raise InputError(
                            f"member {m.name!r} has {m.size} bytes, over the limit of "
                            f"{MEMBER_LIMIT >> 20} MiB (run `rigdata verify`)",
                            p,
                        )
                    key, _, name = m.name.partition(".")
                    samples.setdefault(key, []).append(name)
        except (tarfile.TarError, OSError, EOFError) as e:
            raise InputError(f"unreadable tar ({e})", p) from None
        if sorted(samples) != sorted(s["keys"]):
            raise InputError("its samples differ from index.json's (run `rigdata verify`)", p)
        for key, names in samples.items():
            probs = member_problems(str(p), key, names, features)
            if probs:
                raise InputError(probs[0].removeprefix(f"{p}: ") + " (run `rigdata verify`)", p)


#: the largest member a shard may hold, bytes (a 64-megapixel float32 warp is 512 MB)
MEMBER_LIMIT = 512 << 20


def disparity_max(shards_dir: str | Path, split: str) -> float | None:
    """The largest ``disparity_px`` upper bound (px) that a split's samples state in their
    ``meta.json``, read from the tar members alone (nothing decoded but those, each at most
    64 KiB; a member that is not a number is left out); None when no sample states one."""
    import math
    import tarfile

    hi = None
    for p in shard_paths(shards_dir, split):
        try:
            with tarfile.open(p, "r") as tar:
                for m in tar:
                    if not (m.isfile() and m.name.endswith(".meta.json")) or m.size > 1 << 16:
                        continue
                    f = tar.extractfile(m)
                    try:
                        v = float(json.loads(f.read(1 << 16))["disparity_px"][1])
                    except (ValueError, KeyError, TypeError, IndexError):
                        continue
                    if math.isfinite(v) and v > 0:
                        hi = v if hi is None else max(hi, v)
        except (tarfile.TarError, OSError, EOFError) as e:
            raise InputError(f"unreadable tar ({e})", p) from None
    return hi


def confident_disparity_max(
    shards_dir: str | Path, split: str, max_samples: int = 256, min_conf: float = 0.5
) -> float | None:
    """The largest right-view label ``disp_right`` (px) where ``conf_right`` >= ``min_conf``
    over the split's first ``max_samples`` samples (read through :func:`webdataset`, each
    member within its size limit); None when no sample has a confident label."""
    import itertools

    import numpy as np

    hi = None
    for s in itertools.islice(webdataset(shards_dir, split, verify=False), max_samples):
        d, c = s.get("disp_right"), s.get("conf_right")
        if d is None or c is None or np.shape(d) != np.shape(c):
            continue
        m = (np.asarray(c) >= min_conf) & np.isfinite(d)
        if m.any():
            v = float(np.asarray(d)[m].max())
            hi = v if hi is None else max(hi, v)
    return hi


def member_shape(ext: str, data: bytes) -> tuple[int, ...]:
    """The array shape a member's header states, read without decoding it: (H, W) or (H, W, C)
    for a PNG (from IHDR), the ``.npy`` header's shape. Raises ValueError on a bad header."""
    if ext.endswith(".png"):
        if len(data) < 26 or data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
            raise ValueError("not a PNG (bad signature or no IHDR)")
        w, h = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
        colour = data[25]
        return (h, w) if colour in (0, 4) else (h, w, 3)
    if ext.endswith(".npy"):
        f = io.BytesIO(data)
        version = np.lib.format.read_magic(f)
        read = (
            np.lib.format.read_array_header_1_0
            if version == (1, 0)
            else np.lib.format.read_array_header_2_0
        )
        shape, _, dtype = read(f)  # the header only: nothing is unpickled or allocated
        if dtype.hasobject:
            raise ValueError("an object array (rigdata never unpickles)")
        return tuple(int(n) for n in shape)
    raise ValueError(f"no array in a {ext} member")


def sample_problems(raw: dict) -> list[str]:
    """What keeps a raw sample from being decoded safely, read from the headers alone: a
    member too large, an image or map whose size is not the ``meta.json``'s width x height,
    or more pixels than :data:`rigdata.io.images.MAX_PIXELS`. Empty = decode it."""
    from rigdata.io.images import MAX_PIXELS

    probs = []
    try:
        meta = json.loads(raw.get("meta.json", b"{}"))
        W, H = int(meta["width"]), int(meta["height"])
    except (ValueError, KeyError, TypeError):
        return ["meta.json: unreadable or without width/height"]
    if W * H > MAX_PIXELS or W <= 0 or H <= 0:
        return [f"meta.json: {W}x{H} (W x H) is empty or over {MAX_PIXELS / 1e6:.0f} megapixels"]
    for ext, data in raw.items():
        if ext.startswith("__") or ext == "meta.json":
            continue
        if len(data) > MEMBER_LIMIT:
            probs.append(f"{ext}: {len(data)} bytes, over the member limit")
            continue
        try:
            shape = member_shape(ext, data)
        except ValueError as e:
            probs.append(f"{ext}: {e}")
            continue
        if ext.startswith(("dp_a", "dp_b")):  # the dual-pixel grid is its own
            if len(shape) != 2 or shape[0] * shape[1] > MAX_PIXELS:
                probs.append(f"{ext}: shape {shape} is not a single-channel image within the limit")
        elif shape[:2] != (H, W):
            probs.append(f"{ext}: shape {shape}, but meta.json says {W}x{H} (W x H)")
    return probs


def decode_sample(raw: dict) -> dict:
    """A raw webdataset sample (``__key__`` + member bytes) -> numpy arrays (see module doc).
    Every member's size is checked from its header first (:func:`sample_problems`): a crafted
    member (a huge PNG, a shape that is not the sample's) is :class:`InputError`, never decoded."""
    probs = sample_problems(raw)
    if probs:
        raise InputError(
            f"sample {raw.get('__key__')!r}: {probs[0]} (run `rigdata verify`)", raw.get("__url__")
        )
    out = {"key": raw["__key__"]}
    for ext, data in raw.items():
        if ext.startswith("__"):
            continue
        name, _, kind = ext.rpartition(".")
        if kind == "png":
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise InputError(
                    f"sample {raw['__key__']!r}: {ext} cannot be decoded", raw.get("__url__")
                )
            out[name] = np.ascontiguousarray(img[..., ::-1]) if img.ndim == 3 else img
        elif kind == "npy":
            out[name] = np.load(io.BytesIO(data), allow_pickle=False)
        elif kind == "json":
            out[name] = json.loads(data)
    return out


def webdataset(
    shards_dir: str | Path, split: str | None = "train", verify: bool = True, shuffle: int = 0, **kw
):
    """A ``webdataset.WebDataset`` of decoded samples of ``split`` (checksums verified first)."""
    import webdataset as wds

    if verify:
        check_shards(shards_dir, split)
    urls = [str(p) for p in shard_paths(shards_dir, split)]
    if not urls:
        raise InputError(f"no {split} shards", ShardsLayout(shards_dir).index)
    ds = wds.WebDataset(urls, shardshuffle=False, empty_check=False, **kw)
    if shuffle:
        ds = ds.shuffle(shuffle)
    return ds.map(decode_sample)
