"""Evaluate a depth model on a fisheye benchmark: the base model against one or more token files.

For each variant (``base``, then one per token file, then baselines such as ``rectify``) every
image is predicted and scored with the protocol of :mod:`~tokenadapt.recipe.protocol` (through
:func:`~tokenadapt.recipe.score.compare`): ray distance through a fisheye camera and z-depth through
a pinhole by default, ground truth converted with the dataset's camera, alignment fitted per image in
the matching inverse depth, metrics over the image and by angle from the optical axis. With
``legacy=True`` every image is also scored the old way (z-depth disparity, whole frame), as a
labelled column for comparison. Results are written as ``metrics.json``, ``metrics.md`` and one
figure per sample under ``figures/``.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.utils.data import Dataset

from tokenadapt.models.base import DepthAdapter
from tokenadapt.models.lookup import as_adapter
from tokenadapt.recipe.data import DatasetMeta, DepthDataset
from tokenadapt.recipe.files import save_json, save_text
from tokenadapt.recipe.predict import infer
from tokenadapt.recipe.protocol import DEFAULT_DEPTH_CAP, Depth, ProtocolName, ScoreOptions
from tokenadapt.recipe.report import EvalReport
from tokenadapt.recipe.score import compare, mean_scores
from tokenadapt.recipe.token_files import base_model, check_token_files, with_token_file

__all__ = ["EvalReport", "evaluate", "evaluate_adapter"]

Predictor = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]  # images -> (native, covered)
BASELINES = ("rectify",)
_LEGACY_KEYS = ("abs_rel", "rmse", "delta1", "delta2", "delta3", "valid_pixels")


def _batches(dataset: Dataset, batch_size: int) -> Iterator[dict[str, Any]]:
    # Consecutive items of one size share a batch; a size change starts a new one.
    pending: list[dict[str, Any]] = []
    for index in range(len(dataset)):  # type: ignore[arg-type]
        item = dataset[index]
        if pending and (len(pending) == batch_size or item["image"].shape != pending[0]["image"].shape):
            yield _stack(pending)
            pending = []
        pending.append(item)
    if pending:
        yield _stack(pending)


def _stack(items: list[dict[str, Any]]) -> dict[str, Any]:
    return {
        "image": torch.stack([i["image"] for i in items]),
        "depth": torch.stack([i["depth"] for i in items]),
        "mask": torch.stack([i["mask"] for i in items]),
        "stem": [i["stem"] for i in items],
    }


def _meta_camera(meta: DatasetMeta, size: Sequence[int]) -> Any:
    if meta.camera is None:
        return None
    from tokenadapt.recipe.data import camera_from_dict

    return camera_from_dict(meta.camera, height=int(size[0]), width=int(size[1]))


def evaluate_adapter(
    adapter: DepthAdapter,
    dataset: Dataset,
    *,
    meta: DatasetMeta | None = None,
    options: ScoreOptions | None = None,
    camera: Any = None,
    legacy: bool = False,
    size: tuple[int, int] | None = None,
    batch_size: int = 1,
    keep: int = 0,
    predictor: Predictor | None = None,
    **overrides: Any,
) -> tuple[list[dict[str, Any]], dict[str, dict[str, torch.Tensor]]]:
    """Score the model as it is now (no token handling) on every item of ``dataset``.

    Items are dicts as :class:`DepthDataset` yields. The model's ``takes_intrinsics`` attribute, when
    true, makes a metric model's default alignment ``"none"``.

    Args:
        adapter: the depth model.
        dataset: items ``{"image": (3, H, W), "depth": (H, W), "mask": (H, W), "stem": str}``.
        meta: the dataset's declarations (``depth_kind``, camera); ``None`` = z-depth ground truth.
        options: the protocol (:class:`~tokenadapt.recipe.protocol.ScoreOptions`); its fields may
            also be given as keywords (``depth=``, ``alignment=``, ``depth_cap=``, ``angle_bins=``, ...).
        camera: the images' camera; ``None`` = ``meta.camera`` (no camera: no angle bins).
        legacy: also score each image with the old protocol (``row["legacy"]``).
        size: run the model at this ``(h, w)``; ``None`` = each image's nearest valid size.
        batch_size: images per forward pass (consecutive images of one size).
        keep: keep the aligned predictions of the first ``keep`` images (for figures).
        predictor: ``(images (B, 3, H, W)) -> (native (B, H, W), covered (B, H, W) bool)``
            replacing the model call (baselines); ``None`` runs the model.

    Returns:
        ``(rows, kept)``: one row per image (:mod:`~tokenadapt.recipe.score`, with ``"stem"``), and
        for the kept images ``{stem: {"image", "gt", "valid", "pred"}}`` (ground truth as compared).

    Raises:
        ValueError: bad options, or no image of the dataset has a pixel that can be scored.
    """
    meta = meta or DatasetMeta()
    opts = (options or ScoreOptions()).with_overrides(**overrides)
    if not isinstance(batch_size, int) or isinstance(batch_size, bool) or batch_size < 1:
        raise ValueError(f"batch_size={batch_size!r}; expected a positive int")
    intrinsics = bool(getattr(adapter, "takes_intrinsics", False))
    old = ScoreOptions(protocol="legacy-zdisparity", alignment=opts.alignment, angle_bins=(),
                       depth_cap=opts.depth_cap, min_depth=opts.min_depth, max_depth=opts.max_depth)
    rows: list[dict[str, Any]] = []
    kept: dict[str, dict[str, torch.Tensor]] = {}
    with torch.no_grad():
        for batch in _batches(dataset, batch_size):
            images = batch["image"].to(adapter.device)
            gt = batch["depth"].to(adapter.device).float()
            if camera is None and meta.camera is not None:  # built once, at the first batch
                camera = _meta_camera(meta, gt.shape[-2:])
            native, covered = (infer(adapter, images, size=size), None) if predictor is None else predictor(images)
            common = dict(output_kind=adapter.output_kind, gt_kind=meta.depth_kind, camera=camera,
                          intrinsics=intrinsics, covered=covered)
            result = compare(native.float(), gt, batch["mask"].to(gt.device), options=opts, **common)
            past = None
            if legacy and (camera is not None or meta.depth_kind == "zdepth"):
                past = compare(native.float(), gt, batch["mask"].to(gt.device), options=old, **common).rows
            for i, row in enumerate(result.rows):
                stem = batch["stem"][i]
                if past is not None:
                    row["legacy"] = {k: past[i][k] for k in _LEGACY_KEYS}
                rows.append({"stem": stem, **row})
                if len(kept) < keep:
                    kept[stem] = {"image": images[i].cpu(), "gt": result.gt[i].cpu(), "valid": result.valid[i].cpu(),
                                  "pred": result.depth[i].cpu()}
    _check_scored(rows, dataset, opts)
    return rows, kept


def _check_scored(rows: list[dict[str, Any]], dataset: Dataset, opts: ScoreOptions) -> None:
    """Refuse a set with no pixel to score (a table of NaN is no result); name the images that have none."""
    empty = [r["stem"] for r in rows if not r["valid_pixels"] > 0]
    if not empty:
        return
    where = getattr(dataset, "root", None)
    named = f"{type(dataset).__name__} {str(where)!r}" if where is not None else type(dataset).__name__
    if len(empty) == len(rows):
        raise ValueError(
            f"no pixel of the {len(rows)} image(s) of {named} can be scored (e.g. {', '.join(empty[:3])}; "
            f"{sum(r['undefined_pixels'] for r in rows)} where the compared depth is undefined); check the ground "
            f"truth (0 / negative / NaN = no measurement), the masks, min_depth={opts.min_depth} and max_depth / "
            f"depth_cap, or compare depth='raydist' past 90 degrees"
        )
    warnings.warn(f"{len(empty)} of {len(rows)} image(s) of {named} have no pixel that can be scored (e.g. "
                  f"{', '.join(empty[:3])}); they are left out of the means", stacklevel=3)


def _summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    mean = mean_scores(rows)
    olds = [r["legacy"] for r in rows if r.get("legacy") is not None]
    if olds:
        mean["legacy"] = mean_scores([{**o, "scored": o["valid_pixels"] > 0} for o in olds])
        mean["legacy"].pop("bins", None)
    return {"mean": mean, "images": rows}


def _variant_names(files: Sequence[Path]) -> list[str]:
    names: list[str] = []
    for file in files:
        name = f"+tokens:{file.stem}"
        while name in names or name == "base":
            name += "'"
        names.append(name)
    return names


def evaluate(
    model: DepthAdapter | nn.Module | str | os.PathLike[str],
    data: str | os.PathLike[str] | Dataset,
    *,
    tokens: str | os.PathLike[str] | Sequence[str | os.PathLike[str]] | None = None,
    allow_other_model: bool = False,
    out_dir: str | os.PathLike[str] | None = None,
    depth: Depth | None = None,
    alignment: str | None = None,
    protocol: ProtocolName = "sound",
    angle_bins: Sequence[float] | None = None,
    max_angle: float | None = None,
    legacy: bool = True,
    depth_cap: float | None = None,
    min_depth: float | None = None,
    max_depth: float | None = None,
    baselines: Sequence[str] = (),
    size: tuple[int, int] | None = None,
    batch_size: int = 1,
    num_figures: int = 4,
    device: torch.device | str | None = None,
) -> EvalReport:
    """Evaluate the base model and each token file on a dataset; optionally write the report.

    Args:
        model: an adapter, a depth model, or a local Hugging Face checkpoint directory.
        data: an evaluation folder (format: :mod:`tokenadapt.recipe.data`) or a dataset of the
            same items.
        tokens: token file(s); each is loaded, scored and removed again. A model that already
            carries tokens is scored as ``base`` (tokens disabled) and ``+tokens`` (as it is).
        allow_other_model: load token files saved from another model class or backend family
            (a deliberate transfer; see ``load_calibration_tokens``).
        out_dir: where ``metrics.json``, ``metrics.md`` and ``figures/`` go; ``None`` writes nothing.
        depth: ``"raydist"`` or ``"zdepth"``; ``None`` = ray distance for a fisheye camera, z-depth
            for a pinhole, the ground truth's form when dataset.json has no camera.
        alignment: ``"none"`` / ``"median"`` / ``"scale"`` / ``"scale_shift"``; ``None`` =
            ``"scale_shift"`` for relative models, ``"scale"`` for metric ones, ``"none"`` for a model
            that takes the intrinsics.
        protocol: ``"sound"`` or ``"legacy-zdisparity"`` (the old protocol as the main one).
        angle_bins: bin edges in degrees from the axis; ``None`` = 0-30, 30-60, 60-90, >90 when
            dataset.json has a camera; ``()`` = none.
        max_angle: leave out pixels further than this from the axis (degrees).
        legacy: add the old protocol's AbsRel and delta1 as a labelled column.
        depth_cap: the largest aligned depth in metres; ``None`` = dataset.json's ``depth_cap``,
            else 80.
        min_depth: smallest ground-truth depth scored; ``None`` = dataset.json's (1 mm).
        max_depth: largest ground-truth depth scored; ``None`` = ``depth_cap``.
        baselines: extra variants: ``"rectify"`` (undistort, predict, warp back; needs the
            dataset's camera).
        size: run the model at this ``(h, w)``; ``None`` = each image's nearest valid size.
        batch_size: images per forward pass.
        num_figures: figures for the first N samples.
        device: run on this device (the model is moved there).

    Returns:
        The :class:`EvalReport`.
    """
    files = check_token_files(tokens)
    unknown = sorted(set(baselines) - set(BASELINES))
    if unknown:
        raise ValueError(f"baselines={unknown!r} are unknown; expected some of {BASELINES}")
    if out_dir is not None and Path(out_dir).exists() and not Path(out_dir).is_dir():
        raise FileExistsError(f"out_dir {str(out_dir)!r} is a file; give a folder for metrics.json and the figures")
    dataset = DepthDataset(data) if isinstance(data, (str, os.PathLike)) else data
    adapter = as_adapter(model)  # a path model loads once the inputs are known to be fine
    meta = getattr(dataset, "meta", None) or DatasetMeta()
    if "rectify" in baselines and meta.camera is None:
        raise ValueError("the rectify baseline needs the dataset's camera; add \"camera\" to dataset.json")
    opts = ScoreOptions(depth=depth, alignment=alignment, protocol=protocol,  # type: ignore[arg-type]
                        angle_bins=None if angle_bins is None else tuple(angle_bins), max_angle=max_angle,
                        depth_cap=depth_cap if depth_cap is not None else (meta.depth_cap or DEFAULT_DEPTH_CAP),
                        min_depth=min_depth if min_depth is not None else meta.min_depth, max_depth=max_depth)
    camera = None
    if meta.camera is not None:
        from tokenadapt.recipe.data import camera_from_dict

        camera = camera_from_dict(meta.camera)  # its size is checked against each image when scoring
    if device is not None:
        adapter.model.to(device)
    common = dict(meta=meta, options=opts, camera=camera, legacy=legacy and protocol == "sound", size=size,
                  batch_size=batch_size, keep=num_figures if out_dir is not None else 0)
    report = EvalReport(settings={"model": type(adapter.model).__name__, "output_kind": adapter.output_kind,
                                  "depth_kind": meta.depth_kind, "images": len(dataset),  # type: ignore[arg-type]
                                  "tokens": [str(f) for f in files]})
    figures: dict[str, dict[str, Any]] = {}

    def run(name: str, **extra: Any) -> None:
        rows, kept = evaluate_adapter(adapter, dataset, **common, **extra)  # type: ignore[arg-type]
        report.variants[name] = _summary(rows)
        for stem, sample in kept.items():
            figures.setdefault(stem, {k: v for k, v in sample.items() if k != "pred"}).setdefault("preds", {})
            figures[stem]["preds"][name] = sample["pred"]

    attached = _has_tokens(adapter)
    with base_model(adapter):
        run("base")
    if attached:
        run("+tokens")
    for name, file in zip(_variant_names(files), files):
        with with_token_file(adapter, file, allow_other_model):
            run(name)
    if "rectify" in baselines:
        from tokenadapt.recipe.baselines import RectifyPredictor

        with base_model(adapter):
            run("rectify", predictor=RectifyPredictor(adapter, meta.camera, size=size))
    report.settings.update(_settings(opts, adapter, meta, camera, report))
    if out_dir is not None:
        _write(Path(out_dir), report, figures)
    return report


def _settings(opts: ScoreOptions, adapter: DepthAdapter, meta: DatasetMeta, camera: Any,
              report: EvalReport) -> dict[str, Any]:
    """The protocol as resolved for this dataset and model, for the report."""
    base = report.variants["base"]["mean"]
    has_bins = bool(base.get("bins"))
    return {**opts.to_dict(), "depth": opts.resolved_depth(camera, meta.depth_kind),
            "alignment": opts.resolved_alignment(adapter.output_kind,
                                                 intrinsics=bool(getattr(adapter, "takes_intrinsics", False))),
            "angle_bins": list(base.get("bins", {})) if has_bins else [],
            "angle_bins_note": "" if has_bins else "no camera in dataset.json: no angle bins",
            "undefined_pixels": base.get("undefined_pixels", 0),
            "averaging": "per image, then the mean over images (each image weighs one); a bin's mean is over "
                         "the images with pixels in it",
            "legacy": "z-depth disparity, old default alignment, whole frame" if base.get("legacy") else None}


def _has_tokens(adapter: DepthAdapter) -> bool:
    from tokenadapt.tokens import get_calibration_tokens

    return get_calibration_tokens(adapter.model) is not None


def _write(out: Path, report: EvalReport, figures: dict[str, dict[str, Any]]) -> None:
    from tokenadapt.recipe.figures import save_comparison

    save_json(out / "metrics.json", report.to_dict())
    save_text(out / "metrics.md", report.to_markdown())
    for stem, sample in figures.items():
        save_comparison(out / "figures" / f"{stem}.png", sample["image"], sample["gt"], sample["valid"],
                        sample["preds"], title=stem)
