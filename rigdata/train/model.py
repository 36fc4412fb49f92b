"""Du²Net (Zhang et al., ECCV 2020, section 4) in PyTorch.

Inputs (batch B): the rectified left (tele) and right (wide) RGB images ``I_l, I_r``
(B, 3, H, W) in 0..1, the right camera's unwarped dual-pixel halves ``dp`` (B, 2, h, w)
(normalised, see :mod:`rigdata.train.data`), and ``W_r`` in dual-pixel pixel coordinates
(B, H, W, 2) (x, y). Disparities are in rectified pixels, positive,
``x_left = x_right + d`` (DESIGN.md), for the right view.

What the paper states, and how it is built here:

* **DC cost volume** at 1/8: three stride-2 3x3 convolutions (32 channels, leaky ReLU),
  six residual blocks; the left features are warped to the right for d in [0, 16]
  (1/8 pixels, i.e. 0..128 px) and the cost is the l1 distance, here the *mean* over the
  32 channels (the paper says l1; the mean keeps the softmax temperature meaningful).
* **DP implicit cost volume**: the two DP images concatenated, a 2D network of six residual
  blocks (32 channels, leaky ReLU), and a final convolution with N_d = 17 channels, the
  hypotheses -4..4 DP pixels in steps of 0.5.
* **Confidence volumes** = softmax(-cost / t), t = 0.5; disparities by soft-argmax.
* **Affine fit** alpha, beta of D_DC ~ alpha + beta * D_DP by Tikhonov-regularised least
  squares (gamma = 0.1), closed form, differentiable (:func:`affine_fit`).
* **DP volume warp**: C_DP sampled at (W_r^x, W_r^y, (z - alpha) / beta), trilinear with
  zero padding (:func:`warp_dp_volume`), z the DC hypotheses in pixels.
* **Fusion**: the DC and warped DP confidence volumes stacked as two channels, three 3D
  convolutions (leaky ReLU between), softmax over disparity, soft-argmax -> D_unref.
* **Refinement**: DP features extracted from the unwarped DP images and warped by W_r
  *after* extraction, concatenated with RGB features of I_r and D_unref, six residual
  blocks to a residual R; D_ref = D_unref + R.

Where the paper is silent (its architecture figure is not in our copy), rigdata chooses:

* leaky ReLU slope 0.2; no normalisation layers (batch 1);
* residual blocks: two 3x3 convolutions, identity skip, leaky ReLU after the sum;
* the DP cost branch first reduces the DP images with two stride-2 convolutions (1/4 of
  the DP resolution, about the 1/8 rectified grid's sampling at the paper's sizes),
  then six residual blocks at 32 channels, then the 17-channel convolution;
* a convolution's output pixel i sits at input coordinate stride * i (3x3 kernels,
  padding 1), so a 1/s-resolution map is sampled at source coordinate x / s;
* out-of-view DC hypotheses (x + d beyond the left image) use the left features'
  edge value (replicate padding);
* the fusion network: 3D convolutions 2->16->16->1 channels, 3x3x3;
* refinement features: 16 channels from the RGB image (one 3x3 convolution) and 16 from
  the DP images (two 3x3 convolutions, the first stride 2), the fused input reduced to 32
  channels, residual blocks with dilations 1, 2, 4, 8, 1, 1 (as in StereoNet), a final 3x3
  convolution to R;
* D_DP (DP pixels, on the DP grid) is sampled at W_r onto the 1/8 rectified grid before
  the affine fit; the fit uses every pixel of the image, unweighted, per sample.

Two options, off by default (the paper's model), for data that is not the paper's
(issue 28: on the `small` preset, disparities are 0..42 px, so 11 of the 17 DC hypotheses
lie beyond any pixel; measured there, the DC softmax stays flat -- the largest probability a
median 0.15 after 420 steps -- and its soft-argmax sits at 35 px where the truth is 2 px):

* ``max_disp``: the DC hypotheses, d = 0..max_disp at 1/8 (:func:`hypotheses` of a range
  in pixels; the trainer can take it from the training split's ``disparity_px``);
* ``learn_temperature``: t of the DC and DP confidence volumes learnt (as log t, from the
  paper's 0.5), as a learnt softmax temperature sharpens a soft-argmax (Hinton et al. 2015's
  temperature; a learnt scale on a cost volume's logits, e.g. Kendall et al. 2017's
  soft-argmin with a learnt cost scale).
* ``dc_cost``: ``"l1"`` (the paper's) or ``"cosine"``: ``COSINE_SCALE * (1 - cos)`` of the
  two feature vectors, each scaled to unit length first (the cosine similarity of MC-CNN-fast,
  Zbontar & LeCun 2016; DispNetC's correlation layer, Mayer et al. 2016, on normalised
  features). Its logits stay in a fixed range (0..2 COSINE_SCALE / t) whatever the features'
  magnitude, so the softmax can neither start flat nor saturate. Measured on `small`
  captures (issue 28; README, "Training that learns stereo on a CPU"): with ``l1`` the DC
  branch learns nothing in 1500 steps (its validation MAE 11-12 px against the one-constant
  floor's 4.7) and the whole model stays at the floor; with ``cosine`` the DC estimate is at
  3.6 px and the model at 2.8 px after 1250 steps.
* ``detach_fit``: the affine fit of D_DP to D_DC takes D_DC as a constant (no gradient flows
  from the fit, the DP term and the warped DP volume into the DC branch). The fit is a
  least-squares alignment of two estimates; its gradient reaches every DC pixel through the
  same two numbers alpha, beta, a coherent push of the whole DC map that, measured (issue 28,
  truth labels, cosine cost, 1000 steps), kept the DC estimate at 10.8 px validation MAE where
  the dc-only model's reached 3.6; detached, 5.0 px.

Variants (the structure of the paper's Table 1): ``du2net`` (DC+DP volume, RGB+DP
refinement), ``dc-only`` (the DC volume alone, RGB refinement: a StereoNet-like baseline,
no dual pixels anywhere), ``rgb-refine`` (DC+DP volume, refinement with RGB only).
"""

