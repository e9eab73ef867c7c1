"""Evaluate a depth model on a fisheye benchmark: the base model against one or more token files.

For each variant (``base``, then one per token file, then baselines such as ``rectify``) every
image is predicted, aligned to the ground truth (:mod:`~tokenadapt.recipe.align`) and scored
(:mod:`~tokenadapt.recipe.metrics`). Results are written as ``metrics.json``, ``metrics.md`` and
one figure per sample under ``figures/``.

Ground truth stored as ray distance is turned into z-depth with the dataset's camera before
scoring (``depth_space="zdepth"``, the default): a perspective model, and a model taught by
calibration tokens to match it, predicts z-depth. ``depth_space="native"`` scores against the
ground truth as stored.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal, Sequence

import torch
from torch import nn
from torch.utils.data import Dataset

from tokenadapt.models.base import DepthAdapter
from tokenadapt.models.lookup import as_adapter
from tokenadapt.recipe.files import atomic_write, save_json
from tokenadapt.recipe.token_files import base_model, check_token_files, with_token_file
from tokenadapt.recipe.align import ALIGNMENTS, Alignment, align, default_alignment
from tokenadapt.recipe.data import DatasetMeta, DepthDataset
from tokenadapt.recipe.metrics import METRIC_NAMES, batch_metrics, mean_metrics, valid_mask
from tokenadapt.recipe.predict import infer

__all__ = ["EvalReport", "evaluate", "evaluate_adapter", "zdepth_ground_truth"]

DEFAULT_DEPTH_CAP = 80.0
Predictor = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]  # images -> (native, covered)
DepthSpace = Literal["zdepth", "native"]
BASELINES = ("rectify",)


@dataclass
class EvalReport:
    """Metrics per variant: ``variants[name] = {"mean": {...}, "images": [{"stem", ...}, ...]}``."""

    variants: dict[str, dict[str, Any]] = field(default_factory=dict)
    settings: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"settings": self.settings, "variants": self.variants}

    def to_markdown(self) -> str:
        """A table, one row per variant, of the metrics averaged over images."""
        header = "| variant | AbsRel ↓ | RMSE ↓ | δ1 ↑ | δ2 ↑ | δ3 ↑ | images |"
        lines = [header, "|" + "---|" * 7]
        for name, result in self.variants.items():
            mean = result["mean"]
            cells = [f"{mean[m]:.4f}" for m in METRIC_NAMES]
            if "uncovered" in mean:
                name = f"{name} ({100 * mean['uncovered']:.1f}% uncovered)"
            lines.append(f"| {name} | " + " | ".join(cells) + f" | {mean['images']} |")
        return "\n".join(lines) + "\n"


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


def zdepth_ground_truth(depth: torch.Tensor, meta: DatasetMeta, camera: Any = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Ground truth as z-depth ``(B, H, W)``, and where it is defined (``(B, H, W)`` bool).

    Ray distance ``r`` becomes ``z = r * cos(theta)`` with the camera's pixel rays; pixels whose ray
    points sideways or backwards (beyond 90 degrees off the axis) have no z-depth. ``camera``
    (a ``tokenadapt.fisheye`` camera) saves rebuilding it from ``meta.camera`` on every call.
    """
    if meta.depth_kind == "zdepth":
        return depth, torch.ones_like(depth, dtype=torch.bool)
    if camera is None and meta.camera is None:
        raise ValueError(
            "the ground truth is ray distance (depth_kind='raydist') but dataset.json has no camera to turn "
            "it into z-depth; add \"camera\": {...} to dataset.json, or evaluate with depth_space='native'"
        )
    from tokenadapt.fisheye import raydist_to_zdepth
    from tokenadapt.recipe.data import camera_from_dict

    if camera is None:
        camera = camera_from_dict(meta.camera, height=depth.shape[-2], width=depth.shape[-1])
    zdepth, has_z = raydist_to_zdepth(depth, camera)  # negative behind the camera
    return zdepth.clamp_min(0), has_z & (zdepth > 0)


