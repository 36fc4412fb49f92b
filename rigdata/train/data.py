"""Shards -> training tensors, through ``webdataset`` and a torch ``DataLoader``.

A sample becomes (no batch axis): ``left``, ``right`` (3, H, W) float 0..1; ``dp`` (2, h, w)
float, the two DP halves each divided by the mean of their sum / 2 (an exposure
normalisation); ``w_r`` (H, W, 2) W_r in DP pixel coordinates; ``disp``, ``conf``, ``occ``
(1, H, W) the right view's disparity, C_gt and C_occ (``disp``/``conf`` from the label source,
:mod:`rigdata.train.labels`: rigdata's by default); ``key``. Rectified maps are centre
cropped to multiples of 8 (the DC features' stride); the DP images are untouched.

Training augmentation (:func:`augment`, off unless asked; the paper describes none):

- a random crop of the rectified maps (the same window in ``left``, ``right``, the labels
  and ``w_r``: a disparity stays a disparity, and W_r still points each kept right pixel at
  its dual-pixel position; the DP images stay whole), as stereo networks are trained
  (Mayer et al. 2016; Chang & Chen, PSMNet 2018) -- it is also what makes a CPU step cheap;
- photometric jitter drawn for each view on its own, as two phones' image processing differ
  (asymmetric colour augmentation, Lipson et al., RAFT-Stereo 2021): a gain (+-20 %), a
  per-channel white balance (+-8 %) and a gamma (0.8..1.25). The DP halves are not touched:
  their exposure normalisation removes a gain already.

The stream is deterministic: shards in index order, samples in shard order, shuffled
per epoch with a buffer seeded by (seed, epoch), and each sample's augmentation drawn from a
generator seeded by (seed, epoch, its position in the epoch). A resumed run skips exactly the
samples it had consumed, so it sees what an uninterrupted run would have.

A small split is decoded once (:class:`SplitCache`): :func:`stream` without workers keeps each
sample's tensors (after its label source: an SGBM label is computed once, not every epoch)
while the split fits in ``CACHE_BYTES``, and from the second epoch on takes them, in the
order the shards gave, from memory; the shuffle and the augmentation are applied to them as
to decoded ones, so the stream is the same sample for sample. A split larger than the bound
is read from the shards every epoch, as before.
"""

from __future__ import annotations

import itertools
import random
from pathlib import Path

import numpy as np
import torch

from rigdata.io import shards as shards_io
from rigdata.train.labels import LabelSource, relabel

__all__ = ["to_tensors", "augment", "split_size", "stream", "loader", "SplitCache"]

#: the rectified maps a crop cuts (channel-first), and W_r (H, W, 2)
_CROPPED = ("left", "right", "disp", "conf", "occ")
#: the most memory a :class:`SplitCache` holds, bytes (a `small` sample is about 6 MB)
CACHE_BYTES = 2 << 30


class SplitCache:
    """One split's samples as tensors (:func:`to_tensors` after :func:`relabel`), in the
    shards' order, kept while they fit in ``limit`` bytes. ``complete`` once a whole epoch
    has been added within the bound; from then on :meth:`samples` replays them."""

    def __init__(self, limit: int = CACHE_BYTES):
        self.limit, self.bytes = limit, 0
        self.order: list[dict] = []
        self.complete = False
        self.full = False  # over the bound: caching given up

    def add(self, t: dict) -> None:
        if self.full or self.complete:
            return
        n = sum(v.numel() * v.element_size() for v in t.values() if torch.is_tensor(v))
        if self.bytes + n > self.limit:
            self.full, self.order, self.bytes = True, [], 0
            return
        self.order.append(t)
        self.bytes += n

    def finish(self) -> None:
        """The epoch that filled the cache ended: every sample of the split is in it."""
        self.complete = not self.full and bool(self.order)

    def samples(self):
        return iter(self.order)


def _crop8(a: np.ndarray, H: int, W: int) -> np.ndarray:
    h8, w8 = H - H % 8, W - W % 8
    y0, x0 = (H - h8) // 2, (W - w8) // 2
    return a[y0 : y0 + h8, x0 : x0 + w8]


def to_tensors(s: dict) -> dict:
    H, W = s["disp_right"].shape
    rgb = {
        k: torch.from_numpy(
            np.ascontiguousarray(_crop8(s[k], H, W)).transpose(2, 0, 1).copy()
        ).float()
        / 255
        for k in ("left", "right")
    }
    a = s["dp_a"].astype(np.float32)
    b = s["dp_b"].astype(np.float32)
    norm = max(float((a + b).mean()) / 2, 1e-6)
    dp = torch.from_numpy(np.stack([a, b]) / norm)
    maps = {
        k: torch.from_numpy(np.ascontiguousarray(_crop8(s[src], H, W)))[None].float()
        for k, src in (("disp", "disp_right"), ("conf", "conf_right"), ("occ", "occ_right"))
    }
    w_r = torch.from_numpy(np.ascontiguousarray(_crop8(s["warp_right_dp"], H, W))).float()
    return {"key": s["key"], **rgb, "dp": dp, "w_r": w_r, **maps}


