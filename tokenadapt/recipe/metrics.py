"""Depth metrics (Eigen et al.): AbsRel, RMSE and the threshold accuracies delta1..3.

All functions take depth in metres after alignment (see :mod:`tokenadapt.recipe.align`) and a
boolean mask of the pixels to score; :mod:`tokenadapt.recipe.score` applies them over the image and
per angle bin under the evaluation protocol. These are the package's canonical definitions:

* ``abs_rel = mean(|d - d*| / d*)``
* ``rmse = sqrt(mean((d - d*)^2))``
* ``delta_k = mean(max(d / d*, d* / d) < 1.25^k)`` for k = 1, 2, 3

>>> import torch
>>> gt = torch.tensor([[1.0, 2.0], [4.0, 0.0]])      # 0 = no ground truth
>>> pred = torch.tensor([[1.0, 2.4], [4.0, 9.0]])
>>> m = depth_metrics(pred, gt, valid_mask(gt))
>>> round(m["abs_rel"], 4), round(m["rmse"], 4), m["delta1"], m["valid_pixels"]
(0.0667, 0.2309, 1.0, 3)
"""

from __future__ import annotations

import math

import torch

__all__ = ["METRIC_NAMES", "batch_metrics", "depth_metrics", "mean_metrics", "valid_mask"]

METRIC_NAMES: tuple[str, ...] = ("abs_rel", "rmse", "delta1", "delta2", "delta3")
LOWER_IS_BETTER = {"abs_rel": True, "rmse": True, "delta1": False, "delta2": False, "delta3": False}


def valid_mask(
    gt: torch.Tensor,
    mask: torch.Tensor | None = None,
    *,
    min_depth: float = 1e-3,
    max_depth: float | None = None,
) -> torch.Tensor:
    """Pixels with usable ground truth: finite, ``> min_depth``, ``<= max_depth``, inside ``mask``.

    Args:
        gt: ground-truth depth ``(..., H, W)``; 0, negative or non-finite mean "no measurement".
        mask: optional boolean ``(..., H, W)``; ``False`` excludes a pixel.
        min_depth: smallest depth (metres) counted.
        max_depth: largest depth counted; ``None`` for no limit.

    Returns:
        Boolean tensor of ``gt``'s shape.
    """
    valid = torch.isfinite(gt) & (gt > min_depth)
    if max_depth is not None:
        valid &= gt <= max_depth
    if mask is not None:
        if mask.shape != gt.shape:
            raise ValueError(f"mask has shape {tuple(mask.shape)}, expected the ground truth's {tuple(gt.shape)}")
        valid &= mask.bool()
    return valid


def depth_metrics(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor) -> dict[str, float]:
    """The metrics of one image over its valid pixels.

    Args:
        pred: predicted depth ``(H, W)`` in metres (already aligned).
        gt: ground-truth depth ``(H, W)``.
        valid: boolean ``(H, W)``, the pixels to score.

    Returns:
        ``{"abs_rel", "rmse", "delta1", "delta2", "delta3": float, "valid_pixels": int}``; the
        metrics are NaN when no pixel is valid.
    """
    if pred.shape != gt.shape or valid.shape != gt.shape:
        raise ValueError(
            f"pred {tuple(pred.shape)}, gt {tuple(gt.shape)} and valid {tuple(valid.shape)} must have one shape"
        )
    p = pred[valid].double()
    g = gt[valid].double()
    n = int(g.numel())
    if n == 0:
        return {**dict.fromkeys(METRIC_NAMES, math.nan), "valid_pixels": 0}
    ratio = torch.maximum(p / g, g / p.clamp_min(1e-12))
    ratio = torch.where(p > 0, ratio, torch.full_like(ratio, math.inf))  # a non-positive depth is never within a threshold
    out = {
        "abs_rel": ((p - g).abs() / g).mean().item(),
        "rmse": (p - g).pow(2).mean().sqrt().item(),
    }
    for k in (1, 2, 3):
        out[f"delta{k}"] = (ratio < 1.25**k).double().mean().item()
    return {**out, "valid_pixels": n}


def batch_metrics(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor) -> list[dict[str, float]]:
    """:func:`depth_metrics` for each image of a batch ``(B, H, W)``."""
    if pred.ndim != 3:
        raise ValueError(f"pred must be (B, H, W), got {tuple(pred.shape)}")
    return [depth_metrics(p, g, v) for p, g, v in zip(pred, gt, valid)]


def mean_metrics(rows: list[dict[str, float]]) -> dict[str, float]:
    """Average per-image metrics over the images that had valid pixels (each image weighs one).

    >>> mean_metrics([{"abs_rel": 0.1, "rmse": 1.0, "delta1": 1.0, "delta2": 1.0, "delta3": 1.0,
    ...                "valid_pixels": 4},
    ...               {"abs_rel": 0.3, "rmse": 3.0, "delta1": 0.5, "delta2": 1.0, "delta3": 1.0,
    ...                "valid_pixels": 2}])["abs_rel"]
    0.2
    """
    scored = [r for r in rows if r.get("valid_pixels", 0) > 0]
    out: dict[str, float] = {
        name: (math.fsum(r[name] for r in scored) / len(scored) if scored else math.nan) for name in METRIC_NAMES
    }
    out["images"] = len(scored)
    return out