def evaluate_adapter(
    adapter: DepthAdapter,
    dataset: Dataset,
    *,
    meta: DatasetMeta | None = None,
    alignment: Alignment | None = None,
    depth_cap: float | None = DEFAULT_DEPTH_CAP,
    min_depth: float = 1e-3,
    max_depth: float | None = None,
    depth_space: DepthSpace = "zdepth",
    size: tuple[int, int] | None = None,
    batch_size: int = 1,
    keep: int = 0,
    predictor: Predictor | None = None,
) -> tuple[list[dict[str, Any]], dict[str, dict[str, torch.Tensor]]]:
    """Score the model as it is now (no token handling) on every item of ``dataset``.

    The trainer's validation calls this directly. Items are dicts as :class:`DepthDataset` yields.

    Args:
        adapter: the depth model.
        dataset: items ``{"image": (3, H, W), "depth": (H, W), "mask": (H, W), "stem": str}``.
        meta: the dataset's declarations (``depth_kind``, camera); ``None`` = z-depth ground truth.
        alignment: ``"none"``, ``"median"``, ``"scale_shift"``; ``None`` picks by output kind.
        depth_cap: the largest aligned depth (metres).
        min_depth: smallest ground-truth depth scored.
        max_depth: largest ground-truth depth scored; ``None`` = ``depth_cap``.
        depth_space: ``"zdepth"`` (ray-distance ground truth converted) or ``"native"``.
        size: run the model at this ``(h, w)``; ``None`` = each image's nearest valid size.
        batch_size: images per forward pass (consecutive images of one size).
        keep: keep the aligned predictions of the first ``keep`` images (for figures).
        predictor: ``(images (B, 3, H, W)) -> (native (B, H, W), covered (B, H, W) bool)``
            replacing the model call (baselines); ``None`` runs the model.

    Returns:
        ``(rows, kept)``: one metrics dict per image (with ``"stem"``), and for the kept images
        ``{stem: {"image", "gt", "valid", "pred"}}``.
    """
    meta = meta or DatasetMeta()
    method = alignment or default_alignment(adapter.output_kind)
    if method not in ALIGNMENTS:
        raise ValueError(f"alignment={method!r}; expected one of {ALIGNMENTS} or None")
    if depth_space not in ("zdepth", "native"):
        raise ValueError(f"depth_space={depth_space!r}; expected 'zdepth' or 'native'")
    if not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size={batch_size!r}; expected a positive int")
    rows: list[dict[str, Any]] = []
    kept: dict[str, dict[str, torch.Tensor]] = {}
    camera = None  # built from meta.camera once, at the first batch that needs it
    with torch.no_grad():
        for batch in _batches(dataset, batch_size):
            images = batch["image"].to(adapter.device)
            gt = batch["depth"].to(adapter.device).float()
            defined = torch.ones_like(gt, dtype=torch.bool)
            if depth_space == "zdepth" and meta.depth_kind == "raydist":
                if camera is None and meta.camera is not None:
                    from tokenadapt.recipe.data import camera_from_dict

                    camera = camera_from_dict(meta.camera, height=gt.shape[-2], width=gt.shape[-1])
                gt, defined = zdepth_ground_truth(gt, meta, camera)
            if predictor is None:
                native, covered = infer(adapter, images, size=size), None
            else:
                native, covered = predictor(images)
            valid = valid_mask(gt, batch["mask"].to(gt.device) & defined, min_depth=min_depth,
                               max_depth=max_depth if max_depth is not None else depth_cap)
            scored = valid if covered is None else valid & covered
            depth = align(native.float(), gt, scored, output_kind=adapter.output_kind, method=method,
                          depth_cap=depth_cap)
            for i, metrics in enumerate(batch_metrics(depth, gt, scored)):
                stem = batch["stem"][i]
                if covered is not None:
                    metrics["uncovered"] = 1.0 - float(scored[i].sum()) / max(int(valid[i].sum()), 1)
                rows.append({"stem": stem, **metrics})
                if len(kept) < keep:
                    kept[stem] = {"image": images[i].cpu(), "gt": gt[i].cpu(), "valid": valid[i].cpu(),
                                  "pred": depth[i].cpu()}
    return rows, kept


