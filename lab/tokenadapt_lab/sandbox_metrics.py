"""Depth metrics for relative (affine-invariant disparity) predictions, MiDaS protocol.

A relative model predicts disparity up to an unknown scale and shift, so before scoring, each
prediction is aligned to the ground-truth disparity ``1 / depth`` by least squares over the
pixels that count, converted back to depth with a cap, and compared with the ground-truth depth:

- ``abs_rel``: mean of ``|d_pred - d_gt| / d_gt``,
- ``delta1``: fraction of pixels with ``max(d_pred / d_gt, d_gt / d_pred) < 1.25``.

Both are computed per image over its masked pixels and then averaged over images. All functions
are pure and batched; ``B`` is the batch, ``H, W`` the image.
"""

from __future__ import annotations

import torch

__all__ = ["align_scale_shift", "depth_metrics", "evaluate_disparity"]


def align_scale_shift(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Per-image ``s * pred + t`` that best fits ``target`` on ``mask`` in the least-squares sense.

    Args:
        pred: ``(B, H, W)`` predictions.
        target: ``(B, H, W)`` targets (disparity, for the MiDaS protocol).
        mask: ``(B, H, W)`` bool, the pixels that enter the fit.

    Returns:
        ``(B, H, W)`` the aligned prediction (everywhere, not only on ``mask``).

    >>> p = torch.rand(2, 4, 4); m = torch.ones(2, 4, 4, dtype=torch.bool)
    >>> torch.allclose(align_scale_shift(p, 3 * p + 1, m), 3 * p + 1, atol=1e-5)
    True
    """
    if pred.shape != target.shape or pred.shape != mask.shape or pred.ndim != 3:
        raise ValueError(
            f"pred, target and mask must share a (B, H, W) shape; got {tuple(pred.shape)}, "
            f"{tuple(target.shape)}, {tuple(mask.shape)}"
        )
    m = mask.to(pred.dtype)
    a00 = (m * pred * pred).sum((1, 2))
    a01 = (m * pred).sum((1, 2))
    a11 = m.sum((1, 2))
    b0 = (m * pred * target).sum((1, 2))
    b1 = (m * target).sum((1, 2))
    det = a00 * a11 - a01 * a01
    ok = det.abs() > 1e-12
    safe = torch.where(ok, det, torch.ones_like(det))
    scale = torch.where(ok, (a11 * b0 - a01 * b1) / safe, torch.zeros_like(det))
    # A constant prediction has no scale to fit: then the best fit is the mean target.
    shift = torch.where(ok, (a00 * b1 - a01 * b0) / safe, b1 / a11.clamp_min(1))
    return scale[:, None, None] * pred + shift[:, None, None]


def depth_metrics(pred_depth: torch.Tensor, gt_depth: torch.Tensor, mask: torch.Tensor) -> dict[str, float]:
    """AbsRel and delta1 of metric depths, per image on ``mask`` then averaged over images.

    Args:
        pred_depth: ``(B, H, W)`` positive predicted depth.
        gt_depth: ``(B, H, W)`` ground-truth depth, positive where ``mask``.
        mask: ``(B, H, W)`` bool; images with an empty mask are skipped.

    Returns:
        ``{"abs_rel": float, "delta1": float, "images": int}``.
    """
    m = mask.float()
    count = m.sum((1, 2))
    gt = torch.where(mask, gt_depth, torch.ones_like(gt_depth))
    rel = ((pred_depth - gt).abs() / gt * m).sum((1, 2))
    ratio = torch.maximum(pred_depth / gt, gt / pred_depth)
    good = ((ratio < 1.25).float() * m).sum((1, 2))
    keep = count > 0
    n = int(keep.sum())
    if n == 0:
        return {"abs_rel": float("nan"), "delta1": float("nan"), "images": 0}
    return {
        "abs_rel": float((rel[keep] / count[keep]).mean()),
        "delta1": float((good[keep] / count[keep]).mean()),
        "images": n,
    }


def evaluate_disparity(
    pred_disparity: torch.Tensor,
    gt_depth: torch.Tensor,
    valid: torch.Tensor,
    max_depth: float = 80.0,
    min_depth: float = 1e-3,
) -> dict[str, float]:
    """Score relative disparity predictions against z-depth (MiDaS protocol).

    The prediction is aligned to ``1 / gt_depth`` on pixels that are ``valid`` and have
    ``min_depth <= gt_depth <= max_depth``, clamped to at least ``1 / max_depth`` (so the
    predicted depth never exceeds the cap) and inverted; then ``depth_metrics`` on those pixels.

    Args:
        pred_disparity: ``(B, H, W)`` predicted relative inverse depth.
        gt_depth: ``(B, H, W)`` ground-truth z-depth.
        valid: ``(B, H, W)`` bool ground-truth validity.
        max_depth: depth cap in metres.
        min_depth: smallest ground-truth depth that counts.

    >>> d = 1 + torch.rand(1, 8, 8); ok = torch.ones(1, 8, 8, dtype=torch.bool)
    >>> evaluate_disparity(2 / d + 5, d, ok)["abs_rel"] < 1e-4
    True
    """
    mask = valid & (gt_depth >= min_depth) & (gt_depth <= max_depth)
    gt_disp = torch.where(mask, 1.0 / gt_depth.clamp_min(min_depth), torch.zeros_like(gt_depth))
    aligned = align_scale_shift(pred_disparity.float(), gt_disp, mask)
    pred_depth = 1.0 / aligned.clamp_min(1.0 / max_depth)
    return depth_metrics(pred_depth, gt_depth, mask)
