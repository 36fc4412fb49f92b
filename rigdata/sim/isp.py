"""Per-phone image processing for ``rigdata simulate --realism`` (issue 26, first part).

The clean simulator gives every phone the same colours and a plain gamma. Real phones each run
their own ISP: white balance and exposure chosen per phone, a tone curve, sharpening, and JPEG;
their telephoto lenses are softer and every lens darkens towards the corners. Each effect here
is switchable on its own (:data:`EFFECTS`), drawn per phone from its own seeded stream, and
recorded in ``truth/optics.json``; the geometry, the scene and the truth are untouched, so a
realistic capture and the clean one of the same seed differ only in their images.

Order, as in a camera: lens (vignetting, the tele's softness) on linear light; exposure and
white-balance gains; sensor noise (the simulator's own); the tone curve; sharpening on the
display-referred image; JPEG.

Ranges (per phone unless noted), chosen to span what phone pairs show in practice:

- ``white_balance``: R and B gains in [0.8, 1.25] (G = 1);
- ``exposure``: up to +-1 stop around the clean exposure;
- ``tone``: a filmic S-curve of contrast in [0.7, 1.3] around the display gamma 2.2;
- ``sharpen``: an unsharp mask, radius 1 px, amount in [0.2, 1.0];
- ``tele_soft``: a Gaussian blur of the tele (sigma 0.4-0.9 px), per camera;
- ``vignette``: ``1 - v r^2`` with ``v`` in [0.2, 0.45], ``r`` = distance to the centre over
  the half diagonal, per camera;
- ``jpeg``: a round trip through JPEG at quality 80-95 (the images stay PNG, the contract's).

Layer: ``sim``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np

__all__ = [
    "ALL_EFFECTS",
    "EFFECTS",
    "GROUPS",
    "SCENE_EFFECTS",
    "PhoneISP",
    "apply",
    "draw",
    "parse_realism",
]

EFFECTS = ("white_balance", "exposure", "tone", "sharpen", "tele_soft", "vignette", "jpeg")
#: effects on the scene, not the image: a moving object + trigger offsets (rigdata.sim.motion),
#: glossy surfaces (rigdata.sim.materials), motion blur of the moving object within each
#: phone's exposure (rigdata.sim.motion; needs motion), a mirror-like object (rigdata.sim.materials),
#: rolling-shutter readout under handheld shake (rigdata.sim.shutter), a thin-glass object
#: (rigdata.sim.materials)
SCENE_EFFECTS = ("motion", "specular", "blur", "mirror", "rolling", "transparent")
ALL_EFFECTS = EFFECTS + SCENE_EFFECTS
#: names that stand for several effects; ``phone``: every effect implemented so far
GROUPS = {"isp": EFFECTS, "phone": ALL_EFFECTS}


def parse_realism(spec: str | None) -> tuple[str, ...]:
    """``--realism`` (``none``, an effect, a group, or a comma list of them) -> the effects,
    in :data:`EFFECTS` order. Raises ValueError naming an unknown one."""
    if spec is None or spec.strip() in ("", "none"):
        return ()
    out: set[str] = set()
    for name in (s.strip() for s in spec.split(",")):
        if name in GROUPS:
            out.update(GROUPS[name])
        elif name in ALL_EFFECTS:
            out.add(name)
        else:
            raise ValueError(
                f"unknown realism effect {name!r}: choose from none, {', '.join(GROUPS)}, "
                + ", ".join(ALL_EFFECTS)
            )
    return tuple(e for e in ALL_EFFECTS if e in out)


@dataclass(frozen=True)
class PhoneISP:
    """One phone's ISP (``wb`` R, G, B gains; ``exposure`` a linear factor; ``contrast`` of the
    tone curve; ``sharpen`` the unsharp-mask amount; ``jpeg_quality``) and its two lenses'
    ``vignette`` and the tele's ``tele_sigma_px``."""

    wb: tuple[float, float, float]
    exposure: float
    contrast: float
    sharpen: float
    jpeg_quality: int
    vignette: dict[str, float]
    tele_sigma_px: float

    def to_json(self) -> dict:
        return asdict(self)


def draw(rng: np.random.Generator, phones: list[str]) -> dict[str, PhoneISP]:
    """Every phone's ISP from ``rng`` (all parameters drawn whether or not their effect is on,
    so that switching one effect never changes the others)."""
    out = {}
    for p in phones:
        wb = (float(rng.uniform(0.8, 1.25)), 1.0, float(rng.uniform(0.8, 1.25)))
        out[p] = PhoneISP(
            wb=wb,
            exposure=float(2.0 ** rng.uniform(-1, 1)),
            contrast=float(rng.uniform(0.7, 1.3)),
            sharpen=float(rng.uniform(0.2, 1.0)),
            jpeg_quality=int(rng.integers(80, 96)),
            vignette={r: float(rng.uniform(0.2, 0.45)) for r in ("wide", "tele")},
            tele_sigma_px=float(rng.uniform(0.4, 0.9)),
        )
    return out


def _vignette(h: int, w: int, v: float) -> np.ndarray:
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = ((x - (w - 1) / 2) ** 2 + (y - (h - 1) / 2) ** 2) / (
        ((w - 1) / 2) ** 2 + ((h - 1) / 2) ** 2
    )
    return (1 - v * r2).astype(np.float32)


def _tone(x: np.ndarray, contrast: float, gamma: float) -> np.ndarray:
    """Display gamma, then an S-curve around mid-grey of slope ``contrast`` there (a
    logistic in log-contrast, normalised to map 0 -> 0 and 1 -> 1)."""
    y = np.clip(x, 0, 1) ** (1 / gamma)
    if abs(contrast - 1) < 1e-6:
        return y
    k = 4 * contrast  # the logistic's slope at 0.5 is k / 4

    def s(t):
        return 1 / (1 + np.exp(-k * (t - 0.5)))

    lo, hi = s(0.0), s(1.0)
    return (s(y) - lo) / (hi - lo)


def apply(
    lin: np.ndarray,
    role: str,
    isp: PhoneISP,
    effects: tuple[str, ...],
    gain: np.ndarray,
    gamma: float,
    noisy,
) -> np.ndarray:
    """One view's linear render ``lin`` (H, W, 3) float32 through the phone's ISP ->
    (H, W, 3) uint8 RGB. ``gain`` (3,) the clean simulator's exposure x white balance (kept:
    the effects act on top of it); ``noisy(x)`` adds the sensor noise; ``role`` wide or tele."""
    x = lin.astype(np.float32)
    if "tele_soft" in effects and role == "tele":
        x = cv2.GaussianBlur(x, (0, 0), isp.tele_sigma_px)
    if "vignette" in effects:
        x = x * _vignette(*x.shape[:2], isp.vignette[role])[..., None]
    g = np.asarray(gain, np.float32).copy()
    if "white_balance" in effects:
        g = g * np.asarray(isp.wb, np.float32)
    if "exposure" in effects:
        g = g * np.float32(isp.exposure)
    x = noisy(x * g[None, None, :])
    y = _tone(x, isp.contrast if "tone" in effects else 1.0, gamma)
    if "sharpen" in effects:
        blur = cv2.GaussianBlur(y.astype(np.float32), (0, 0), 1.0)
        y = y + isp.sharpen * (y - blur)
    img = np.round(np.clip(y, 0, 1) * 255).astype(np.uint8)
    if "jpeg" in effects:
        ok, buf = cv2.imencode(
            ".jpg", img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(isp.jpeg_quality)]
        )
        img = cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1].copy()
    return img
