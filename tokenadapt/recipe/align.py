"""Align a model's native prediction to ground truth before scoring it, in inverse-depth space.

The ground truth given here is already the depth being compared (z-depth or ray distance, see
:mod:`tokenadapt.recipe.protocol`); every fit is least squares in its inverse, ``q = 1 / d*``, on
the valid pixels of each image, with the prediction as disparity ``x`` (the model's output for a
disparity model, ``1 / p`` for a depth model):

* ``"scale_shift"``: ``s * x + t ~ q`` (the MiDaS protocol): relative (disparity) models.
* ``"scale"``: ``s * x ~ q``: metric-depth models whose scale depends on the unknown focal length.
* ``"none"``: the prediction is metric depth already (a model given the camera's intrinsics).
* ``"median"``: depth times ``median(d*) / median(d)`` (kept from earlier versions).

Aligned disparities below ``1 / depth_cap`` are raised to it, so no depth exceeds the cap.

Degenerate fits follow one rule. A fit needs more valid pixels than it has parameters
(:data:`MIN_FIT_PIXELS`), otherwise it would match by construction: such an image is returned
unfitted and reported as not fitted. A constant prediction (no variance on the valid pixels) gets
scale 0 and the shift that is the mean target: the best constant, never a division by zero.
A non-positive predicted depth counts as disparity 0 (infinitely far, so at the cap after a fit).

>>> import torch
>>> gt = torch.tensor([[[1.0, 2.0], [4.0, 0.0]]])            # (B, H, W); 0 = unknown
>>> disparity = torch.tensor([[[8.0, 6.5], [5.75, 5.0]]])   # 3 / depth + 5; last pixel: the sky
>>> out = align(disparity, gt, gt > 0, output_kind="disparity", method="scale_shift", depth_cap=10)
>>> [round(v, 5) for v in out[0].flatten().tolist()]
[1.0, 2.0, 4.0, 10.0]
"""

from __future__ import annotations

from typing import Literal, NamedTuple

import torch

from tokenadapt.models.base import OUTPUT_KINDS, OutputKind

__all__ = [
    "ALIGNMENTS",
    "MIN_FIT_PIXELS",
    "Aligned",
    "Alignment",
    "align",
    "align_fit",
    "default_alignment",
    "fit_scale",
    "fit_scale_shift",
    "legacy_alignment",
]

Alignment = Literal["none", "median", "scale", "scale_shift"]
ALIGNMENTS: tuple[str, ...] = ("none", "median", "scale", "scale_shift")
# More valid pixels than fitted parameters: with fewer the fit is exact and the metrics meaningless.
MIN_FIT_PIXELS: dict[str, int] = {"none": 1, "median": 2, "scale": 2, "scale_shift": 3}
_EPS = 1e-8


class Aligned(NamedTuple):
    """The result of :func:`align_fit`, each entry per image of the batch."""

    depth: torch.Tensor  # (B, H, W) aligned depth, float32
    scale: torch.Tensor  # (B,) the fitted scale (inverse-depth space; depth space for "median")
    shift: torch.Tensor  # (B,) the fitted shift (inverse-depth space; 0 unless "scale_shift")
    fitted: torch.Tensor  # (B,) bool: the image had enough valid pixels (MIN_FIT_PIXELS)


def default_alignment(output_kind: OutputKind, *, intrinsics: bool = False) -> Alignment:
    """``"scale_shift"`` for disparity, ``"scale"`` for metric depth, ``"none"`` when the model took the intrinsics.

    >>> default_alignment("disparity"), default_alignment("depth"), default_alignment("depth", intrinsics=True)
    ('scale_shift', 'scale', 'none')
    """
    _check_kind(output_kind)
    if output_kind == "disparity":
        return "scale_shift"
    return "none" if intrinsics else "scale"


def legacy_alignment(output_kind: OutputKind) -> Alignment:
    """The default before the sound protocol: ``"none"`` for depth, ``"scale_shift"`` for disparity."""
    _check_kind(output_kind)
    return "none" if output_kind == "depth" else "scale_shift"


def _check_kind(output_kind: str) -> None:
    if output_kind not in OUTPUT_KINDS:
        raise ValueError(f"output_kind={output_kind!r}; expected one of {OUTPUT_KINDS}")


