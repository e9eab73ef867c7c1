"""The training objectives: the paper's undo loss (Sec. 3.2, Eq. 3) with its ablation, and the
scale-and-shift-invariant loss for fisheye images with ground truth.

Undo loss (perspective images, the model's own prediction as the target):
``log_l1``: mean over valid pixels of ``log(|target - pred| + 1)`` (the paper's);
``l1``: mean of ``|target - pred|`` (Table 4's first row).

Ground-truth loss (``TrainConfig(data_kind="fisheye")``): a relative model's prediction is
aligned to the inverse ray distance by a per-image least-squares scale and shift (MiDaS), so
only the shape of the map is trained; `fisheye_depth_loss` says what is compared for each
output kind.
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F

from tokenadapt.recipe.align import fit_scale_shift

__all__ = ["GRADIENT_WEIGHT", "LOSSES", "LossKind", "fisheye_depth_loss", "gradient_matching_loss", "masked_loss",
           "normalized_disparity", "normalized_inverse", "ssi_loss"]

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
    _check_shapes(pred, target, valid)
    diff = (target - pred).abs()
    per_pixel = torch.log1p(diff) if kind == "log_l1" else diff
    weight = valid.to(per_pixel.dtype)
    return (per_pixel * weight).sum() / weight.sum().clamp_min(1.0)


def _check_shapes(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> None:
    if pred.shape != target.shape or valid.shape != pred.shape:
        raise ValueError(f"pred {tuple(pred.shape)}, target {tuple(target.shape)} and valid {tuple(valid.shape)} must match")


def normalized_disparity(depth: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``1 / depth`` on ``mask`` (0 elsewhere), divided per image by its masked mean; ``(B, H, W)``.

    >>> normalized_disparity(torch.tensor([[[1.0, 0.5]]]), torch.tensor([[[True, True]]])).mul(3).round().tolist()
    [[[2.0, 4.0]]]
    """
    return normalized_inverse(1.0 / depth.clamp_min(1e-3), mask)


