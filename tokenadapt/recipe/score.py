"""Score predictions against ground truth with the protocol of :mod:`~tokenadapt.recipe.protocol`.

Tensor-level, without datasets or adapters, for the evaluator, the synthetic lab and the trainers:

* :func:`score`: one image ``(H, W)`` -> one metrics dict with its angle bins;
* :func:`score_batch`: ``(B, H, W)`` -> one dict per image;
* :func:`compare`: the same plus the maps (aligned depth, compared ground truth, mask, angles);
* :func:`mean_scores`: per-image dicts -> the averages (each image weighs one);
* :func:`is_scored`: whether a row counts in those averages.

A row: ``{"abs_rel", "rmse", "delta1", "delta2", "delta3": float, "valid_pixels": int,
"undefined_pixels": int, "beyond_max_angle": int, "scale": float, "shift": float, "scored": bool,
"reason": str, "bins": {label: {metric: float, "valid_pixels": int}}}``.

>>> import torch
>>> from tokenadapt.fisheye import KannalaBrandt
>>> cam = KannalaBrandt.equidistant(240.0, 8, 8)               # a lens past 180 degrees
>>> dist = torch.full((8, 8), 2.0) + torch.arange(8.0)         # ray distance, metres
>>> row = score(0.5 / dist + 0.1, dist, output_kind="disparity", gt_kind="raydist", camera=cam)
>>> row["abs_rel"] < 1e-6, list(row["bins"]), row["bins"][">90"]["valid_pixels"] > 0
(True, ['0-30', '30-60', '60-90', '>90'], True)
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import torch

from tokenadapt.recipe.align import align_fit
from tokenadapt.recipe.metrics import METRIC_NAMES, depth_metrics, valid_mask
from tokenadapt.recipe.protocol import (
    DEFAULT_ANGLE_BINS,
    Depth,
    ScoreOptions,
    angle_bin_labels,
    pixel_angles,
    to_depth,
)

__all__ = ["Comparison", "compare", "mean_scores", "score", "score_batch"]


class Comparison(NamedTuple):
    """What :func:`compare` returns: the rows and the maps behind them."""

    rows: list[dict[str, Any]]  # one per image, keys in the module docstring
    depth: torch.Tensor  # (B, H, W) the aligned prediction (float32, metres of the compared depth)
    gt: torch.Tensor  # (B, H, W) the ground truth as compared (float32; 0 where undefined)
    valid: torch.Tensor  # (B, H, W) bool: the pixels fitted and scored
    angles: torch.Tensor | None  # (B, H, W) degrees from the optical axis (float32), None without rays
    settings: dict[str, Any]  # the resolved depth, alignment, bins and protocol


def compare(
    pred: torch.Tensor,
    gt: torch.Tensor,
    valid: torch.Tensor | None = None,
    *,
    output_kind: str,
    gt_kind: Depth | None = None,
    camera: Any = None,
    rays: torch.Tensor | None = None,
    intrinsics: bool = False,
    covered: torch.Tensor | None = None,
    options: ScoreOptions | None = None,
    **overrides: Any,
) -> Comparison:
    """Align and score a batch; the maps come back with the rows.

    Args:
        pred: native predictions ``(B, H, W)`` (disparity or depth, per ``output_kind``).
        gt: ground truth ``(B, H, W)`` in metres, stored as ``gt_kind``; 0 / negative / non-finite = none.
        valid: optional bool ``(B, H, W)``; ``False`` leaves a pixel out (a dataset mask, coverage).
        output_kind: ``"disparity"`` or ``"depth"``: what the model predicts.
        gt_kind: ``"raydist"`` or ``"zdepth"``; ``None``: the compared depth (no conversion).
        camera: the camera of the images (one, batched, or a list of ``B``): rays for conversion and bins.
        rays: instead of ``camera``, the pixel rays ``(H, W, 3)`` or ``(B, H, W, 3)``.
        intrinsics: the model was given the camera's intrinsics (its metric depth needs no alignment).
        covered: optional bool ``(B, H, W)``: where the method predicted at all (a rectified view
            covers part of a wide lens); other pixels are left out and each row gets
            ``"uncovered"``, the share of the pixels it would have scored that were left out so.
        options: the protocol's settings (:class:`ScoreOptions`); fields may also be given as keywords
            (``depth="raydist"``, ``alignment="scale"``, ``angle_bins=(0, 45, 90)``, ...).

    Returns:
        :class:`Comparison`.
    """
    opts = (options or ScoreOptions()).with_overrides(**overrides)
    if not isinstance(pred, torch.Tensor) or pred.ndim != 3 or not isinstance(gt, torch.Tensor) \
            or gt.shape != pred.shape or (valid is not None and valid.shape != pred.shape):
        shapes = [tuple(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__ for t in (pred, gt, valid)]
        raise ValueError(f"pred, gt and valid have shapes {shapes}; expected one (B, H, W) shape (valid may be None)")
    if gt_kind is None and opts.depth is None and opts.protocol == "sound" and (camera is not None or rays is not None):
        raise ValueError("with a camera the compared depth defaults by lens (raydist for a fisheye), so say what the "
                         "ground truth is: gt_kind='zdepth' or 'raydist' (or pass depth=...)")
    depth = opts.resolved_depth(camera, gt_kind or opts.depth or "zdepth")
    gt_kind = gt_kind or depth
    alignment = opts.resolved_alignment(output_kind, intrinsics=intrinsics)
    have_rays = camera is not None or rays is not None
    bins = opts.angle_bins if opts.angle_bins is not None else (DEFAULT_ANGLE_BINS if have_rays else ())
    if not have_rays and (bins or opts.max_angle is not None):
        what = "angle_bins" if bins else "max_angle"
        raise ValueError(f"{what} needs each pixel's angle from the axis; pass camera= or rays=, "
                         f"or {'angle_bins=()' if bins else 'max_angle=None'}")
    b = pred.shape[0]
    cos = degrees = has_ray = None
    if have_rays:
        cos, degrees, has_ray = pixel_angles(camera, rays, batch=b, size=tuple(pred.shape[-2:]))
        cos, degrees, has_ray = cos.to(gt.device), degrees.to(gt.device), has_ray.to(gt.device)
    measured = torch.isfinite(gt) & (gt > 0)
    if valid is not None:
        measured &= valid.to(gt.device).bool()
    target, defined = to_depth(gt, gt_kind=gt_kind, depth=depth, cos=cos, has_ray=has_ray)
    inside = measured & defined
    beyond = torch.zeros_like(inside)
    if opts.max_angle is not None:
        beyond = inside & (degrees > opts.max_angle)
    scored = valid_mask(target, inside & ~beyond, min_depth=opts.min_depth,
                        max_depth=opts.max_depth if opts.max_depth is not None else opts.depth_cap)
    share = None
    if covered is not None:
        if covered.shape != pred.shape:
            raise ValueError(f"covered has shape {tuple(covered.shape)}; expected the prediction's {tuple(pred.shape)}")
        before = scored.sum((1, 2))
        scored = scored & covered.to(gt.device).bool()
        share = (1.0 - scored.sum((1, 2)) / before.clamp_min(1)).tolist()
    bad = scored & ~torch.isfinite(pred.to(gt.device))
    if bool(bad.any()):
        raise ValueError(f"the prediction is NaN or infinite on {int(bad.sum())} scored pixels; check the model "
                         "(and its dtype: fp16 overflows) before scoring it")
    fit = align_fit(pred.to(gt.device).double(), target, scored, output_kind=output_kind, method=alignment,
                    depth_cap=opts.depth_cap)
    counts = {"undefined_pixels": (measured & ~defined).sum((1, 2)).tolist(),
              "beyond_max_angle": beyond.sum((1, 2)).tolist()}
    labels = angle_bin_labels(bins) if bins else []
    rows = [_row(i, fit, target, scored, degrees, bins, labels, counts) for i in range(b)]
    if share is not None:
        for row, value in zip(rows, share):
            row["uncovered"] = float(value)
    settings = {"protocol": opts.protocol, "depth": depth, "gt_kind": gt_kind, "alignment": alignment,
                "angle_bins": list(bins), "max_angle": opts.max_angle, "depth_cap": opts.depth_cap,
                "min_depth": opts.min_depth,
                "max_depth": opts.max_depth if opts.max_depth is not None else opts.depth_cap}
    return Comparison(rows, fit.depth, target.float(), scored, None if degrees is None else degrees.float(), settings)


def _row(i: int, fit: Any, target: torch.Tensor, scored: torch.Tensor, degrees: torch.Tensor | None,
         bins: tuple[float, ...], labels: list[str], counts: dict[str, list[int]]) -> dict[str, Any]:
    n = int(scored[i].sum())
    ok = n > 0 and bool(fit.fitted[i])
    reason = "" if ok else ("no valid pixels" if n == 0 else f"too few valid pixels for the fit ({n})")
    pred, gt, mask = fit.depth[i], target[i], scored[i]
    base = depth_metrics(pred, gt, mask) if ok else {**dict.fromkeys(METRIC_NAMES, math.nan), "valid_pixels": n}
    row: dict[str, Any] = {**base, "undefined_pixels": int(counts["undefined_pixels"][i]),
                           "beyond_max_angle": int(counts["beyond_max_angle"][i]),
                           "scale": float(fit.scale[i]) if ok else math.nan,
                           "shift": float(fit.shift[i]) if ok else math.nan, "scored": ok, "reason": reason}
    row["bins"] = {}
    for k, label in enumerate(labels):
        lo, hi = bins[k], bins[k + 1]
        in_bin = mask & (degrees[i] >= lo) & ((degrees[i] < hi) if k < len(labels) - 1 else (degrees[i] <= hi))
        m = int(in_bin.sum())
        row["bins"][label] = depth_metrics(pred, gt, in_bin) if ok and m else {**dict.fromkeys(METRIC_NAMES, math.nan),
                                                                               "valid_pixels": m}
    return row


def _refuse_empty(rows: list[dict[str, Any]], comparison: Comparison) -> None:
    if any(r["valid_pixels"] > 0 for r in rows):
        return
    undefined = sum(r["undefined_pixels"] for r in rows)
    beyond = sum(r["beyond_max_angle"] for r in rows)
    s = comparison.settings
    raise ValueError(
        f"no pixel can be scored: the ground truth has no valid pixel in {len(rows)} image(s) ({undefined} where "
        f"depth={s['depth']!r} is undefined, {beyond} beyond max_angle={s['max_angle']}, the rest 0 / non-finite, "
        f"masked, or outside [{s['min_depth']}, {s['max_depth']}] m); check the ground truth, its mask and depth "
        "range, or use depth='raydist' for pixels past 90 degrees"
    )


def score_batch(
    pred: torch.Tensor,
    gt: torch.Tensor,
    valid: torch.Tensor | None = None,
    *,
    output_kind: str,
    gt_kind: Depth | None = None,
    camera: Any = None,
    rays: torch.Tensor | None = None,
    intrinsics: bool = False,
    covered: torch.Tensor | None = None,
    options: ScoreOptions | None = None,
    **overrides: Any,
) -> list[dict[str, Any]]:
    """One row per image of ``(B, H, W)`` inputs; arguments as :func:`compare`.

    Raises:
        ValueError: when no image has a valid pixel (an image without any is an unscored row).
    """
    comparison = compare(pred, gt, valid, output_kind=output_kind, gt_kind=gt_kind, camera=camera, rays=rays,
                         intrinsics=intrinsics, covered=covered, options=options, **overrides)
    _refuse_empty(comparison.rows, comparison)
    return comparison.rows


def score(
    pred: torch.Tensor,
    gt: torch.Tensor,
    valid: torch.Tensor | None = None,
    *,
    output_kind: str,
    gt_kind: Depth | None = None,
    camera: Any = None,
    rays: torch.Tensor | None = None,
    intrinsics: bool = False,
    covered: torch.Tensor | None = None,
    options: ScoreOptions | None = None,
    **overrides: Any,
) -> dict[str, Any]:
    """The row of one image: ``pred``, ``gt``, ``valid``, ``covered`` ``(H, W)``, ``camera`` unbatched,
    ``rays`` ``(H, W, 3)``; else as :func:`compare`.

    Raises:
        ValueError: when the image has no valid pixel.
    """
    if not isinstance(pred, torch.Tensor) or pred.ndim != 2:
        shape = tuple(pred.shape) if isinstance(pred, torch.Tensor) else type(pred).__name__
        raise ValueError(f"pred has shape {shape}; score() takes one image (H, W), score_batch() takes (B, H, W)")
    return score_batch(pred[None], _one(gt), _one(valid), output_kind=output_kind, gt_kind=gt_kind, camera=camera,
                       rays=_one(rays), intrinsics=intrinsics, covered=_one(covered), options=options,
                       **overrides)[0]


def _one(t: torch.Tensor | None) -> torch.Tensor | None:
    return t[None] if isinstance(t, torch.Tensor) else t


def is_scored(row: dict[str, Any]) -> bool:
    """Whether a row (of :func:`score_batch`, or one of its angle bins) counts in :func:`mean_scores`: it has
    scored pixels and was not marked unscored (a row without ``"scored"`` counts where it has pixels)."""
    return bool(row.get("scored", True)) and row["valid_pixels"] > 0


def _mean(rows: list[dict[str, Any]]) -> dict[str, Any]:
    scored = [r for r in rows if is_scored(r)]
    out: dict[str, Any] = {name: (math.fsum(r[name] for r in scored) / len(scored) if scored else math.nan)
                           for name in METRIC_NAMES}
    out["images"] = len(scored)
    out["valid_pixels"] = sum(int(r["valid_pixels"]) for r in rows)
    return out


def mean_scores(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Average rows (of :func:`score_batch`) over images, each image weighing one (see the protocol).

    Returns:
        ``{metric: float, "images": int (scored), "unscored": int, "valid_pixels", "undefined_pixels",
        "beyond_max_angle": int (sums), "bins": {label: {metric: float, "images": int, "valid_pixels": int}}}``.
    """
    out = _mean(rows)
    out["unscored"] = sum(1 for r in rows if not r.get("scored", True))
    for key in ("undefined_pixels", "beyond_max_angle"):
        out[key] = sum(int(r.get(key, 0)) for r in rows)
    if rows and "uncovered" in rows[0]:  # each image weighs one here too
        out["uncovered"] = math.fsum(r["uncovered"] for r in rows) / len(rows)
    labels = list(rows[0].get("bins", {})) if rows else []
    out["bins"] = {label: _mean([{**r["bins"][label], "scored": r.get("scored", True)} for r in rows])
                   for label in labels}
    return out