from __future__ import annotations

from enum import StrEnum

import torch
import torch.nn as nn
import torch.nn.functional as F

__all__ = [
    "Variant",
    "Du2Net",
    "affine_fit",
    "warp_dp_volume",
    "soft_argmax",
    "confidence_volume",
    "sample_at",
    "DC_COSTS",
]

SLOPE = 0.2


class Variant(StrEnum):
    DU2NET = "du2net"
    DC_ONLY = "dc-only"
    RGB_REFINE = "rgb-refine"


def _act(x: torch.Tensor) -> torch.Tensor:
    return F.leaky_relu(x, SLOPE)


class ResBlock(nn.Module):
    def __init__(self, ch: int, dilation: int = 1):
        super().__init__()
        self.c1 = nn.Conv2d(ch, ch, 3, padding=dilation, dilation=dilation)
        self.c2 = nn.Conv2d(ch, ch, 3, padding=dilation, dilation=dilation)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return _act(x + self.c2(_act(self.c1(x))))


def confidence_volume(cost: torch.Tensor, t: float = 0.5, dim: int = 1) -> torch.Tensor:
    """softmax(-cost / t) along ``dim`` (the disparity axis)."""
    return torch.softmax(-cost / t, dim=dim)


def soft_argmax(conf: torch.Tensor, values: torch.Tensor, dim: int = 1) -> torch.Tensor:
    """Sum of ``values`` (the hypotheses, 1D) weighted by ``conf`` along ``dim``; the dim is removed."""
    shape = [1] * conf.dim()
    shape[dim] = -1
    return (conf * values.view(shape).to(conf)).sum(dim)


def affine_fit(
    d_dp: torch.Tensor, d_dc: torch.Tensor, gamma: float = 0.1
) -> tuple[torch.Tensor, torch.Tensor]:
    """alpha, beta (B,) minimising ||alpha + beta d_dp - d_dc||^2 + gamma (beta - 1)^2 + gamma alpha^2.

    ``d_dp``, ``d_dc``: (B, ...) on the same pixels. The normal equations
    [[n + g, Sd], [Sd, Sdd + g]] [alpha, beta] = [Sy, Sdy + g] are solved in closed form.
    """
    B = d_dp.shape[0]
    x = d_dp.reshape(B, -1)
    y = d_dc.reshape(B, -1)
    n = torch.full((B,), float(x.shape[1]), dtype=x.dtype, device=x.device)
    sd, sdd, sy, sdy = x.sum(1), (x * x).sum(1), y.sum(1), (x * y).sum(1)
    a11, a12, a22 = n + gamma, sd, sdd + gamma
    b1, b2 = sy, sdy + gamma
    det = a11 * a22 - a12 * a12
    alpha = (a22 * b1 - a12 * b2) / det
    beta = (a11 * b2 - a12 * b1) / det
    return alpha, beta


def _normalise(coord: torch.Tensor, size: int) -> torch.Tensor:
    """Pixel coordinate (centres at integers) -> grid_sample's [-1, 1] with align_corners=True."""
    return 2 * coord / max(size - 1, 1) - 1