def normalized_inverse(inverse: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """An inverse depth ``(B, H, W)`` on ``mask`` (0 elsewhere), divided per image by its masked mean."""
    disp = torch.where(mask, inverse, torch.zeros_like(inverse))
    mean = disp.sum((1, 2)) / mask.sum((1, 2)).clamp_min(1)
    return disp / mean.clamp_min(1e-6)[:, None, None]


def ssi_loss(pred: torch.Tensor, gt_disp: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """MiDaS scale-and-shift-invariant MSE in disparity space.

    Args:
        pred: ``(B, H, W)`` predicted disparity.
        gt_disp: ``(B, H, W)`` ground-truth disparity (any per-image scale).
        mask: ``(B, H, W)`` bool pixels with ground truth.

    Returns:
        ``(loss, aligned)``: the scalar loss and the aligned prediction ``(B, H, W)``. The fit is
        differentiable, and it moves the prediction onto the target (not the other way round), so a
        constant prediction cannot reach 0.

    >>> x = torch.tensor([[[1.0, 2.0, 4.0]]]); m = x > 0
    >>> round(ssi_loss(3 * x - 1, x, m)[0].item(), 6), round(ssi_loss(torch.ones_like(x), x, m)[0].item(), 4)
    (0.0, 1.5556)
    """
    _check_shapes(pred, gt_disp, mask)
    scale, shift = fit_scale_shift(pred, gt_disp, mask)  # (B,), (B,)
    aligned = scale[:, None, None] * pred + shift[:, None, None]
    m = mask.to(pred.dtype)
    err = ((aligned - gt_disp) ** 2 * m).sum((1, 2)) / m.sum((1, 2)).clamp_min(1)
    return err.mean(), aligned


def gradient_matching_loss(aligned: torch.Tensor, gt_disp: torch.Tensor, mask: torch.Tensor, scales: int = 4) -> torch.Tensor:
    """MiDaS multi-scale gradient matching on the aligned residual ``(B, H, W)``; a scalar.

    Each scale halves the map; scales a map too small to halve would need are left out (the sum is
    still divided by ``scales``, so the weight per scale does not depend on the image size).
    """
    total = aligned.new_zeros(())
    res, m = aligned - gt_disp, mask.to(aligned.dtype)
    for level in range(scales):
        dx = (res[:, :, 1:] - res[:, :, :-1]).abs() * m[:, :, 1:] * m[:, :, :-1]
        dy = (res[:, 1:] - res[:, :-1]).abs() * m[:, 1:] * m[:, :-1]
        total = total + (dx.sum() + dy.sum()) / m.sum().clamp_min(1)
        if level + 1 == scales or min(res.shape[-2:]) < 2:
            break
        res = F.avg_pool2d((res * m)[:, None], 2)[:, 0]
        cnt = F.avg_pool2d(m[:, None], 2)[:, 0]
        res, m = res / cnt.clamp_min(1e-6), (cnt > 0.99).to(res.dtype)
    return total / scales


GRADIENT_WEIGHT = 0.5  # the sandbox's training recipe and the capacity ladder's oracle use the same weight


def fisheye_depth_loss(pred: torch.Tensor, inv_raydist: torch.Tensor, valid: torch.Tensor,
                       output_kind: str) -> torch.Tensor:
    """The loss of training on fisheye images with ground truth.

    * ``output_kind="disparity"`` (a relative model): the prediction is aligned to the inverse ray
      distance (normalised per image to mean 1) by a least-squares scale and shift, then
      MSE + ``0.5 x`` multi-scale gradient matching (MiDaS; the sandbox's own training loss).
      Ray distance, not z-depth: it is defined past 90 degrees from the axis, where z is not.
    * ``output_kind="depth"`` (a metric model): the prediction is read as ray distance and
      compared in log space up to one scale per image (the scale-invariant log loss,
      ``mean(r^2) - mean(r)^2`` with ``r = log pred - log dist``); the evaluator also fits a scale
      for metric models, and a model's absolute scale is not what a new lens changes.

    Args:
        pred: ``(B, H, W)`` the model's native prediction on the fisheye images (carries the gradient).
        inv_raydist: ``(B, H, W)`` ground-truth inverse ray distance (1/metres; any value off ``valid``).
        valid: ``(B, H, W)`` bool, the pixels with ground truth.
        output_kind: ``"disparity"`` or ``"depth"``.

    Returns:
        A scalar.

    >>> d = torch.arange(1.0, 17.0).view(1, 4, 4); ok = torch.ones(1, 4, 4, dtype=torch.bool)
    >>> round(fisheye_depth_loss(2 / d + 3, 1 / d, ok, "disparity").item(), 6)  # right up to scale and shift
    0.0
    >>> round(fisheye_depth_loss(5 * d, 1 / d, ok, "depth").item(), 6)  # right up to scale
    0.0
    """
    _check_shapes(pred, inv_raydist, valid)
    if output_kind == "disparity":
        target = normalized_inverse(inv_raydist.clamp_max(1e3), valid)  # the cap of normalized_disparity
        loss, aligned = ssi_loss(pred, target, valid)
        return loss + GRADIENT_WEIGHT * gradient_matching_loss(aligned, target, valid)
    if output_kind == "depth":
        ok = valid & (pred > 0)
        w = ok.to(pred.dtype)
        r = torch.where(ok, torch.log(pred.clamp_min(1e-12)) + torch.log(inv_raydist.clamp_min(1e-12)),
                        torch.zeros_like(pred))
        n = w.sum((1, 2)).clamp_min(1)
        mean = (r * w).sum((1, 2)) / n
        return ((r * r * w).sum((1, 2)) / n - mean * mean).mean()
    raise ValueError(f"output_kind={output_kind!r}; expected 'disparity' or 'depth'")