def _summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    mean = mean_metrics(rows)
    if rows and "uncovered" in rows[0]:
        mean["uncovered"] = sum(r["uncovered"] for r in rows) / len(rows)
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
    out_dir: str | os.PathLike[str] | None = None,
    alignment: Alignment | None = None,
    depth_cap: float | None = None,
    min_depth: float | None = None,
    max_depth: float | None = None,
    depth_space: DepthSpace = "zdepth",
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
        out_dir: where ``metrics.json``, ``metrics.md`` and ``figures/`` go; ``None`` writes nothing.
        alignment: ``"none"`` / ``"median"`` / ``"scale_shift"``; ``None`` = ``"none"`` for metric
            models and ``"scale_shift"`` (MiDaS protocol) for relative ones.
        depth_cap: the largest aligned depth in metres; ``None`` = dataset.json's ``depth_cap``,
            else 80.
        min_depth: smallest ground-truth depth scored; ``None`` = dataset.json's (1 mm).
        max_depth: largest ground-truth depth scored; ``None`` = ``depth_cap``.
        depth_space: ``"zdepth"`` or ``"native"`` (see the module docstring).
        baselines: extra variants: ``"rectify"`` (undistort, predict, warp back; needs the
            dataset's camera).
        size: run the model at this ``(h, w)``; ``None`` = each image's nearest valid size.
        batch_size: images per forward pass.
        num_figures: figures for the first N samples.
        device: run on this device (the model is moved there).

    Returns:
        The :class:`EvalReport`.
    """
    adapter = as_adapter(model)
    files = check_token_files(tokens)
    unknown = sorted(set(baselines) - set(BASELINES))
    if unknown:
        raise ValueError(f"baselines={unknown!r} are unknown; expected some of {BASELINES}")
    dataset = DepthDataset(data) if isinstance(data, (str, os.PathLike)) else data
    meta = getattr(dataset, "meta", None) or DatasetMeta()
    if "rectify" in baselines and meta.camera is None:
        raise ValueError("the rectify baseline needs the dataset's camera; add \"camera\" to dataset.json")
    if device is not None:
        adapter.model.to(device)
    cap = depth_cap if depth_cap is not None else (meta.depth_cap or DEFAULT_DEPTH_CAP)
    settings = {
        "model": type(adapter.model).__name__, "output_kind": adapter.output_kind,
        "alignment": alignment or default_alignment(adapter.output_kind), "depth_cap": cap,
        "min_depth": min_depth if min_depth is not None else meta.min_depth, "max_depth": max_depth,
        "depth_space": depth_space, "depth_kind": meta.depth_kind, "images": len(dataset),  # type: ignore[arg-type]
        "tokens": [str(f) for f in files],
    }
    common = dict(meta=meta, alignment=alignment, depth_cap=cap, min_depth=settings["min_depth"],
                  max_depth=max_depth, depth_space=depth_space, size=size, batch_size=batch_size,
                  keep=num_figures if out_dir is not None else 0)
    report = EvalReport(settings=settings)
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
        with with_token_file(adapter, file):
            run(name)
    if "rectify" in baselines:
        from tokenadapt.recipe.baselines import RectifyPredictor

        with base_model(adapter):
            run("rectify", predictor=RectifyPredictor(adapter, meta.camera, size=size))
    if out_dir is not None:
        _write(Path(out_dir), report, figures)
    return report


def _has_tokens(adapter: DepthAdapter) -> bool:
    from tokenadapt.tokens import get_calibration_tokens

    return get_calibration_tokens(adapter.model) is not None


def _write(out: Path, report: EvalReport, figures: dict[str, dict[str, Any]]) -> None:
    from tokenadapt.recipe.figures import save_comparison

    save_json(out / "metrics.json", report.to_dict())
    text = report.to_markdown()
    atomic_write(out / "metrics.md", lambda f: f.write(text.encode()), mkdir=True)
    for stem, sample in figures.items():
        save_comparison(out / "figures" / f"{stem}.png", sample["image"], sample["gt"], sample["valid"],
                        sample["preds"], title=stem)