def fit_scale_shift(x: torch.Tensor, y: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per image, the least-squares ``(s, t)`` of ``s * x + t ~ y`` over the valid pixels; differentiable.

    Args:
        x: ``(B, H, W)`` predictions (disparity).
        y: ``(B, H, W)`` targets (inverse depth); values off ``valid`` are ignored.
        valid: ``(B, H, W)`` bool.

    Returns:
        ``(scale, shift)``, each ``(B,)`` in ``x``'s dtype. A constant ``x`` (or a single pixel) gets
        ``s = 0, t = mean(y)``; an image without valid pixels gets ``(0, 0)``.

    >>> x = torch.tensor([[[1.0, 2.0, 3.0]]]); s, t = fit_scale_shift(x, 2 * x + 1, x > 0)
    >>> s.tolist(), t.tolist()
    ([2.0], [1.0])
    """
    _check_batch(x, y, valid)
    w = valid.to(x.dtype)
    y = torch.where(valid, y, torch.zeros_like(y))  # a NaN off the mask must not leak into the sums
    n = w.sum((1, 2)).clamp_min(1)
    mx, my = (x * w).sum((1, 2)) / n, (y * w).sum((1, 2)) / n
    dx = (x - mx[:, None, None]) * w  # centred: stable in float32, unlike the raw normal equations
    cov = (dx * (y - my[:, None, None])).sum((1, 2))
    var = (dx * dx).sum((1, 2))
    ok = var > 1e-12 * (mx * mx * n).clamp_min(1e-30)
    scale = torch.where(ok, cov / torch.where(ok, var, torch.ones_like(var)), torch.zeros_like(var))
    return scale, my - scale * mx


def fit_scale(x: torch.Tensor, y: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Per image, the least-squares ``s`` of ``s * x ~ y`` over the valid pixels ``(B,)``; 0 when ``x`` is 0 there.

    Shapes as :func:`fit_scale_shift`.

    >>> x = torch.tensor([[[1.0, 2.0]]]); fit_scale(x, 3 * x, x > 0).tolist()
    [3.0]
    """
    _check_batch(x, y, valid)
    w = valid.to(x.dtype)
    y = torch.where(valid, y, torch.zeros_like(y))
    xx, xy = (x * x * w).sum((1, 2)), (x * y * w).sum((1, 2))
    ok = xx > 0
    return torch.where(ok, xy / torch.where(ok, xx, torch.ones_like(xx)), torch.zeros_like(xx))


def _check_batch(*tensors: torch.Tensor) -> None:
    shapes = [tuple(t.shape) for t in tensors]
    if tensors[0].ndim != 3 or len(set(shapes)) != 1:
        raise ValueError(f"expected tensors of one (B, H, W) shape; got {shapes}")


def align_fit(
    pred: torch.Tensor,
    gt: torch.Tensor,
    valid: torch.Tensor,
    *,
    output_kind: OutputKind,
    method: Alignment,
    depth_cap: float | None = None,
) -> Aligned:
    """Turn native predictions into depth, fitted per image on the valid pixels (rules: module docstring).

    Args:
        pred: native prediction ``(B, H, W)`` (``output_kind`` says disparity or depth).
        gt: ground-truth depth ``(B, H, W)``, in the form being compared (z-depth or ray distance).
        valid: boolean ``(B, H, W)``: the pixels the fit (and later the metrics) use.
        output_kind: ``"disparity"`` or ``"depth"``.
        method: ``"none"``, ``"median"``, ``"scale"`` or ``"scale_shift"``.
        depth_cap: the largest depth an aligned prediction may take; ``None`` for no cap.

    Returns:
        :class:`Aligned`; an image that is not ``fitted`` keeps scale 1 and shift 0.
    """
    _check_kind(output_kind)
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
    p, g, valid = pred.double(), gt.double(), valid.bool()
    fitted = valid.sum((1, 2)) >= MIN_FIT_PIXELS[method]
    ones = torch.ones(len(p), dtype=p.dtype, device=p.device)
    zeros = torch.zeros_like(ones)
    scale, shift = ones, zeros
    if method == "none":
        depth = p
    elif method == "median":
        depth = p if output_kind == "depth" else _inverse(p)
        ratios = [gv[v].median() / dv[v].median().clamp_min(_EPS) if ok else one
                  for dv, gv, v, ok, one in zip(depth, g, valid, fitted.tolist(), ones)]
        scale = torch.stack(ratios) if ratios else ones
        depth = depth * scale[:, None, None]
    else:
        x = p if output_kind == "disparity" else _inverse(p)
        target = torch.where(valid, 1.0 / g.clamp_min(_EPS), torch.zeros_like(g))
        if method == "scale":
            scale = fit_scale(x, target, valid)
        else:
            scale, shift = fit_scale_shift(x, target, valid)
        scale, shift = torch.where(fitted, scale, ones), torch.where(fitted, shift, zeros)
        aligned = scale[:, None, None] * x + shift[:, None, None]
        floor = 1.0 / depth_cap if depth_cap is not None else _EPS
        depth = 1.0 / aligned.clamp_min(floor)
    if depth_cap is not None:
        depth = depth.clamp_max(depth_cap)
    return Aligned(depth.float(), scale, shift, fitted)


def _inverse(depth: torch.Tensor) -> torch.Tensor:
    # A non-positive depth is "infinitely far": disparity 0, not a huge 1 / eps that would own the fit.
    return torch.where(depth > 0, 1.0 / depth.clamp_min(_EPS), torch.zeros_like(depth))


def align(
    pred: torch.Tensor,
    gt: torch.Tensor,
    valid: torch.Tensor,
    *,
    output_kind: OutputKind,
    method: Alignment,
    depth_cap: float | None = None,
) -> torch.Tensor:
    """The aligned depth ``(B, H, W)`` (float32) of :func:`align_fit`; arguments as there."""
    return align_fit(pred, gt, valid, output_kind=output_kind, method=method, depth_cap=depth_cap).depth
