"""The training objective of paper Sec. 3.2, Eq. 3, and its ablations.

``log_l1``: mean over valid pixels of ``log(|target - pred| + 1)`` (the paper's);
``l1``: mean of ``|target - pred|`` (Table 4's first row).
"""

from __future__ import annotations

from typing import Literal

import torch

LossKind = Literal["log_l1", "l1"]
LOSSES = ("log_l1", "l1")


def masked_loss(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, kind: LossKind = "log_l1") -> torch.Tensor:
    """Mean loss over valid pixels.

    Args:
        pred: ``(B, H, W)`` prediction (carries the gradient).
        target: ``(B, H, W)`` target.
        valid: ``(B, H, W)`` bool; pixels to count.
        kind: ``log_l1`` or ``l1``.

    Returns:
        A scalar; 0 (still attached to `pred`) when no pixel is valid.

    >>> p, t = torch.zeros(1, 1, 2), torch.tensor([[[0.0, 1.0]]])
    >>> round(masked_loss(p, t, torch.ones(1, 1, 2, dtype=torch.bool)).item(), 4)  # log(2) / 2
    0.3466
    """
    if kind not in LOSSES:
        raise ValueError(f"loss={kind!r} is not a loss; use one of {list(LOSSES)}")
    if pred.shape != target.shape or valid.shape != pred.shape:
        raise ValueError(f"pred {tuple(pred.shape)}, target {tuple(target.shape)} and valid {tuple(valid.shape)} must match")
    diff = (target - pred).abs()
    per_pixel = torch.log1p(diff) if kind == "log_l1" else diff
    weight = valid.to(per_pixel.dtype)
    return (per_pixel * weight).sum() / weight.sum().clamp_min(1.0)
