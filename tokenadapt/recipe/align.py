"""Align a model's native prediction to ground truth before scoring it.

* ``"none"``: the prediction is metric depth already (metric models).
* ``"median"``: depth scaled so its median over valid pixels matches the ground truth's.
* ``"scale_shift"``: least-squares scale and shift in disparity space, ``s * p + t ~ 1 / d*``
  (the MiDaS protocol, and the default for relative models). Aligned disparities below
  ``1 / depth_cap`` are raised to it, so no depth exceeds the cap, before inverting.

>>> import torch
>>> gt = torch.tensor([[[1.0, 2.0], [4.0, 0.0]]])            # (B, H, W); 0 = unknown
>>> disparity = torch.tensor([[[8.0, 6.5], [5.75, 5.0]]])   # 3 / depth + 5; last pixel: the sky
>>> out = align(disparity, gt, gt > 0, output_kind="disparity", method="scale_shift", depth_cap=10)
>>> [round(v, 5) for v in out[0].flatten().tolist()]
[1.0, 2.0, 4.0, 10.0]
"""

from __future__ import annotations

from typing import Literal

import torch

from tokenadapt.models.base import OUTPUT_KINDS, OutputKind

__all__ = ["ALIGNMENTS", "Alignment", "align", "default_alignment"]

Alignment = Literal["none", "median", "scale_shift"]
ALIGNMENTS: tuple[str, ...] = ("none", "median", "scale_shift")
_EPS = 1e-8


def default_alignment(output_kind: OutputKind) -> Alignment:
    """``"none"`` for metric depth, ``"scale_shift"`` for relative disparity."""
    return "none" if output_kind == "depth" else "scale_shift"


def align(
    pred: torch.Tensor,
    gt: torch.Tensor,
    valid: torch.Tensor,
    *,
    output_kind: OutputKind,
    method: Alignment,
    depth_cap: float | None = None,
) -> torch.Tensor:
    """Turn native predictions into depth in metres, fitted per image on the valid pixels.

    Args:
        pred: native prediction ``(B, H, W)`` (``output_kind`` says disparity or depth).
        gt: ground-truth depth ``(B, H, W)`` in metres.
        valid: boolean ``(B, H, W)``: the pixels the fit (and later the metrics) use.
        output_kind: ``"disparity"`` or ``"depth"``.
        method: ``"none"``, ``"median"`` or ``"scale_shift"``.
        depth_cap: the largest depth an aligned prediction may take; ``None`` for no cap.

    Returns:
        Depth ``(B, H, W)`` (float32) in metres. An image with fewer than 2 valid pixels is
        returned without fitting (its metrics come out NaN anyway when none is valid).
    """
    if output_kind not in OUTPUT_KINDS:
        raise ValueError(f"output_kind={output_kind!r}; expected one of {OUTPUT_KINDS}")
    if method not in ALIGNMENTS:
        raise ValueError(f"alignment {method!r} is unknown; expected one of {ALIGNMENTS}")
    if pred.ndim != 3 or pred.shape != gt.shape or valid.shape != gt.shape:
        raise ValueError(
            f"pred {tuple(pred.shape)}, gt {tuple(gt.shape)} and valid {tuple(valid.shape)} must all be (B, H, W)"
        )
    if depth_cap is not None and not depth_cap > 0:
        raise ValueError(f"depth_cap={depth_cap!r}; expected a positive depth in metres or None")
    if method == "none" and output_kind == "disparity":
        raise ValueError(
            "alignment='none' needs metric depth, but this model predicts relative disparity; "
            "use alignment='scale_shift' (MiDaS protocol) or 'median'"
        )
    p = pred.double()
    if method == "none":
        depth = p
    elif method == "median":
        depth = p if output_kind == "depth" else 1.0 / p.clamp_min(_EPS)
        depth = torch.stack([_median_scaled(d, g, v) for d, g, v in zip(depth, gt.double(), valid)])
    else:
        disparity = p if output_kind == "disparity" else 1.0 / p.clamp_min(_EPS)
        target = 1.0 / gt.double().clamp_min(_EPS)
        aligned = torch.stack([_scale_shift(d, t, v) for d, t, v in zip(disparity, target, valid)])
        floor = 1.0 / depth_cap if depth_cap is not None else _EPS
        depth = 1.0 / aligned.clamp_min(floor)
    if depth_cap is not None:
        depth = depth.clamp_max(depth_cap)
    return depth.float()


def _median_scaled(depth: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    if int(valid.sum()) < 2:
        return depth
    return depth * (gt[valid].median() / depth[valid].median().clamp_min(_EPS))


def _scale_shift(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    # Normal equations of min_{s,t} sum_valid (s * p + t - target)^2, solved in closed form.
    p, t = pred[valid], target[valid]
    n = p.numel()
    if n < 2:
        return pred
    a00, a01, b0, b1 = (p * p).sum(), p.sum(), (p * t).sum(), t.sum()
    det = a00 * n - a01 * a01
    if det.abs() <= 1e-12 * max(float(a00 * n), 1.0):  # constant prediction: shift only
        return pred * 0 + t.mean()
    scale = (n * b0 - a01 * b1) / det
    shift = (a00 * b1 - a01 * b0) / det
    return scale * pred + shift
