"""Fisheye images with ground truth as training data (``TrainConfig(data_kind="fisheye")``).

The recipe of the paper never sees a real fisheye image: it warps perspective ones. Whoever owns
fisheye images with depth (KITTI-360's side cameras, ScanNet++'s DSLR, a rig of their own) can
train on them directly; the evidence in ``benchmarks/RESULTS.md`` (the capacity ladder's oracle
rows) says that this is what reaches the periphery of a wide lens.

:class:`FisheyeDepthSet` wraps any evaluation dataset (a folder read by
:class:`~tokenadapt.recipe.data.DepthDataset`, or a reader such as ``load_dataset("kitti360", ...)``)
and yields, at the training size:

* ``"image"``: ``(3, h, w)`` float32 in ``[0, 1]``, resized to cover ``(h, w)`` and centre-cropped
  (the lens stays the same lens, scaled and cropped);
* ``"inv_raydist"``: ``(h, w)`` float32 inverse ray distance (1/metres), 0 where there is none;
* ``"valid"``: ``(h, w)`` bool, pixels with ground truth.

Ray distance, not z-depth: it exists past 90 degrees from the axis, where z-depth does not. Ground
truth stored as z-depth is converted with the dataset's camera (``dataset.json``'s ``"camera"``);
without one it is refused. Downsizing averages the inverse distances of the valid pixels under
each output pixel (``area``), so sparse LiDAR points survive a resize instead of being skipped.
"""

from __future__ import annotations

import os
from typing import Any

import torch
import torch.nn.functional as F
from torch.utils.data import Dataset

from tokenadapt.recipe.data import DatasetMeta, DepthDataset, camera_from_dict, cover_crop, image_size, resize_crop
from tokenadapt.recipe.protocol import pixel_angles, to_depth

__all__ = ["FisheyeDepthSet", "fisheye_training_data"]


