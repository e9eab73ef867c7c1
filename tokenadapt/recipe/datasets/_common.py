"""What the dataset readers share: the output-size geometry (images, depth maps and cameras resized
the same way) and the evaluation-dataset base class."""

from __future__ import annotations

import abc
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from tokenadapt.fisheye import Camera
from tokenadapt.recipe.data import DatasetMeta, cover_crop, resize_crop


def parse_size(size: Any) -> tuple[int, int] | None:
    """``None``, an int, ``(h, w)`` or ``"HxW"`` / ``"H,W"`` (a command line's form) to ``(h, w)``."""
    if size is None:
        return None
    if isinstance(size, str):
        parts = size.lower().replace(",", "x").split("x")
        try:
            size = tuple(int(p) for p in parts)
        except ValueError:
            raise ValueError(f"size={size!r}; expected 'HxW', e.g. '700x700'") from None
        size = size[0] if len(size) == 1 else size
    if isinstance(size, int):
        size = (size, size)
    if not (isinstance(size, (tuple, list)) and len(size) == 2 and all(isinstance(s, int) and s > 0 for s in size)):
        raise ValueError(f"size={size!r}; expected (height, width) as two positive ints, or 'HxW'")
    return int(size[0]), int(size[1])


class Geometry:
    """Resize to cover ``size`` then centre-crop (as :func:`~tokenadapt.recipe.data.resize_crop` does),
    for images, dense depth (nearest sample: no depth is invented between surfaces) and cameras."""

    def __init__(self, height: int, width: int, size: tuple[int, int] | None) -> None:
        self.source = (height, width)
        if size is None:
            self.size, self.resized, self.offset = (height, width), (height, width), (0, 0)
            return
        self.resized, top, left = cover_crop(height, width, size)
        self.size, self.offset = size, (top, left)

    @property
    def identity(self) -> bool:
        return self.size == self.source

    def image(self, image: torch.Tensor) -> torch.Tensor:
        """``(3, H, W)`` at the source size to ``(3, h, w)``."""
        self._check(tuple(image.shape[-2:]), "image")
        return image if self.identity else resize_crop(image, self.size)

    def depth(self, depth: np.ndarray) -> np.ndarray:
        """``(H, W)`` to ``(h, w)`` by the source pixel nearest each output pixel centre (ties, as in an exact
        2:1 reduction, go to the even index)."""
        self._check(depth.shape, "depth map")
        if self.identity:
            return depth
        axes = []
        for n, (src, res, off) in enumerate(zip(self.source, self.resized, self.offset)):
            centres = (np.arange(self.size[n]) + off + 0.5) * (src / res) - 0.5
            axes.append(np.clip(np.rint(centres), 0, src - 1).astype(np.int64))
        return depth[np.ix_(axes[0], axes[1])]

    def camera(self, camera: Camera) -> Camera:
        """The camera of the output pixels: focal lengths scaled, principal point scaled and shifted."""
        if (camera.height, camera.width) != self.source:
            raise ValueError(f"the camera is {camera.height}x{camera.width} (height x width) but the images are "
                             f"{self.source[0]}x{self.source[1]}; give the calibration of the images as stored")
        if self.identity:
            return camera
        sy, sx = (r / s for r, s in zip(self.resized, self.source))
        p = camera.params()
        p["fx"], p["fy"] = p["fx"] * sx, p["fy"] * sy
        p["cx"] = (p["cx"] + 0.5) * sx - 0.5 - self.offset[1]
        p["cy"] = (p["cy"] + 0.5) * sy - 0.5 - self.offset[0]
        return type(camera)(**p, width=self.size[1], height=self.size[0])

    def _check(self, shape: tuple[int, ...], what: str) -> None:
        if tuple(shape) != self.source:
            raise ValueError(f"a {what} is {shape[0]}x{shape[1]} but the dataset's images are "
                             f"{self.source[0]}x{self.source[1]}; every image of one camera must have its size")


class EvalDataset(Dataset, abc.ABC):
    """Base of the evaluation readers: ``meta``, ``camera`` (at the output size), ``stems``; items as
    :class:`~tokenadapt.recipe.data.DepthDataset`'s. Subclasses implement ``_load``."""

    meta: DatasetMeta
    camera: Camera
    stems: list[str]

    def __len__(self) -> int:
        return len(self.stems)

    def __getitem__(self, index: int) -> dict[str, Any]:
        image, depth, mask = self._load(index)
        depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
        return {"image": image, "depth": torch.from_numpy(depth), "mask": torch.from_numpy(mask), "stem": self.stems[index]}

    @abc.abstractmethod
    def _load(self, index: int) -> tuple[torch.Tensor, np.ndarray, np.ndarray]:
        """``(image (3, h, w), depth (h, w) metres, mask (h, w) bool)`` of item ``index`` at the output size."""


def need(path: Path, what: str, hint: str) -> Path:
    """``path`` if it exists, else a ``FileNotFoundError`` naming what was expected there and the layout."""
    if not path.exists():
        raise FileNotFoundError(f"{what} not found: expected {path}; {hint}")
    return path
