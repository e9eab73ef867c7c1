r"""KITTI-360's fisheye cameras with sparse LiDAR ground truth, read from the dataset as downloaded.

Layout (the archives unpacked into one folder, as the KITTI-360 toolkit expects)::

    KITTI-360/
      calibration/calib_cam_to_pose.txt      image_00: ... image_03: 3x4 camera -> vehicle, row-major
      calibration/calib_cam_to_velo.txt      3x4 camera 00 -> Velodyne, row-major
      calibration/image_02.yaml, image_03.yaml   MEI intrinsics (see tokenadapt.fisheye.camera_io)
      data_2d_raw/<sequence>/image_02/data_rgb/<frame:010d>.png
      data_3d_raw/<sequence>/velodyne_points/data/<frame:010d>.bin   float32 (x, y, z, reflectance)

``sequence`` is a folder name such as ``2013_05_28_drive_0000_sync``, or its number (``0``).

**Ground truth.** Each Velodyne scan goes through the documented chain velodyne -> camera 00 ->
vehicle -> fisheye camera, :math:`T_{velo \to k} = (T_{0 \to velo} T_{0 \to pose}^{-1} T_{k \to pose})^{-1}`,
is projected with the MEI camera (all of ``k1, k2, p1, p2``), and every point lands on the pixel whose
centre is nearest; where several land on one pixel the nearest point wins. The value is the ray
distance :math:`|X|` by default: most of a >180 degree fisheye image lies past 90 degrees of the axis,
where z-depth is negative or undefined (``depth_kind="zdepth"`` stores ``z`` and drops points with
``z <= 0``).

**Choices the toolkit makes differently.** Its ``projectVeloToImage`` first corrects each scan for the
vehicle's motion during the sweep (``curlVelodyneData``, a compiled extension, with the poses of
``data_poses/``); this reader does not, so on a moving vehicle a point is displaced by up to the distance
driven during one sweep (0.1 s). Its ``cam2image`` drops ``p1, p2`` (``tangential=False`` does the same) and
keeps only points in front of the camera; points behind it that the fisheye sees are kept here.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from tokenadapt.fisheye import UnifiedCamera, read_camera
from tokenadapt.recipe.data import DatasetMeta, camera_to_dict, load_image
from tokenadapt.recipe.datasets._common import EvalDataset, Geometry, need, parse_size
from tokenadapt.recipe.datasets.registry import DatasetOption, register_dataset

__all__ = ["Kitti360", "load_kitti360_calibration", "project_scan"]

CAMERAS = ("image_02", "image_03")
_LAYOUT = "see tokenadapt.recipe.datasets.kitti360 for the layout KITTI-360 unpacks to"


def _sequence_name(sequence: Any) -> str:
    if isinstance(sequence, int) or (isinstance(sequence, str) and sequence.isdigit()):
        return f"2013_05_28_drive_{int(sequence):04d}_sync"
    if not isinstance(sequence, str) or not sequence:
        raise ValueError(f"sequence={sequence!r}; expected a name such as '2013_05_28_drive_0000_sync' or a number")
    return sequence


def _rigid(values: list[float], where: str) -> np.ndarray:
    if len(values) != 12:
        raise ValueError(f"{where}: expected a 3x4 matrix (12 numbers), got {len(values)}")
    return np.vstack([np.asarray(values, dtype=np.float64).reshape(3, 4), [0.0, 0.0, 0.0, 1.0]])


def load_kitti360_calibration(root: str | os.PathLike[str], camera: str = "image_02"
                              ) -> tuple[UnifiedCamera, np.ndarray]:
    """The fisheye camera ``camera`` and the ``(4, 4)`` float64 transform Velodyne -> that camera."""
    calib = Path(root) / "calibration"
    to_pose_file = need(calib / "calib_cam_to_pose.txt", "KITTI-360 camera-to-pose calibration", _LAYOUT)
    to_velo_file = need(calib / "calib_cam_to_velo.txt", "KITTI-360 camera-to-Velodyne calibration", _LAYOUT)
    intrinsics = read_camera(need(calib / f"{camera}.yaml", f"KITTI-360 {camera} intrinsics", _LAYOUT))
    to_pose = {}
    for line in to_pose_file.read_text().splitlines():
        name, sep, rest = line.partition(":")
        if sep:
            to_pose[name.strip()] = _rigid([float(v) for v in rest.split()], f"{to_pose_file} {name.strip()}")
    for name in ("image_00", camera):
        if name not in to_pose:
            raise ValueError(f"{to_pose_file} has no line '{name}: <12 numbers>'; it lists {sorted(to_pose)}")
    cam0_to_velo = _rigid([float(v) for v in to_velo_file.read_text().split()], str(to_velo_file))
    cam_to_velo = cam0_to_velo @ np.linalg.inv(to_pose["image_00"]) @ to_pose[camera]
    return intrinsics, np.linalg.inv(cam_to_velo)  # type: ignore[return-value]


def project_scan(points: np.ndarray, velo_to_cam: np.ndarray, camera: UnifiedCamera,
                 depth_kind: Literal["raydist", "zdepth"] = "raydist") -> np.ndarray:
    """A sparse depth map ``(H, W)`` float32 (0 = none) from Velodyne points ``(N, 3+)``, nearest point per pixel."""
    xyz = points[:, :3].astype(np.float64) @ velo_to_cam[:3, :3].T + velo_to_cam[:3, 3]  # (N, 3) camera frame
    pixels, valid = camera.to(dtype=torch.float64).project(torch.from_numpy(xyz))
    uv = np.rint(pixels.numpy()).astype(np.int64)
    value = np.linalg.norm(xyz, axis=1) if depth_kind == "raydist" else xyz[:, 2]
    keep = valid.numpy() & (value > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) \
        & (uv[:, 1] >= 0) & (uv[:, 1] < camera.height)
    flat, value, dist = uv[keep, 1] * camera.width + uv[keep, 0], value[keep], np.linalg.norm(xyz[keep], axis=1)
    order = np.lexsort((dist, flat))  # by pixel, nearest first
    first = np.unique(flat[order], return_index=True)[1]
    depth = np.zeros(camera.height * camera.width, dtype=np.float32)
    depth[flat[order][first]] = value[order][first]
    return depth.reshape(camera.height, camera.width)


def _frames(spec: Any, available: list[int]) -> list[int]:
    if spec is None:
        return available
    if isinstance(spec, str):
        m = re.fullmatch(r"(\d*):(\d*)(?::(\d+))?", spec.strip())
        if not m:
            raise ValueError(f"frames={spec!r}; expected 'start:stop[:step]' in frame numbers, e.g. '0:1000:10'")
        start, stop, step = (int(g) if g else None for g in m.groups())
        return [f for f in available if (start is None or f >= start) and (stop is None or f < stop)
                and (f - (start or 0)) % (step or 1) == 0]
    wanted = [int(f) for f in spec]
    absent = sorted(set(wanted) - set(available))
    if absent:
        raise ValueError(f"frames {absent[:5]} have no image and Velodyne scan pair")
    return wanted


class Kitti360(EvalDataset):
    """One KITTI-360 sequence's fisheye images with Velodyne ground truth (see the module docstring).

    Args:
        root: the KITTI-360 folder.
        sequence: ``2013_05_28_drive_XXXX_sync`` or its number.
        camera: ``"image_02"`` (left fisheye) or ``"image_03"`` (right).
        frames: ``"start:stop[:step]"`` in frame numbers, a list of frames, or ``None`` (every image
            that has a scan).
        resize: output ``(h, w)`` (images resized to cover it and centre-cropped, the camera with them;
            ground truth projected at the output size); ``None`` = the images as stored (1400x1400).
        depth_kind: ``"raydist"`` (default) or ``"zdepth"``.
        tangential: apply the calibration's ``p1, p2`` (False: as the toolkit's ``cam2image``).
    """

    def __init__(self, root: str | os.PathLike[str], sequence: Any, *, camera: str = "image_02",
                 frames: Any = None, resize: Any = None, depth_kind: Literal["raydist", "zdepth"] = "raydist",
                 tangential: bool = True) -> None:
        camera = f"image_{int(camera):02d}" if str(camera).isdigit() else str(camera)
        if camera not in CAMERAS:
            raise ValueError(f"camera={camera!r}; KITTI-360's fisheye cameras are {list(CAMERAS)}")
        if depth_kind not in ("raydist", "zdepth"):
            raise ValueError(f"depth_kind={depth_kind!r}; expected 'raydist' or 'zdepth'")
        self.root, self.sequence, self.depth_kind = Path(root), _sequence_name(sequence), depth_kind
        need(self.root, "KITTI-360 folder", _LAYOUT)
        images = need(self.root / "data_2d_raw" / self.sequence / camera / "data_rgb",
                      f"{camera} images of {self.sequence}", _LAYOUT)
        scans = need(self.root / "data_3d_raw" / self.sequence / "velodyne_points" / "data",
                     f"Velodyne scans of {self.sequence}", _LAYOUT)
        intrinsics, self.velo_to_cam = load_kitti360_calibration(self.root, camera)
        if not tangential:
            intrinsics = UnifiedCamera(**(intrinsics.params() | {"p1": 0.0, "p2": 0.0}),
                                       width=intrinsics.width, height=intrinsics.height)
        with_scan = {int(p.stem) for p in scans.glob("*.bin") if p.stem.isdigit()}
        available = sorted(int(p.stem) for p in images.glob("*.png") if p.stem.isdigit() and int(p.stem) in with_scan)
        if not available:
            raise FileNotFoundError(f"no frame of {self.sequence} has both an image <frame:010d>.png in {images} "
                                    f"and a scan <frame:010d>.bin in {scans}")
        self.frames = _frames(frames, available)
        if not self.frames:
            raise ValueError(f"frames={frames!r} selects none of the {len(available)} frames "
                             f"{available[0]}..{available[-1]} of {self.sequence}")
        self.image_files = [images / f"{f:010d}.png" for f in self.frames]
        self.scan_files = [scans / f"{f:010d}.bin" for f in self.frames]
        self.geometry = Geometry(intrinsics.height, intrinsics.width, parse_size(resize))
        self.camera = self.geometry.camera(intrinsics)
        self.stems = [f"{self.sequence}/{camera}/{f:010d}" for f in self.frames]
        self.meta = DatasetMeta(depth_kind=depth_kind, camera=camera_to_dict(self.camera))

    def _load(self, index: int) -> tuple[torch.Tensor, np.ndarray, np.ndarray]:
        image = self.geometry.image(load_image(self.image_files[index]))
        raw = np.fromfile(self.scan_files[index], dtype=np.float32)
        if raw.size % 4:
            raise ValueError(f"{self.scan_files[index]} holds {raw.size} float32 values; a Velodyne scan is "
                             "(x, y, z, reflectance) per point, a multiple of 4")
        depth = project_scan(raw.reshape(-1, 4), self.velo_to_cam, self.camera, self.depth_kind)
        return image, depth, np.ones(depth.shape, dtype=bool)


OPTIONS = (
    DatasetOption("sequence", str, None, "sequence folder (2013_05_28_drive_0000_sync) or number", required=True),
    DatasetOption("camera", str, "image_02", "fisheye camera", choices=CAMERAS),
    DatasetOption("frames", str, None, "frames 'start:stop[:step]' (frame numbers); default: all with a scan"),
    DatasetOption("resize", str, None, "output HxW, e.g. 700x700 (the paper's test size); default: as stored"),
    DatasetOption("depth_kind", str, "raydist", "ground truth stored as", choices=("raydist", "zdepth")),
    DatasetOption("tangential", bool, True, "apply the calibration's p1, p2 (the toolkit's cam2image does not)"),
)
register_dataset("kitti360", Kitti360, OPTIONS)