def sample_at(img: torch.Tensor, xy: torch.Tensor, mode: str = "bilinear") -> torch.Tensor:
    """Sample ``img`` (B, C, h, w) at pixel coords ``xy`` (B, H, W, 2) (x, y); zeros outside."""
    h, w = img.shape[-2:]
    grid = torch.stack([_normalise(xy[..., 0], w), _normalise(xy[..., 1], h)], -1)
    return F.grid_sample(img, grid.to(img), mode=mode, padding_mode="zeros", align_corners=True)


def upsample(d: torch.Tensor, stride: int, H: int, W: int) -> torch.Tensor:
    """(B, 1, h, w) map whose pixel i sits at full-res coordinate stride * i -> (B, 1, H, W)."""
    ys, xs = torch.meshgrid(
        torch.arange(H, device=d.device, dtype=d.dtype),
        torch.arange(W, device=d.device, dtype=d.dtype),
        indexing="ij",
    )
    xy = torch.stack([xs / stride, ys / stride], -1).expand(d.shape[0], H, W, 2)
    h, w = d.shape[-2:]
    xy = torch.stack([xy[..., 0].clamp(0, w - 1), xy[..., 1].clamp(0, h - 1)], -1)  # edge-extend
    return sample_at(d, xy)


def warp_dp_volume(
    conf_dp: torch.Tensor,
    xy: torch.Tensor,
    z: torch.Tensor,
    alpha: torch.Tensor,
    beta: torch.Tensor,
    dp_values: torch.Tensor,
) -> torch.Tensor:
    """C_DP(W_r^x, W_r^y, (z - alpha) / beta): the DP confidence volume in the DC space.

    conf_dp (B, N_dp, h, w): DP confidence over ``dp_values`` (N_dp,) (uniformly spaced);
    xy (B, H, W, 2): for each output pixel, its position on the DP volume's grid (pixels);
    z (N_z,): the DC hypotheses; alpha, beta (B,). Trilinear, zero padding.
    Returns (B, N_z, H, W).
    """
    B, n_dp, h, w = conf_dp.shape
    H, W = xy.shape[1:3]
    step = (dp_values[-1] - dp_values[0]) / (n_dp - 1)
    dp = (z.view(1, -1) - alpha.view(-1, 1)) / beta.view(-1, 1)  # (B, N_z) DP disparity of each z
    idx = (dp - dp_values[0]) / step
    zn = _normalise(idx, n_dp)  # (B, N_z)
    gx = _normalise(xy[..., 0], w)
    gy = _normalise(xy[..., 1], h)
    nz = z.numel()
    grid = torch.stack(
        [
            gx[:, None].expand(B, nz, H, W),
            gy[:, None].expand(B, nz, H, W),
            zn[:, :, None, None].expand(B, nz, H, W),
        ],
        -1,
    )
    out = F.grid_sample(
        conf_dp[:, None],
        grid.to(conf_dp),
        mode="bilinear",
        padding_mode="zeros",
        align_corners=True,
    )
    return out[:, 0]


