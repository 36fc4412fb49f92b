"""Procedural, tileable textures for the rig simulator (pure numpy).

All tiles are periodic (they wrap seamlessly), so a surface can repeat a
tile by using texture coordinates beyond 1. Tiles are linear RGB in [0, 1].
"""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path

import numpy as np

__all__ = [
    "TextureKind",
    "make_tile",
    "make_atlas",
    "sample_atlas",
    "photo_tile",
    "PHOTO_DIR",
    "PHOTOS",
]

#: Debian's opencv-doc sample photographs (``scripts/setup.sh`` installs the package)
PHOTO_DIR = "/usr/share/doc/opencv-doc/examples/data"
#: the photographs used as natural textures: scenes and objects with natural image statistics
#: (no charts, logos, text or stereo pairs the benchmark scores against)
PHOTOS = (
    "baboon.jpg",
    "building.jpg",
    "fruits.jpg",
    "home.jpg",
    "messi5.jpg",
    "aero1.jpg",
    "graf1.png",
    "leuvenA.jpg",
    "orange.jpg",
    "apple.jpg",
    "butterfly.jpg",
    "board.jpg",
    "lena.jpg",
    "starry_night.jpg",
    "basketball1.png",
    "pic1.png",
)


class TextureKind(StrEnum):
    NOISE = "noise"  # fractal 1/f noise: well textured
    CHECKER = "checker"  # repeated texture
    DOTS = "dots"  # repeated texture
    HSTRIPES = "hstripes"  # lines parallel to the texture's u axis (aperture problem)
    VSTRIPES = "vstripes"  # lines parallel to the texture's v axis
    FLAT = "flat"  # textureless
    PHOTO = "photo"  # a photograph (natural image statistics), see photo_tile


def _fractal_noise(rng: np.random.Generator, size: int, beta: float) -> np.ndarray:
    """Periodic 1/f^beta noise (size, size) normalised to [0, 1]."""
    white = rng.standard_normal((size, size))
    fy = np.fft.fftfreq(size)[:, None]
    fx = np.fft.rfftfreq(size)[None, :]
    f = np.sqrt(fx**2 + fy**2)
    f[0, 0] = 1.0
    spec = np.fft.rfft2(white) / f**beta
    spec[0, 0] = 0.0
    n = np.fft.irfft2(spec, s=(size, size))
    n -= n.min()
    return n / max(n.max(), 1e-12)


def _colors(rng: np.random.Generator, n: int) -> np.ndarray:
    """n random, fairly saturated linear RGB colours (n, 3)."""
    return rng.uniform(0.08, 0.9, size=(n, 3))