class FisheyeDepthSet(Dataset):
    """Fisheye images and their inverse ray distance at the training size (see the module docstring).

    Args:
        dataset: an evaluation folder path, or a dataset whose items are dicts with ``"image"``
            ``(3, H, W)`` in [0, 1] and ``"depth"`` ``(H, W)`` metres (0 = none), optionally ``"mask"``
            ``(H, W)`` bool, as :class:`~tokenadapt.recipe.data.DepthDataset` and the readers yield.
        size: the training ``(height, width)`` (or one int).
        meta: what the ground truth is (``depth_kind``, ``camera``, ``min_depth``, ``depth_cap``);
            default: the dataset's ``meta`` attribute, else z-depth without a camera (refused).
        camera: the images' camera (a ``tokenadapt.fisheye`` camera at the stored size); default:
            built from ``meta.camera``.

    Raises:
        ValueError: z-depth ground truth without a camera (it cannot become ray distance).
    """

    def __init__(self, dataset: Dataset | str | os.PathLike[str], size: int | tuple[int, int], *,
                 meta: DatasetMeta | None = None, camera: Any = None) -> None:
        self.dataset = DepthDataset(dataset) if isinstance(dataset, (str, os.PathLike)) else dataset
        self.size = image_size(size)
        self.meta = meta or getattr(self.dataset, "meta", None) or DatasetMeta()
        if not isinstance(self.meta, DatasetMeta):
            raise TypeError(f"meta={self.meta!r}; expected a tokenadapt.recipe.DatasetMeta")
        if camera is None and self.meta.camera is not None:
            camera = camera_from_dict(self.meta.camera)
        self.camera = camera
        if self.meta.depth_kind == "zdepth" and camera is None:
            raise ValueError(
                f"{self._name()} holds z-depth and names no camera: training on fisheye images compares inverse ray "
                "distance (z-depth does not exist past 90 degrees), and turning z-depth into ray distance needs each "
                'pixel\'s ray. Add "camera" to its dataset.json (see tokenadapt.recipe.data), pass camera=, or store '
                'ray distance with "depth_kind": "raydist"')
        if getattr(self.dataset, "root", None) is not None:
            self.root = self.dataset.root  # the token file's metadata names the folder it trained on
        self._cos: tuple[torch.Tensor, torch.Tensor] | None = None  # (cos, has_ray) at the camera's size

    def _name(self) -> str:
        root = getattr(self.dataset, "root", None)
        return repr(str(root)) if root is not None else type(self.dataset).__name__

    def __len__(self) -> int:
        return len(self.dataset)  # type: ignore[arg-type]

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        item = self.dataset[index]
        if not isinstance(item, dict) or "image" not in item or "depth" not in item:
            got = sorted(item) if isinstance(item, dict) else type(item).__name__
            raise ValueError(f"item {index} of {self._name()} is {got}; training on fisheye ground truth needs dicts "
                             "with 'image' (3, H, W) and 'depth' (H, W), as tokenadapt.recipe.DepthDataset yields")
        image, depth = item["image"].float(), item["depth"].float()
        if image.ndim != 3 or image.shape[0] != 3 or depth.shape != image.shape[1:]:
            raise ValueError(f"item {index} of {self._name()}: image {tuple(image.shape)} and depth "
                             f"{tuple(depth.shape)}; expected (3, H, W) and (H, W) of the same H, W")
        inv, valid = self._inverse_raydist(depth, item.get("mask"), index)
        inv, valid = _resize_masked(inv, valid, self.size)
        return {"image": resize_crop(image, self.size), "inv_raydist": inv, "valid": valid}

    def _inverse_raydist(self, depth: torch.Tensor, mask: Any, index: int) -> tuple[torch.Tensor, torch.Tensor]:
        """``(H, W)`` inverse ray distance (0 where none) and its valid pixels, at the stored size."""
        cos = has_ray = None
        if self.camera is not None:
            if (self.camera.height, self.camera.width) != tuple(depth.shape):
                raise ValueError(
                    f"item {index} of {self._name()} is {depth.shape[0]}x{depth.shape[1]} but the camera is "
                    f"{self.camera.height}x{self.camera.width} (H x W); give the camera of the images as stored")
            if self._cos is None:
                cos, _, has_ray = pixel_angles(self.camera)
                self._cos = (cos, has_ray)
            cos, has_ray = self._cos
        measured = torch.isfinite(depth) & (depth > 0)
        if mask is not None:
            measured &= torch.as_tensor(mask).bool()
        dist, defined = to_depth(depth, gt_kind=self.meta.depth_kind, depth="raydist", cos=cos, has_ray=has_ray)
        valid = measured & defined & (dist >= self.meta.min_depth)
        if self.meta.depth_cap is not None:
            valid &= dist <= self.meta.depth_cap
        inv = torch.where(valid, 1.0 / dist.clamp_min(1e-12), torch.zeros_like(dist)).float()
        return inv, valid


def _resize_masked(values: torch.Tensor, valid: torch.Tensor, size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Cover-resize and centre-crop ``(H, W)`` values as `resize_crop` does an image, averaging valid pixels only.

    >>> v = torch.tensor([[1.0, 0.0], [3.0, 5.0]]); ok = v > 0
    >>> out, keep = _resize_masked(v, ok, (1, 1)); out.tolist(), keep.tolist()
    ([[3.0]], [[True]])
    """
    height, width = values.shape
    resized, top, left = cover_crop(height, width, size)
    if resized != (height, width):
        w = valid.to(values.dtype)[None, None]
        total = F.interpolate(values[None, None] * w, size=resized, mode="area")[0, 0]
        count = F.interpolate(w, size=resized, mode="area")[0, 0]
        valid = count > 0
        values = torch.where(valid, total / count.clamp_min(1e-12), torch.zeros_like(total))
    crop = (slice(top, top + size[0]), slice(left, left + size[1]))
    return values[crop].contiguous(), valid[crop].contiguous()


def fisheye_training_data(data: Dataset | str | os.PathLike[str], size: tuple[int, int]) -> FisheyeDepthSet:
    """`data` as a :class:`FisheyeDepthSet` at ``size`` (a set already at that size is returned as is)."""
    if isinstance(data, FisheyeDepthSet):
        if data.size != tuple(size):
            raise ValueError(f"the FisheyeDepthSet yields {data.size[0]}x{data.size[1]} images but the run trains at "
                             f"{size[0]}x{size[1]}; build it with size={tuple(size)} or pass its dataset")
        return data
    return FisheyeDepthSet(data, size)