def augment(
    t: dict, rng: np.random.Generator, crop: tuple[int, int] = (0, 0), photometric: bool = False
) -> dict:
    """A training sample (:func:`to_tensors`) cropped to ``crop`` = (height, width) px (each a
    multiple of 8, 0 = the whole extent; larger than the image = the whole extent) at a random
    window, and with ``photometric`` jitter per view (see the module docstring). Returns a
    new dict; ``t`` is not changed."""
    out = dict(t)
    H, W = t["right"].shape[-2:]
    ch = min(crop[0], H) // 8 * 8 if crop[0] else H
    cw = min(crop[1], W) // 8 * 8 if crop[1] else W
    if (ch, cw) != (H, W):
        y0 = int(rng.integers(0, H - ch + 1))
        x0 = int(rng.integers(0, W - cw + 1))
        for k in _CROPPED:
            out[k] = t[k][..., y0 : y0 + ch, x0 : x0 + cw]
        out["w_r"] = t["w_r"][y0 : y0 + ch, x0 : x0 + cw]
    if photometric:
        for k in ("left", "right"):
            gain = float(np.exp(rng.uniform(np.log(0.8), np.log(1.2))))
            wb = torch.from_numpy(rng.uniform(0.92, 1.08, 3).astype(np.float32))[:, None, None]
            gamma = float(np.exp(rng.uniform(np.log(0.8), np.log(1.25))))
            out[k] = (out[k] * gain * wb).clamp(0, 1) ** gamma
    return out


def split_size(shards_dir: str | Path, split: str) -> int:
    idx = shards_io.load_index(shards_dir)
    return sum(s["samples"] for s in idx["shards"] if s["split"] == split)


class _Epoch(torch.utils.data.IterableDataset):
    """One epoch of a split, deterministic for a given (seed, epoch)."""

    def __init__(
        self,
        shards_dir: Path,
        split: str,
        seed: int,
        epoch: int,
        shuffle: int,
        skip: int = 0,
        labels: str = "rigdata",
        crop: tuple[int, int] = (0, 0),
        photometric: bool = False,
        cache: SplitCache | None = None,
    ):
        self.cache = cache
        self.shards_dir, self.split, self.seed, self.epoch, self.shuffle, self.skip = (
            Path(shards_dir),
            split,
            seed,
            epoch,
            shuffle,
            skip,
        )
        self.labels = LabelSource(labels)
        self.crop, self.photometric = tuple(crop), photometric

    def _decoded(self):
        """The split's samples in the shards' order, as tensors: from the cache once it holds
        them all, else decoded (and added to a cache still filling)."""
        c = self.cache
        if c is not None and c.complete:
            yield from c.samples()
            return
        for s in shards_io.webdataset(self.shards_dir, self.split, verify=False):
            t = to_tensors(relabel(s, self.labels))
            if c is not None:
                c.add(t)
            yield t
        if c is not None:
            c.finish()

    def __iter__(self):
        it = self._decoded()
        if self.shuffle > 1:
            rng = random.Random(hash((self.seed, self.epoch)) & 0xFFFFFFFF)
            it = _buffer_shuffle(it, self.shuffle, rng)
        aug = any(self.crop) or self.photometric
        for i, t in enumerate(itertools.islice(it, self.skip, None), start=self.skip):
            if aug:  # drawn from (seed, epoch, position): a resumed run draws the same
                g = np.random.default_rng([self.seed & 0xFFFFFFFF, self.epoch, i])
                t = augment(t, g, self.crop, self.photometric)
            yield t


def _buffer_shuffle(it, n: int, rng: random.Random):
    buf = []
    for x in it:
        buf.append(x)
        if len(buf) >= n:
            yield buf.pop(rng.randrange(len(buf)))
    while buf:
        yield buf.pop(rng.randrange(len(buf)))


def _collate(batch: list[dict]) -> dict:
    out = {"key": [b["key"] for b in batch]}
    for k in batch[0]:
        if k != "key":
            out[k] = torch.stack([b[k] for b in batch])
    return out


def loader(
    shards_dir: str | Path,
    split: str,
    batch_size: int = 1,
    workers: int = 0,
    seed: int = 0,
    epoch: int = 0,
    shuffle: int = 0,
    skip: int = 0,
    labels: str = "rigdata",
    crop: tuple[int, int] = (0, 0),
    photometric: bool = False,
    cache: SplitCache | None = None,
) -> torch.utils.data.DataLoader:
    """A DataLoader over one epoch. With workers, the shards are read in a worker process
    (one, so that the order stays the index's; decoding happens there). ``labels``: the label
    source of ``disp``/``conf`` (:mod:`rigdata.train.labels`); ``crop``, ``photometric``: the
    training augmentation (:func:`augment`; off by default, as for evaluation); ``cache``: a
    :class:`SplitCache` of this split and label source (only without workers: a worker's
    memory ends with its epoch)."""
    if workers:
        cache = None
    ds = _Epoch(
        Path(shards_dir), split, seed, epoch, shuffle, skip, labels, crop, photometric, cache
    )
    return torch.utils.data.DataLoader(
        ds, batch_size=batch_size, num_workers=min(workers, 1), collate_fn=_collate
    )


def stream(
    shards_dir: str | Path,
    split: str,
    batch_size: int,
    workers: int,
    seed: int,
    shuffle: int,
    consumed: int,
    labels: str = "rigdata",
    crop: tuple[int, int] = (0, 0),
    photometric: bool = False,
):
    """Endless batches, epoch after epoch, starting after ``consumed`` samples (augmented as
    :func:`augment` with ``crop`` and ``photometric``); without workers the split is decoded
    once (:class:`SplitCache`) while it fits."""
    n = split_size(shards_dir, split)
    if n == 0:
        from rigdata.errors import InputError
        from rigdata.io.layout import ShardsLayout

        raise InputError(f"no {split} samples", ShardsLayout(shards_dir).index)
    epoch, skip = divmod(consumed, n)
    cache = None if workers else SplitCache()
    while True:
        yield from loader(
            shards_dir,
            split,
            batch_size,
            workers,
            seed,
            epoch,
            shuffle,
            skip,
            labels,
            crop,
            photometric,
            cache,
        )
        epoch, skip = epoch + 1, 0