def make_tile(kind: TextureKind, size: int, rng: np.random.Generator) -> np.ndarray:
    """One tileable texture (size, size, 3) float32, linear RGB in [0, 1]."""
    c0, c1 = _colors(rng, 2)
    yy, xx = np.mgrid[0:size, 0:size]
    if kind == TextureKind.NOISE:
        m = _fractal_noise(rng, size, beta=rng.uniform(0.8, 1.2))
        m = np.clip((m - m.mean()) * 2.5 + 0.5, 0, 1)  # contrast stretch
        m2 = _fractal_noise(rng, size, beta=1.5)
        tile = c0 * m[..., None] + c1 * (1 - m[..., None])
        tile *= (0.6 + 0.8 * m2)[..., None]
    elif kind == TextureKind.CHECKER:
        cells = int(rng.choice([4, 8, 16]))
        c = size // cells
        m = ((xx // c + yy // c) % 2).astype(np.float64)
        tile = c0 * m[..., None] + c1 * (1 - m[..., None])
    elif kind == TextureKind.DOTS:
        cells = int(rng.choice([8, 16]))
        c = size / cells
        dx = (xx % c) - c / 2 + 0.5
        dy = (yy % c) - c / 2 + 0.5
        m = (dx**2 + dy**2 < (0.3 * c) ** 2).astype(np.float64)
        tile = c0 * m[..., None] + c1 * (1 - m[..., None])
    elif kind in (TextureKind.HSTRIPES, TextureKind.VSTRIPES):
        periods = int(rng.choice([8, 16, 32]))
        coord = yy if kind == TextureKind.HSTRIPES else xx
        m = 0.5 + 0.5 * np.sin(2 * np.pi * periods * coord / size)
        tile = c0 * m[..., None] + c1 * (1 - m[..., None])
    elif kind == TextureKind.FLAT:
        tile = np.broadcast_to(c0, (size, size, 3)).copy()
    else:  # pragma: no cover - StrEnum is closed
        raise ValueError(kind)
    return np.clip(tile, 0.0, 1.0).astype(np.float32)


def available_photos(photo_dir: str | Path = PHOTO_DIR) -> list[Path]:
    """The photographs of :data:`PHOTOS` present in ``photo_dir``."""
    return [Path(photo_dir) / n for n in PHOTOS if (Path(photo_dir) / n).is_file()]


def photo_tile(path: Path, size: int, rng: np.random.Generator, gamma: float = 2.2) -> np.ndarray:
    """A (size, size, 3) float32 linear-RGB tile from a photograph: a random square crop of
    at least half its shorter side, resized (area filter), decoded from sRGB-like gamma.
    The tile is not periodic: surfaces show it at a random offset per cell (see
    :func:`sample_atlas`), so its edges appear as seams, as edges do in real scenes."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"cannot read the photograph {path}")
    h, w = img.shape[:2]
    s = int(rng.uniform(0.5, 1.0) * min(h, w))
    y0, x0 = int(rng.integers(0, h - s + 1)), int(rng.integers(0, w - s + 1))
    crop = cv2.resize(img[y0 : y0 + s, x0 : x0 + s], (size, size), interpolation=cv2.INTER_AREA)
    rgb = crop[..., ::-1].astype(np.float32) / 255.0
    return np.clip(rgb**gamma, 0.0, 1.0).astype(np.float32)


def make_atlas(
    kinds: list[TextureKind], size: int, rng: np.random.Generator, photo_dir: str | Path = PHOTO_DIR
) -> np.ndarray:
    """Stack of tiles (K, size, size, 3) float32; ``size`` must be a power of two. PHOTO
    tiles use distinct photographs of ``photo_dir`` (as many as there are)."""
    if size & (size - 1):
        raise ValueError(f"texture size must be a power of two, got {size}")
    n_photo = sum(k == TextureKind.PHOTO for k in kinds)
    photos: list[Path] = []
    if n_photo:
        avail = available_photos(photo_dir)
        if not avail:
            from rigdata.errors import InputError

            raise InputError(
                "natural textures need the opencv-doc sample photographs (apt-get install opencv-doc; "
                "scripts/setup.sh does)",
                Path(photo_dir),
            )
        order = rng.permutation(len(avail))
        photos = [avail[order[i % len(avail)]] for i in range(n_photo)]
    it = iter(photos)
    return np.stack(
        [
            photo_tile(next(it), size, rng) if k == TextureKind.PHOTO else make_tile(k, size, rng)
            for k in kinds
        ]
    )


def _cell_hash(ix: np.ndarray, iy: np.ndarray, tile: np.ndarray) -> np.ndarray:
    """Deterministic 64-bit hash of integer texture cells (splitmix64 finaliser)."""
    with np.errstate(over="ignore"):
        h = (ix.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)) ^ (
            iy.astype(np.uint64) * np.uint64(0xC2B2AE3D27D4EB4F)
        )
        h ^= tile.astype(np.uint64) * np.uint64(0x165667B19E3779F9)
        h ^= h >> np.uint64(30)
        h *= np.uint64(0xBF58476D1CE4E5B9)
        h ^= h >> np.uint64(27)
        h *= np.uint64(0x94D049BB133111EB)
        h ^= h >> np.uint64(31)
    return h


def sample_atlas(
    atlas: np.ndarray, tile: np.ndarray, uv: np.ndarray, aperiodic: np.ndarray | None = None
) -> np.ndarray:
    """Bilinear, wrapping lookup.

    atlas (K, T, T, 3); tile (N,) int tile index; uv (N, 2) texture coordinates
    in tile units (1.0 = one tile; values wrap). ``aperiodic`` (K,) bool: for those
    tiles each unit cell of texture space shows the tile at its own pseudo-random
    offset, so a large surface does not repeat one pattern exactly. (An exactly
    periodic background makes SIFT matches to the neighbouring copy consistent with
    the epipolar geometry of a near-parallel rig: 11 % of the inlier matches of one
    simulated capture were such ghosts.) Returns (N, 3) float32.
    """
    K, T = atlas.shape[0], atlas.shape[1]
    flat = atlas.reshape(K * T * T, 3)
    u = uv[:, 0].astype(np.float64)
    v = uv[:, 1].astype(np.float64)
    if aperiodic is not None and np.any(aperiodic):
        sel = np.asarray(aperiodic, bool)[tile]
        cu, cv = np.floor(u[sel]), np.floor(v[sel])
        h = _cell_hash(cu.astype(np.int64), cv.astype(np.int64), tile[sel])
        ou = (h & np.uint64(0xFFFF)).astype(np.float64) / 65536.0
        ov = ((h >> np.uint64(16)) & np.uint64(0xFFFF)).astype(np.float64) / 65536.0
        # a sample keeps its cell (the bilinear neighbours wrap within the shifted tile)
        u[sel] = (u[sel] - cu) + ou
        v[sel] = (v[sel] - cv) + ov
    x = (u * T - 0.5).astype(np.float32)
    y = (v * T - 0.5).astype(np.float32)
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = (x - x0)[:, None]
    fy = (y - y0)[:, None]
    x0 = x0.astype(np.int64) & (T - 1)
    y0 = y0.astype(np.int64) & (T - 1)
    x1 = (x0 + 1) & (T - 1)
    y1 = (y0 + 1) & (T - 1)
    base = tile.astype(np.int64) * (T * T)
    r0 = base + y0 * T
    r1 = base + y1 * T
    top = flat[r0 + x0] * (1 - fx) + flat[r0 + x1] * fx
    bot = flat[r1 + x0] * (1 - fx) + flat[r1 + x1] * fx
    return top * (1 - fy) + bot * fy
