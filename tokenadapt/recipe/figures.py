"""One comparison figure per sample: input | ground truth | each variant, and its error map below."""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np
import torch

from tokenadapt.recipe.files import atomic_write

__all__ = ["save_comparison"]


def _matplotlib() -> tuple[type, type]:
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as err:  # pragma: no cover - exercised only without the extra
        raise ImportError("figures need matplotlib; install it with pip install 'tokenadapt[recipe]'") from err
    return Figure, FigureCanvasAgg


def save_comparison(
    path: str | os.PathLike[str],
    image: torch.Tensor,
    gt: torch.Tensor,
    valid: torch.Tensor,
    predictions: dict[str, torch.Tensor],
    *,
    title: str = "",
) -> Path:
    """Write a PNG: top row input, ground truth and each aligned prediction; bottom row AbsRel maps.

    Uses matplotlib's Agg canvas directly, so it never touches pyplot's global backend.

    Args:
        path: the PNG to write (atomically).
        image: ``(3, H, W)`` in ``[0, 1]``.
        gt: ground-truth depth ``(H, W)``.
        valid: boolean ``(H, W)``; invalid pixels show blank in the error maps.
        predictions: variant name -> aligned depth ``(H, W)`` in metres.
        title: a line above the figure (e.g. the sample's name).
    """
    figure_cls, canvas_cls = _matplotlib()
    gt_np = gt.float().cpu().numpy()
    valid_np = valid.cpu().numpy().astype(bool)
    shown = gt_np[valid_np]
    vmin, vmax = (float(np.percentile(shown, 2)), float(np.percentile(shown, 98))) if shown.size else (0.0, 1.0)
    columns = 2 + len(predictions)
    fig = figure_cls(figsize=(2.6 * columns, 5.0), dpi=100)
    canvas_cls(fig)
    axes = fig.subplots(2, columns, squeeze=False)
    for ax in axes.flat:
        ax.set_axis_off()
    axes[0, 0].imshow(image.permute(1, 2, 0).clamp(0, 1).cpu().numpy())
    axes[0, 0].set_title("input", fontsize=9)
    axes[0, 1].imshow(np.where(valid_np, gt_np, np.nan), cmap="magma_r", vmin=vmin, vmax=vmax)
    axes[0, 1].set_title("ground truth", fontsize=9)
    for col, (name, depth) in enumerate(predictions.items(), start=2):
        depth_np = depth.float().cpu().numpy()
        axes[0, col].imshow(depth_np, cmap="magma_r", vmin=vmin, vmax=vmax)
        axes[0, col].set_title(name, fontsize=9)
        error = np.where(valid_np, np.abs(depth_np - gt_np) / np.maximum(gt_np, 1e-6), np.nan)
        axes[1, col].imshow(error, cmap="inferno", vmin=0.0, vmax=0.5)
        axes[1, col].set_title(f"AbsRel error, {name}", fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    return atomic_write(path, lambda f: f.write(buffer.getvalue()), mkdir=True)
