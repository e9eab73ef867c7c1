"""Inference: images in, depth maps out (``.npy`` and a colorized ``.png``), with or without tokens.

Prediction never needs the camera's intrinsics: calibration tokens are trained across many
fisheye cameras, so the same tokens serve any of them.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from tokenadapt.models.base import DepthAdapter, OutputKind
from tokenadapt.models.lookup import as_adapter
from tokenadapt.recipe.data import IMAGE_EXTENSIONS, load_image, require_pil
from tokenadapt.recipe.files import save_npy, save_png
from tokenadapt.recipe.token_files import check_token_files, with_token_file

__all__ = ["colorize", "infer", "plan_outputs", "predict"]


def infer(adapter: DepthAdapter, images: torch.Tensor, *, size: tuple[int, int] | None = None) -> torch.Tensor:
    """Predict at a size the model accepts, returned at the images' own size.

    Args:
        adapter: the depth model.
        images: ``(B, 3, H, W)`` in ``[0, 1]``, any ``H, W``.
        size: the ``(h, w)`` the model runs at; ``None`` picks the nearest valid size
            (:meth:`DepthAdapter.valid_size`), i.e. ``(H, W)`` itself when it fits.

    Returns:
        The native prediction ``(B, H, W)`` (disparity or depth, see ``adapter.output_kind``).
        Gradients flow; wrap the call in ``torch.no_grad()`` for inference.
    """
    height, width = images.shape[-2:]
    target = tuple(size) if size is not None else adapter.valid_size(height, width)
    x = images
    if target != (height, width):
        x = F.interpolate(images, size=target, mode="bilinear", align_corners=False, antialias=True)
    out = adapter(x)  # (B, h, w)
    if target != (height, width):
        out = F.interpolate(out[:, None], size=(height, width), mode="bilinear", align_corners=False)[:, 0]
    return out


def colorize(prediction: np.ndarray, *, kind: OutputKind = "disparity", cmap: str = "magma") -> np.ndarray:
    """A ``(H, W)`` prediction as an RGB ``uint8`` image ``(H, W, 3)``; near is bright.

    Values are stretched between their 2nd and 98th percentiles (of disparity, i.e. ``1 / depth``
    for ``kind="depth"``), so the picture does not depend on the prediction's scale.

    >>> colorize(np.array([[1.0, 2.0], [3.0, 4.0]])).shape
    (2, 2, 3)
    """
    from matplotlib import colormaps

    values = np.asarray(prediction, dtype=np.float64)
    if kind == "depth":
        values = 1.0 / np.clip(values, 1e-6, None)
    finite = values[np.isfinite(values)]
    low, high = (np.percentile(finite, [2, 98]) if finite.size else (0.0, 1.0))
    scaled = np.clip((values - low) / max(high - low, 1e-12), 0, 1)
    rgb = colormaps[cmap](np.nan_to_num(scaled))[..., :3]
    return (rgb * 255 + 0.5).astype(np.uint8)


def plan_outputs(
    inputs: str | os.PathLike[str] | Sequence[str | os.PathLike[str]], out_dir: str | os.PathLike[str]
) -> list[tuple[Path, str]]:
    """Each input image with its output name under ``out_dir`` (no extension); checks before any work.

    The input tree is mirrored: names are paths relative to the inputs' common folder (a folder
    given alone is that folder itself, a file's is its parent), so ``a/x.png`` and ``b/x.png``
    become ``a/x`` and ``b/x``. An image reached twice (a folder and a file in it) is predicted once.

    Raises:
        FileNotFoundError: an input is neither an image file nor a folder, or a folder holds no images.
        FileExistsError: ``out_dir`` is a file.
        ValueError: two inputs would write one output (``x.png`` and ``x.jpg`` side by side), or an
            output would overwrite an input.

    >>> import tempfile, pathlib
    >>> root = pathlib.Path(tempfile.mkdtemp())
    >>> for d in "ab": (root / d).mkdir(); (root / d / "x.png").touch()
    >>> [name for _, name in plan_outputs([root / "a" / "x.png", root / "b" / "x.png"], root / "out")]
    ['a/x', 'b/x']
    """
    items = [inputs] if isinstance(inputs, (str, os.PathLike)) else list(inputs)
    if not items:
        raise ValueError("no inputs; pass image files or folders")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"out_dir {str(out)!r} is a file; give a folder for the depth maps")
    found: list[Path] = []
    anchors: list[Path] = []
    for item in items:
        path = Path(os.path.abspath(item))  # absolute, symlinks kept: names follow what the user typed
        if path.is_dir():
            files = sorted(p for p in path.rglob("*") if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS)
            if not files:
                raise FileNotFoundError(f"no images ({', '.join(IMAGE_EXTENSIONS)}) under {str(item)!r}")
            found += files
            anchors.append(path)
        elif path.is_file():
            found.append(path)
            anchors.append(path.parent)
        else:
            raise FileNotFoundError(f"input {str(item)!r} is neither an image file nor a folder")
    base = Path(os.path.commonpath(anchors))
    planned: list[tuple[Path, str]] = []
    seen: dict[Path, Path] = {}  # resolved input -> the path it was first found as
    owners: dict[str, Path] = {}  # output name -> its input
    for file in found:
        if file.resolve() in seen:
            continue
        seen[file.resolve()] = file
        name = file.relative_to(base).with_suffix("").as_posix()
        if name in owners:
            raise ValueError(f"inputs {str(owners[name])!r} and {str(file)!r} would both write {name}.npy/.png "
                             f"under {str(out)!r}; rename one, or predict them into different --out folders")
        owners[name] = file
        planned.append((file, name))
    for _, name in planned:
        for suffix in (".npy", ".png"):
            if (out / f"{name}{suffix}").resolve() in seen:
                raise ValueError(f"out_dir {str(out)!r} would overwrite input {name}{suffix}; choose another out_dir")
    return planned


def predict(
    model: DepthAdapter | nn.Module | str | os.PathLike[str],
    inputs: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
    out_dir: str | os.PathLike[str],
    *,
    tokens: str | os.PathLike[str] | None = None,
    allow_other_model: bool = False,
    size: tuple[int, int] | None = None,
    device: torch.device | str | None = None,
    cmap: str = "magma",
) -> list[dict[str, Any]]:
    """Predict depth for image files or folders and write ``<name>.npy`` and ``<name>.png``.

    Args:
        model: an adapter, a depth model, or a local Hugging Face checkpoint directory.
        inputs: an image, a folder (searched recursively), or a list of either; the outputs
            mirror the inputs' tree (see `plan_outputs`): two inputs never share an output.
        out_dir: where the outputs go; created if needed.
        tokens: a token file to load for the run (removed afterwards); ``None`` runs the model
            as it is (the base model, or with the tokens it already carries).
        allow_other_model: load a token file saved from another model class or backend family.
        size: run the model at this ``(h, w)``; ``None`` uses each image's nearest valid size.
        device: run on this device (the model is moved there).
        cmap: matplotlib colormap of the PNGs.

    Returns:
        One record per image: ``{"image", "npy", "png": Path, "shape": (H, W), "kind": str}``.
        The ``.npy`` holds the native prediction ``(H, W)`` float32 at the image's resolution.

    Raises:
        FileNotFoundError: an input or the token file is missing.
        ValueError: an input is not a readable image, or two inputs would share an output (see
            `plan_outputs`); nothing is written then.
    """
    files = plan_outputs(inputs, out_dir)  # inputs first: a path model loads only once they are fine
    token_file = check_token_files(tokens)
    _check_headers(files)
    adapter = as_adapter(model)
    out = Path(out_dir)
    if device is not None:
        adapter.model.to(device)
    records = []
    with with_token_file(adapter, token_file[0], allow_other_model) if token_file else contextlib.nullcontext(), torch.no_grad():
        for file, name in files:
            try:
                image = load_image(file)
            except (OSError, ValueError, SyntaxError) as err:  # PIL's errors for a file it cannot decode
                raise ValueError(f"cannot read image {file}: {err}") from err
            pred = infer(adapter, image[None], size=size)[0].float().cpu().numpy()  # (H, W)
            npy = save_npy(out / f"{name}.npy", pred.astype(np.float32))
            png = save_png(out / f"{name}.png", colorize(pred, kind=adapter.output_kind, cmap=cmap))
            records.append({"image": file, "npy": npy, "png": png, "shape": pred.shape, "kind": adapter.output_kind})
    return records


def _check_headers(files: list[tuple[Path, str]]) -> None:
    """Every input opens as an image (header only: cheap), so a bad one fails before anything is written."""
    image_module = require_pil()
    for file, _ in files:
        try:
            with image_module.open(file) as image:
                image.verify()
        except Exception as err:  # PIL raises many types for broken files; this call only reads one
            raise ValueError(f"cannot read image {str(file)!r}: {err}; fix or remove it") from None