class DCFeatures(nn.Module):
    def __init__(self, ch: int = 32):
        super().__init__()
        self.down = nn.ModuleList(
            [nn.Conv2d(3 if i == 0 else ch, ch, 3, stride=2, padding=1) for i in range(3)]
        )
        self.res = nn.Sequential(*[ResBlock(ch) for _ in range(6)])
        self.out = nn.Conv2d(ch, ch, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for c in self.down:
            x = _act(c(x))
        return self.out(self.res(x))


def dc_cost(f_l: torch.Tensor, f_r: torch.Tensor, max_disp: int = 16) -> torch.Tensor:
    """l1 (channel-mean) cost (B, max_disp + 1, h, w) of right pixel x against left pixel x + d."""
    w = f_r.shape[-1]
    padded = F.pad(f_l, (0, max_disp, 0, 0), mode="replicate")
    return torch.stack(
        [(f_r - padded[..., d : d + w]).abs().mean(1) for d in range(max_disp + 1)], 1
    )


#: the cosine cost's range: 0 (the same direction) .. 2 * COSINE_SCALE (opposite); with the
#: paper's t = 0.5 the logits span 0..20, a softmax that can be sharp but is never one-hot at
#: initialisation
COSINE_SCALE = 5.0


def dc_cost_cosine(f_l: torch.Tensor, f_r: torch.Tensor, max_disp: int = 16) -> torch.Tensor:
    """``COSINE_SCALE * (1 - cos)`` cost (B, max_disp + 1, h, w) of right pixel x against left
    pixel x + d, the features (B, C, h, w) scaled to unit length over C first (a zero vector
    stays zero: cost COSINE_SCALE)."""
    w = f_r.shape[-1]
    fl = F.normalize(f_l, dim=1)
    fr = F.normalize(f_r, dim=1)
    padded = F.pad(fl, (0, max_disp, 0, 0), mode="replicate")
    return torch.stack(
        [COSINE_SCALE * (1 - (fr * padded[..., d : d + w]).sum(1)) for d in range(max_disp + 1)],
        1,
    )


#: the DC cost volume's matching cost: the paper's l1, or the cosine of normalised features
DC_COSTS = {"l1": dc_cost, "cosine": dc_cost_cosine}


class DPCost(nn.Module):
    """The implicit DP cost volume: (B, 2, h, w) -> (B, N_d, ceil(h/4), ceil(w/4))."""

    def __init__(self, ch: int = 32, n_d: int = 17):
        super().__init__()
        self.down = nn.ModuleList(
            [nn.Conv2d(2 if i == 0 else ch, ch, 3, stride=2, padding=1) for i in range(2)]
        )
        self.res = nn.Sequential(*[ResBlock(ch) for _ in range(6)])
        self.out = nn.Conv2d(ch, n_d, 3, padding=1)
        self.stride = 4

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for c in self.down:
            x = _act(c(x))
        return self.out(self.res(x))


class DPFeatures(nn.Module):
    """DP features for refinement, at 1/2 of the DP resolution."""

    def __init__(self, ch: int = 16):
        super().__init__()
        self.c1 = nn.Conv2d(2, ch, 3, stride=2, padding=1)
        self.c2 = nn.Conv2d(ch, ch, 3, padding=1)
        self.stride = 2

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return _act(self.c2(_act(self.c1(x))))


class Fusion(nn.Module):
    def __init__(self, in_ch: int, ch: int = 16):
        super().__init__()
        self.c1 = nn.Conv3d(in_ch, ch, 3, padding=1)
        self.c2 = nn.Conv3d(ch, ch, 3, padding=1)
        self.c3 = nn.Conv3d(ch, 1, 3, padding=1)

    def forward(self, v: torch.Tensor) -> torch.Tensor:
        """(B, C, D, h, w) volumes -> fused confidence (B, D, h, w), softmax over D."""
        x = self.c3(_act(self.c2(_act(self.c1(v)))))[:, 0]
        return torch.softmax(x, dim=1)


class Refinement(nn.Module):
    def __init__(self, use_dp: bool, ch: int = 32, feat: int = 16):
        super().__init__()
        self.use_dp = use_dp
        self.rgb = nn.Conv2d(3, feat, 3, padding=1)
        self.dp = DPFeatures(feat) if use_dp else None
        self.inp = nn.Conv2d(feat * (2 if use_dp else 1) + 1, ch, 3, padding=1)
        self.res = nn.Sequential(*[ResBlock(ch, d) for d in (1, 2, 4, 8, 1, 1)])
        self.out = nn.Conv2d(ch, 1, 3, padding=1)

    def forward(
        self,
        d_unref: torch.Tensor,
        right: torch.Tensor,
        dp: torch.Tensor | None,
        w_r: torch.Tensor | None,
    ) -> torch.Tensor:
        feats = [_act(self.rgb(right))]
        if self.use_dp:
            f = self.dp(dp)
            feats.append(sample_at(f, w_r / self.dp.stride))  # warped *after* extraction
        x = _act(self.inp(torch.cat(feats + [d_unref], 1)))
        return self.out(self.res(x))


def hypotheses(max_disparity_px: float, stride: int = 8) -> int:
    """The DC volume's ``max_disp`` (hypotheses 0..max_disp at 1/stride) that covers
    ``max_disparity_px`` full-resolution pixels."""
    import math

    return max(1, min(64, math.ceil(float(max_disparity_px) / stride)))


class Du2Net(nn.Module):
    """See the module docstring. ``forward`` returns a dict of full-resolution disparities
    (B, 1, H, W): ``dc``, ``dp_fit`` (None for dc-only), ``unref``, ``ref``; and
    ``alpha``, ``beta`` (B,) (None for dc-only)."""

    def __init__(
        self,
        variant: Variant | str = Variant.DU2NET,
        max_disp: int = 16,
        n_dp: int = 17,
        dp_range: float = 4.0,
        t: float = 0.5,
        gamma: float = 0.1,
        learn_temperature: bool = False,
        dc_cost: str = "l1",
        detach_fit: bool = False,
    ):
        super().__init__()
        self.variant = Variant(variant)
        if dc_cost not in DC_COSTS:
            raise ValueError(f"dc_cost {dc_cost!r}: must be one of {', '.join(DC_COSTS)}")
        self.dc_cost = str(dc_cost)
        self.detach_fit = bool(detach_fit)
        if not 1 <= int(max_disp) <= 64:
            raise ValueError(f"max_disp {max_disp}: must be 1..64 hypotheses of 8 px")
        self.max_disp, self.t, self.gamma = int(max_disp), t, gamma
        self.learn_temperature = bool(learn_temperature)
        if self.learn_temperature:  # log t of the DC and DP volumes, starting at the paper's t
            import math

            self.log_t = nn.Parameter(torch.full((2,), math.log(t)))
        self.stride = 8
        self.register_buffer(
            "z", torch.arange(max_disp + 1, dtype=torch.float32) * self.stride, persistent=False
        )
        self.register_buffer(
            "dp_values", torch.linspace(-dp_range, dp_range, n_dp), persistent=False
        )
        self.features = DCFeatures()
        self.use_dp_volume = self.variant != Variant.DC_ONLY
        self.dp_cost = DPCost(n_d=n_dp) if self.use_dp_volume else None
        self.fusion = Fusion(2 if self.use_dp_volume else 1)
        self.refine = Refinement(use_dp=self.variant == Variant.DU2NET)

    @property
    def inputs(self) -> tuple[str, ...]:
        """The batch entries this model reads: ``left``, ``right`` (B, 3, H, W) and, when a
        dual-pixel branch is used, ``dp`` (B, 2, h, w) and ``w_r`` (B, H, W, 2)."""
        return ("left", "right") + (
            ("dp", "w_r") if self.use_dp_volume or self.refine.use_dp else ()
        )

    def forward(self, batch: dict) -> dict:
        """The prediction for a batch dict (as :mod:`rigdata.train.data` gives it): the model takes
        the entries it declares in :attr:`inputs` and moves them to its own device; callers need
        not know which."""
        missing = [k for k in self.inputs if batch.get(k) is None]
        if missing:
            raise ValueError(
                f"the batch lacks {missing}: a {self.variant} model reads {list(self.inputs)}"
            )
        dev = self.z.device
        x = {k: batch[k].to(dev, non_blocking=True) for k in self.inputs}
        return self._forward(x["left"], x["right"], x.get("dp"), x.get("w_r"))

    def _forward(
        self,
        left: torch.Tensor,
        right: torch.Tensor,
        dp: torch.Tensor | None,
        w_r: torch.Tensor | None,
    ) -> dict:
        B, _, H, W = right.shape
        if H % self.stride or W % self.stride:
            raise ValueError(f"image size {W}x{H} must be a multiple of {self.stride}")
        f_l, f_r = self.features(left), self.features(right)
        t_dc, t_dp = self.log_t.exp() if self.learn_temperature else (self.t, self.t)
        cost = DC_COSTS[self.dc_cost](f_l, f_r, self.max_disp)
        conf_dc = confidence_volume(cost, t_dc)  # (B, D+1, h8, w8)
        d_dc = soft_argmax(conf_dc, self.z)[:, None]  # full-res px, on the 1/8 grid
        out = {"alpha": None, "beta": None, "dp_fit": None}
        vols = [conf_dc]
        if self.use_dp_volume:
            conf_dp = confidence_volume(self.dp_cost(dp), t_dp)  # (B, 17, h4, w4)
            d_dp = soft_argmax(conf_dp, self.dp_values)[:, None]  # DP px on the DP grid
            # on the DP volume's grid
            xy8 = w_r[:, :: self.stride, :: self.stride] / self.dp_cost.stride
            d_dp8 = sample_at(d_dp, xy8)
            alpha, beta = affine_fit(d_dp8, d_dc.detach() if self.detach_fit else d_dc, self.gamma)
            vols.append(warp_dp_volume(conf_dp, xy8, self.z, alpha, beta, self.dp_values))
            out["alpha"], out["beta"] = alpha, beta
            out["dp_fit"] = upsample(
                alpha.view(-1, 1, 1, 1) + beta.view(-1, 1, 1, 1) * d_dp8, self.stride, H, W
            )
        fused = self.fusion(torch.stack(vols, 1))
        d_unref8 = soft_argmax(fused, self.z)[:, None]
        d_unref = upsample(d_unref8, self.stride, H, W)
        r = self.refine(
            d_unref, right, dp if self.refine.use_dp else None, w_r if self.refine.use_dp else None
        )
        out |= {"dc": upsample(d_dc, self.stride, H, W), "unref": d_unref, "ref": d_unref + r}
        return out
