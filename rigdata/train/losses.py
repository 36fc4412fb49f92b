"""Weighted Huber loss (paper section 4.4) and the four-term total."""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["weighted_huber", "total_loss"]


def weighted_huber(
    pred: torch.Tensor, gt: torch.Tensor, conf: torch.Tensor, delta: float = 1.0
) -> torch.Tensor:
    """sum_p H(pred - gt, delta) C(p) / sum_p C(p), per batch then averaged; (B, 1, H, W) inputs."""
    h = F.huber_loss(pred, gt, reduction="none", delta=delta)
    num = (h * conf).flatten(1).sum(1)
    den = conf.flatten(1).sum(1).clamp_min(1e-6)
    return (num / den).mean()


def total_loss(
    out: dict, gt: torch.Tensor, conf: torch.Tensor, lambdas: dict[str, float], delta: float = 1.0
) -> tuple[torch.Tensor, dict[str, float]]:
    """L_total = l_DP L(alpha + beta D_DP) + l_DC L(D_DC) + l_unref L(D_unref) + l_ref L(D_ref).

    ``out`` from :class:`~rigdata.train.model.Du2Net`; terms whose output is None (dc-only
    has no DP term) are left out. Returns the total and each term's value.
    """
    terms = {"dp": out.get("dp_fit"), "dc": out["dc"], "unref": out["unref"], "ref": out["ref"]}
    total = torch.zeros((), device=gt.device)
    parts = {}
    for k, pred in terms.items():
        if pred is None:
            continue
        term = weighted_huber(pred, gt, conf, delta)
        parts[k] = float(term.detach())
        total = total + lambdas[k] * term
    parts["total"] = float(total.detach())
    return total, parts
