"""The evaluation protocol: which depth is compared, how predictions are aligned, and where pixels sit.

One implementation for every consumer (the folder evaluator, the CLI, the demo, the benchmarks and
the synthetic lab). It works on tensors, without datasets or adapters:

1. **Depth compared** (``depth``): ``"raydist"``, the distance from the optical centre (defined at
   every angle, also past 180 degrees), or ``"zdepth"``, the coordinate along the optical axis
   (undefined from 90 degrees off the axis on: those pixels are excluded and counted as
   ``undefined_pixels``). Ground truth stored in the other form (``gt_kind``) is converted with the
   camera's rays (``z = r cos(theta)``). The prediction is taken as an estimate of the compared depth
   (or its inverse, up to the alignment); it is not converted.
2. **Alignment** (:mod:`~tokenadapt.recipe.align`), fitted per image by least squares in the
   inverse of the compared depth on the valid pixels (within ``max_angle``): scale-and-shift for
   disparity models, scale for metric-depth models, none for models given the intrinsics.
3. **Metrics** (:mod:`~tokenadapt.recipe.metrics`): AbsRel, RMSE, delta1..3 over the image, and the
   same over each bin of the angle from the optical axis (degrees, ``[lo, hi)``, the last bin also
   holding ``hi``), with pixel counts. Bins share the image's one fit.
4. **Averaging** (:func:`mean_scores`): every image weighs one. A whole-image metric is the mean over
   the scored images; a bin's metric is the mean over the scored images with at least one valid
   pixel in that bin (its ``images``). Pixel counts are sums.

``protocol="legacy-zdisparity"`` is the protocol before this one, kept for comparison only: z-depth,
the old default alignment (``"none"`` for depth models), whole-frame fit. On a wide lens its fit is
ruled by the pixels near 90 degrees, where ``1 / z`` grows without bound.

Degenerate input: an image with no valid pixel, or fewer than the fit needs, is not scored (its
metrics are NaN, ``scored`` False, ``reason`` says why) and is left out of the means; a call in which
no image has a valid pixel is refused with a ``ValueError`` that counts where the pixels went. A
non-finite prediction on a valid pixel is an error (a broken model is not scored around).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields, replace
from typing import Any, Literal

import torch

from tokenadapt._dataclass import strict_from_dict
from tokenadapt.recipe.align import ALIGNMENTS, Alignment, default_alignment, legacy_alignment

__all__ = [
    "DEFAULT_ANGLE_BINS",
    "DEFAULT_DEPTH_CAP",
    "DEPTHS",
    "PROTOCOLS",
    "Depth",
    "ProtocolName",
    "ScoreOptions",
    "angle_bin_labels",
    "default_depth",
    "pixel_angles",
    "to_depth",
]

Depth = Literal["raydist", "zdepth"]
DEPTHS: tuple[str, ...] = ("raydist", "zdepth")
ProtocolName = Literal["sound", "legacy-zdisparity"]
PROTOCOLS: tuple[str, ...] = ("sound", "legacy-zdisparity")
DEFAULT_ANGLE_BINS: tuple[float, ...] = (0.0, 30.0, 60.0, 90.0, math.inf)  # 0-30, 30-60, 60-90, >90 degrees
DEFAULT_DEPTH_CAP = 80.0
_COS_EPS = 1e-6  # |cos(theta)| below this: the ray lies in the image plane, z-depth is undefined


@dataclass(frozen=True)
class ScoreOptions:
    """How predictions are compared with ground truth (the protocol's settings; every field has a default).

    Args:
        depth: ``"raydist"`` or ``"zdepth"``; ``None``: ray distance through a fisheye camera,
            z-depth through a pinhole, the ground truth's own form when no camera is known.
        alignment: ``"none"``, ``"median"``, ``"scale"``, ``"scale_shift"``; ``None``: by the model's
            output kind (:func:`~tokenadapt.recipe.align.default_alignment`).
        protocol: ``"sound"``, or ``"legacy-zdisparity"`` (z-depth, old default alignment).
        angle_bins: increasing bin edges in degrees from the optical axis (``math.inf`` allowed
            last); ``None``: :data:`DEFAULT_ANGLE_BINS` when the rays are known, else none;
            ``()``: no bins.
        max_angle: leave out pixels further than this (degrees) from the axis; ``None``: keep all.
        depth_cap: the largest aligned depth, and the default ``max_depth`` (metres); ``None``: none.
        min_depth: the smallest ground-truth depth scored.
        max_depth: the largest ground-truth depth scored; ``None``: ``depth_cap``.
    """

    depth: Depth | None = None
    alignment: Alignment | None = None
    protocol: ProtocolName = "sound"
    angle_bins: tuple[float, ...] | None = None
    max_angle: float | None = None
    depth_cap: float | None = DEFAULT_DEPTH_CAP
    min_depth: float = 1e-3
    max_depth: float | None = None

    def __post_init__(self) -> None:
        if self.depth is not None and self.depth not in DEPTHS:
            raise ValueError(f"depth={self.depth!r}; expected one of {DEPTHS} or None")
        if self.alignment is not None and self.alignment not in ALIGNMENTS:
            raise ValueError(f"alignment={self.alignment!r}; expected one of {ALIGNMENTS} or None")
        if self.protocol not in PROTOCOLS:
            raise ValueError(f"protocol={self.protocol!r}; expected one of {PROTOCOLS}")
        if self.protocol == "legacy-zdisparity" and self.depth == "raydist":
            raise ValueError("protocol='legacy-zdisparity' compares z-depth; drop depth='raydist' or use "
                             "protocol='sound'")
        if self.angle_bins is not None:
            object.__setattr__(self, "angle_bins", _check_bins(self.angle_bins))
        for name in ("max_angle", "depth_cap", "max_depth"):
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0):
                raise ValueError(f"{name}={value!r}; expected a positive number or None")
        if isinstance(self.min_depth, bool) or not isinstance(self.min_depth, (int, float)) or self.min_depth < 0:
            raise ValueError(f"min_depth={self.min_depth!r}; expected a number >= 0 (metres)")

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        if out["angle_bins"] is not None:
            out["angle_bins"] = [b if math.isfinite(b) else "inf" for b in out["angle_bins"]]
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ScoreOptions:
        if isinstance(data, dict) and data.get("angle_bins") is not None:
            data = {**data, "angle_bins": [float(b) for b in data["angle_bins"]]}  # "inf" as written by to_dict
        return strict_from_dict(cls, data, what="score options", tuples=("angle_bins",))

    def with_overrides(self, **overrides: Any) -> ScoreOptions:
        """A copy with some fields replaced; an unknown name is an error that lists the fields."""
        unknown = sorted(set(overrides) - {f.name for f in fields(self)})
        if unknown:
            raise TypeError(f"unknown score options {unknown}; expected some of {sorted(f.name for f in fields(self))}")
        return replace(self, **overrides) if overrides else self

    def resolved_alignment(self, output_kind: str, *, intrinsics: bool = False) -> Alignment:
        if self.alignment is not None:
            return self.alignment
        if self.protocol == "legacy-zdisparity":
            return legacy_alignment(output_kind)  # type: ignore[arg-type]
        return default_alignment(output_kind, intrinsics=intrinsics)  # type: ignore[arg-type]

    def resolved_depth(self, camera: Any, gt_kind: Depth) -> Depth:
        if self.protocol == "legacy-zdisparity":
            return "zdepth"
        if self.depth is not None:
            return self.depth
        return default_depth(camera, gt_kind)


def _check_bins(edges: Sequence[float]) -> tuple[float, ...]:
    if isinstance(edges, (str, bytes)) or not isinstance(edges, Sequence):
        raise ValueError(f"angle_bins={edges!r}; expected a sequence of increasing edges in degrees, "
                         "e.g. (0, 30, 60, 90, inf)")
    try:
        out = tuple(float(e) for e in edges)
    except (TypeError, ValueError) as err:
        raise ValueError(f"angle_bins={edges!r}; expected numbers (degrees), e.g. (0, 30, 60, 90, inf)") from err
    if not out:
        return out
    if len(out) < 2 or out[0] < 0 or any(math.isnan(e) for e in out) or any(b <= a for a, b in itertools.pairwise(out)) \
            or any(math.isinf(e) for e in out[:-1]):
        raise ValueError(f"angle_bins={list(edges)!r}; expected at least two strictly increasing edges >= 0 degrees "
                         "(only the last may be inf), e.g. (0, 30, 60, 90, inf), or () for no bins")
    return out


def angle_bin_labels(edges: Sequence[float]) -> list[str]:
    """Labels of the bins between consecutive edges.

    >>> angle_bin_labels((0, 30, 60, 90, float("inf")))
    ['0-30', '30-60', '60-90', '>90']
    """
    edges = _check_bins(edges)

    def fmt(x: float) -> str:
        return f"{x:g}"

    return [f">{fmt(a)}" if math.isinf(b) else f"{fmt(a)}-{fmt(b)}" for a, b in itertools.pairwise(edges)]


def default_depth(camera: Any, gt_kind: Depth = "zdepth") -> Depth:
    """``"zdepth"`` for a pinhole camera, ``"raydist"`` for any other camera, ``gt_kind`` with none."""
    if camera is None:
        return gt_kind
    cameras = camera if isinstance(camera, (list, tuple)) else [camera]
    from tokenadapt.fisheye import Pinhole

    return "zdepth" if all(isinstance(c, Pinhole) for c in cameras) else "raydist"


def pixel_angles(camera: Any = None, rays: torch.Tensor | None = None, *, batch: int | None = None,
                 size: tuple[int, int] | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The cosine and angle of every pixel's ray to the optical axis, from a camera or from rays.

    Args:
        camera: a ``tokenadapt.fisheye`` camera (one, batched ``(B,)``, or a list of ``B``).
        rays: instead of ``camera``: rays ``(H, W, 3)`` or ``(B, H, W, 3)``, any length; zero or
            non-finite rays mean "no ray".
        batch: expand to this many images.
        size: the images' ``(H, W)``, checked against the camera's.

    Returns:
        ``(cos, degrees, has_ray)``, each ``(B, H, W)`` (``(H, W)`` when neither ``batch`` nor a
        batched source is given); float64, float64, bool.
    """
    if (camera is None) == (rays is None):
        raise ValueError("pass exactly one of camera= and rays= to know each pixel's angle")
    if camera is not None:
        rays, has_ray = _camera_rays(camera, size)
    else:
        if not isinstance(rays, torch.Tensor) or rays.ndim not in (3, 4) or rays.shape[-1] != 3:
            shape = tuple(rays.shape) if isinstance(rays, torch.Tensor) else type(rays).__name__
            raise ValueError(f"rays has shape {shape}; expected (H, W, 3) or (B, H, W, 3)")
        rays = rays.double()
        norm = rays.norm(dim=-1)
        has_ray = torch.isfinite(rays).all(-1) & (norm > 0)
        rays = torch.where(has_ray[..., None], rays / torch.where(has_ray, norm, 1.0)[..., None], 0.0)
    if size is not None and tuple(rays.shape[-3:-1]) != tuple(size):
        raise ValueError(f"the rays cover {tuple(rays.shape[-3:-1])} pixels but the images are {tuple(size)} (H, W); "
                         "give the camera of the images as scored")
    if batch is not None:
        if rays.ndim == 4 and rays.shape[0] not in (1, batch):
            raise ValueError(f"{rays.shape[0]} cameras/rays for a batch of {batch} images; give one or {batch}")
        rays, has_ray = rays.expand(batch, *rays.shape[-3:]), has_ray.expand(batch, *has_ray.shape[-2:])
    unit = torch.where(has_ray[..., None], rays, torch.tensor([0.0, 0.0, 1.0], dtype=rays.dtype, device=rays.device))
    cos = unit[..., 2].clamp(-1.0, 1.0)
    # atan2 keeps full precision near 0 and 180 degrees, where acos loses it; rounding to 1e-9
    # degrees puts a ray that sits on a bin edge (up to float noise) in the bin that starts there.
    degrees = torch.rad2deg(torch.atan2(torch.hypot(unit[..., 0], unit[..., 1]), unit[..., 2]))
    return cos, torch.round(degrees * 1e9) / 1e9, has_ray


def _camera_rays(camera: Any, size: tuple[int, int] | None) -> tuple[torch.Tensor, torch.Tensor]:
    from tokenadapt.fisheye import Camera, pixel_rays

    cameras = list(camera) if isinstance(camera, (list, tuple)) else [camera]
    for c in cameras:
        if not isinstance(c, Camera):
            raise TypeError(f"camera={c!r}; expected a tokenadapt.fisheye camera (or a list of them)")
        if size is not None and (c.height, c.width) != tuple(size):
            raise ValueError(f"the camera is {c.height}x{c.width} (H x W) but the images are {size[0]}x{size[1]}; "
                             "give the camera of the images as scored")
    pairs = [pixel_rays(c.to(dtype=torch.float64)) for c in cameras]
    if len(pairs) == 1:
        return pairs[0]
    return torch.stack([r for r, _ in pairs]), torch.stack([v for _, v in pairs])


def to_depth(gt: torch.Tensor, *, gt_kind: Depth, depth: Depth, cos: torch.Tensor | None,
             has_ray: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Ground truth in the compared form, and where that form is defined.

    Args:
        gt: ground truth ``(..., H, W)`` stored as ``gt_kind``.
        gt_kind: ``"raydist"`` or ``"zdepth"``.
        depth: the form wanted.
        cos: the cosine of each pixel's ray to the axis, ``gt``'s shape; needed to convert, and to
            find the pixels where z-depth is undefined; ``None`` when unknown.
        has_ray: where the camera has a ray; ``None``: everywhere.

    Returns:
        ``(values, defined)``: values 0 where not ``defined``; z-depth is defined within 90 degrees
        of the axis (``cos > 1e-6``), ray distance everywhere (converted from z-depth: within 90).

    >>> z, ok = to_depth(torch.tensor([2.0, 2.0, 2.0]), gt_kind="raydist", depth="zdepth",
    ...                  cos=torch.tensor([1.0, 0.5, -0.5]))
    >>> z.tolist(), ok.tolist()
    ([2.0, 1.0, 0.0], [True, True, False])
    """
    for name, value in (("gt_kind", gt_kind), ("depth", depth)):
        if value not in DEPTHS:
            raise ValueError(f"{name}={value!r}; expected one of {DEPTHS}")
    if cos is None and gt_kind != depth:
        raise ValueError(f"the ground truth is {gt_kind} but depth={depth!r} is compared: converting needs each "
                         f"pixel's ray; pass camera= or rays=, or compare depth={gt_kind!r}")
    gt = gt.double()
    defined = torch.ones_like(gt, dtype=torch.bool) if has_ray is None else has_ray.clone()
    if cos is not None and (depth == "zdepth" or gt_kind == "zdepth"):
        defined &= cos > _COS_EPS  # z-depth exists only in front of the image plane
    if gt_kind == depth:
        values = gt
    elif depth == "zdepth":
        values = gt * cos
    else:
        values = gt / torch.where(defined, cos, torch.ones_like(cos))
    return torch.where(defined, values, torch.zeros_like(values)), defined
