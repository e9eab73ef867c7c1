"""The ``rectify`` baseline: undistort the fisheye image to a pinhole view with the known
calibration, predict there, and warp the prediction back onto the fisheye pixels.

Unlike calibration tokens it needs the camera's intrinsics at test time, and a pinhole view cannot
hold a wide field of view: pixels whose ray falls outside the pinhole's view get no prediction.
The evaluation reports that share as ``uncovered`` and scores only the covered pixels.
"""

from __future__ import annotations

from typing import Any

import torch

from tokenadapt.models.base import DepthAdapter
from tokenadapt.recipe.predict import infer

__all__ = ["RectifyPredictor", "rectify"]


def rectify(
    adapter: DepthAdapter,
    images: torch.Tensor,
    camera: Any,
    *,
    fov_deg: float = 120.0,
    size: tuple[int, int] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Predict fisheye images through a pinhole view of them.

    Args:
        adapter: the (base) depth model.
        images: fisheye images ``(B, 3, H, W)`` in ``[0, 1]``, taken by ``camera``.
        camera: a ``tokenadapt.fisheye`` camera of size ``W x H``.
        fov_deg: horizontal field of view of the pinhole view (below 180).
        size: run the model at this ``(h, w)``; ``None`` = the nearest valid size.

    Returns:
        ``(prediction, covered)``: the native prediction ``(B, H, W)`` on the fisheye pixels and a
        boolean ``(B, H, W)``, ``False`` where the pinhole view holds nothing.
    """
    from tokenadapt.fisheye import Pinhole, fisheye_to_perspective, perspective_to_fisheye

    if not 0 < fov_deg < 180:
        raise ValueError(f"fov_deg={fov_deg!r}; a pinhole view needs a field of view in (0, 180) degrees")
    height, width = images.shape[-2:]
    if (camera.height, camera.width) != (height, width):
        raise ValueError(
            f"camera is {camera.height}x{camera.width} but the images are {height}x{width}; they must match"
        )
    pinhole = Pinhole.from_fov(fov_deg, width, height).to(device=images.device, dtype=images.dtype)
    camera = camera.to(device=images.device, dtype=images.dtype)
    perspective, _ = fisheye_to_perspective(images, camera, pinhole, mode="bilinear")  # (B, 3, H, W)
    native = infer(adapter, perspective.clamp(0, 1), size=size)  # (B, H, W) on the pinhole view
    back, covered = perspective_to_fisheye(native[:, None], pinhole, camera)  # (B, 1, H, W), (B, H, W)
    return back[:, 0], covered.expand_as(native).bool()


class RectifyPredictor:
    """:func:`rectify` with its camera bound: ``predictor(images) -> (prediction, covered)``.

    Args:
        adapter: the depth model.
        camera: a camera, or dataset.json's ``"camera"`` dict.
        fov_deg: the pinhole view's horizontal field of view.
        size: run the model at this ``(h, w)``.
    """

    def __init__(self, adapter: DepthAdapter, camera: Any, *, fov_deg: float = 120.0,
                 size: tuple[int, int] | None = None) -> None:
        self.adapter = adapter
        self.camera = camera
        self.fov_deg = fov_deg
        self.size = size

    def __call__(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        camera = self.camera
        if isinstance(camera, dict):
            from tokenadapt.recipe.data import camera_from_dict

            camera = camera_from_dict(camera, height=images.shape[-2], width=images.shape[-1])
        return rectify(self.adapter, images, camera, fov_deg=self.fov_deg, size=self.size)
