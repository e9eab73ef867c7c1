"""Perspective training images with their intrinsics: a folder plus a COLMAP / nerfstudio / KITTI-360
camera file, or one horizontal field of view for every image.

The trainer synthesizes fisheye views from a centred pinhole of ``TrainConfig.source_fov``; this
reader delivers that: every image is resized to cover ``size`` and centre-cropped (as
:class:`~tokenadapt.recipe.data.ImageFolder` does), and an image taken through lens distortion
(COLMAP ``OPENCV``, ``SIMPLE_RADIAL``, ``RADIAL`` or ``OPENCV_FISHEYE``) is first resampled onto the
pinhole with its focal lengths and principal point (``undistort=True``). ``source_fov`` is the
resulting horizontal field of view to give the trainer. Items are ``{"image": (3, h, w), "camera":
dict, "stem": str}``, which :func:`~tokenadapt.recipe.data.as_image_dataset` reads.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import Dataset

from tokenadapt.fisheye import Camera, Pinhole, read_camera, warp_grid
from tokenadapt.recipe.data import IMAGE_EXTENSIONS, camera_to_dict, list_files, load_image
from tokenadapt.recipe.datasets._common import Geometry, need, parse_size
from tokenadapt.recipe.datasets.registry import DatasetOption, register_dataset

__all__ = ["PerspectiveImages"]


class PerspectiveImages(Dataset):
    """Every image under ``root`` (recursive) with the pinhole camera it is delivered in.

    Args:
        root: the image folder.
        size: output ``(h, w)``, an int, or ``"HxW"``.
        camera: a calibration file or dict (:func:`tokenadapt.fisheye.read_camera`) shared by the images;
            a ``cameras.txt`` with several cameras needs ``camera_id``.
        fov_deg: instead of ``camera``, the horizontal field of view of every image (a centred pinhole).
        camera_id: which camera of a COLMAP ``cameras.txt``.
        undistort: resample images of a distorted camera onto its pinhole (False: refuse them).
    """

    def __init__(self, root: str | os.PathLike[str], size: Any, *, camera: str | os.PathLike[str] | Mapping[str, Any]
                 | None = None, fov_deg: float | None = None, camera_id: int | None = None,
                 undistort: bool = True) -> None:
        self.root = Path(need(Path(root), "image folder", "pass the folder holding the training images"))
        self.size = parse_size(size)
        if self.size is None:
            raise ValueError("size=(height, width) is needed: training images are cropped to one size")
        if (camera is None) == (fov_deg is None):
            raise ValueError(f"give exactly one of camera= (a COLMAP cameras.txt, transforms.json or dict) and "
                             f"fov_deg= (the images' horizontal field of view); got camera={camera!r}, "
                             f"fov_deg={fov_deg!r}")
        if fov_deg is not None and not 0 < float(fov_deg) < 180:
            raise ValueError(f"fov_deg={fov_deg!r}; a perspective image has a field of view in (0, 180) degrees")
        self.fov_deg = None if fov_deg is None else float(fov_deg)
        self.source_camera: Camera | None = None
        if camera is not None:
            self.source_camera = read_camera(camera, camera_id=camera_id)
            if not isinstance(self.source_camera, Pinhole) and not undistort:
                raise ValueError(f"the images' camera is {type(self.source_camera).__name__} (distorted) and "
                                 "undistort=False; pass undistort=True to resample them onto a pinhole")
        self.files = list_files(self.root, IMAGE_EXTENSIONS)
        if not self.files:
            raise FileNotFoundError(f"no images ({', '.join(IMAGE_EXTENSIONS)}) under {self.root}")
        self.stems = [p.relative_to(self.root).with_suffix("").as_posix() for p in self.files]

    def __len__(self) -> int:
        return len(self.files)

    def cameras(self, height: int, width: int) -> tuple[Camera, Pinhole]:
        """The camera of a stored ``height x width`` image, and the pinhole the item comes in."""
        if self.source_camera is None:
            source: Camera = Pinhole.from_fov(self.fov_deg, width, height)  # type: ignore[arg-type]
        else:
            source = self.source_camera
        geometry = Geometry(height, width, self.size)
        scaled = geometry.camera(source)  # checks the image size against the calibration
        p = scaled.params()
        return scaled, Pinhole(p["fx"], p["fy"], p["cx"], p["cy"], scaled.width, scaled.height)

    @property
    def source_fov(self) -> float:
        """Horizontal field of view (degrees) of the delivered pinhole, for ``TrainConfig.source_fov``.

        From the calibration, or, with ``fov_deg``, from the first image (images of other shapes differ).
        """
        if self.source_camera is not None:
            height, width = self.source_camera.height, self.source_camera.width
        else:
            from tokenadapt.recipe.data import require_pil

            with require_pil().open(self.files[0]) as image:
                width, height = image.size
        pinhole = self.cameras(height, width)[1]
        return float(2 * math.degrees(math.atan((pinhole.width / 2) / float(pinhole.fx))))

    def __getitem__(self, index: int) -> dict[str, Any]:
        image = load_image(self.files[index])
        scaled, pinhole = self.cameras(image.shape[1], image.shape[2])
        if isinstance(scaled, Pinhole):
            out = Geometry(image.shape[1], image.shape[2], self.size).image(image)
        else:
            # Resize first (antialiased), then resample the distorted view onto its pinhole.
            geometry = Geometry(image.shape[1], image.shape[2], self.size)
            resized = torch.nn.functional.interpolate(image[None], size=geometry.resized, mode="bilinear",
                                                      align_corners=False, antialias=True)[0].clamp(0, 1)
            top, left = geometry.offset
            p = scaled.params()
            p["cx"], p["cy"] = p["cx"] + left, p["cy"] + top  # the camera of the uncropped resized image
            uncropped = type(scaled)(**p, width=geometry.resized[1], height=geometry.resized[0])
            out = warp_grid(uncropped, pinhole).apply(resized[None])[0][0]
        return {"image": out.contiguous(), "camera": camera_to_dict(pinhole), "stem": self.stems[index]}


OPTIONS = (
    DatasetOption("size", str, None, "output HxW of the training crops", required=True),
    DatasetOption("camera", str, None, "calibration: COLMAP cameras.txt, nerfstudio transforms.json (or --fov-deg)"),
    DatasetOption("fov_deg", float, None, "horizontal field of view of every image (instead of --camera)"),
    DatasetOption("camera_id", int, None, "which camera of a COLMAP cameras.txt"),
    DatasetOption("undistort", bool, True, "resample distorted images onto their pinhole"),
)
register_dataset("perspective", PerspectiveImages, OPTIONS, purpose="train")
