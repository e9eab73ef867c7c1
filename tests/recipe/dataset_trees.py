"""Miniature KITTI-360 and ScanNet++ trees in the official layouts, for the dataset reader tests."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image

SEQUENCE = "2013_05_28_drive_0003_sync"
# A 1400 px KITTI-360-like MEI camera shrunk to 70 px (focal lengths and principal point / 20).
MEI = dict(xi=2.2134, k1=0.0168, k2=1.6549, p1=4.22e-4, p2=4.25e-4, gamma1=66.816, gamma2=66.789,
           u0=35.347, v0=34.788)
KITTI_SIZE = 70


def rigid(rx: float, ry: float, rz: float, t: tuple[float, float, float]) -> np.ndarray:
    """A (4, 4) rotation (x, then y, then z, radians) and translation."""
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    rot = (np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]]) @ np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
           @ np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]]))
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rot, t
    return out


# Camera -> vehicle pose of each camera, and camera 00 -> Velodyne (KITTI-360's calib_cam_to_*.txt).
CAM_TO_POSE = {"image_00": rigid(0.01, -0.02, 0.005, (1.5, 0.3, 1.6)),
               "image_01": rigid(0.0, 0.01, 0.0, (1.5, -0.3, 1.6)),
               "image_02": rigid(0.1, 1.2, -0.05, (0.8, 1.0, 1.5)),
               "image_03": rigid(-0.1, -1.2, 0.05, (0.8, -1.0, 1.5))}
CAM0_TO_VELO = rigid(-1.55, 0.02, -1.57, (0.8, -0.3, -0.1))


def write_kitti360(root: Path, frames: tuple[int, ...] = (0, 1, 2), points: int = 400, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    calib = root / "calibration"
    calib.mkdir(parents=True)
    (calib / "calib_cam_to_pose.txt").write_text(
        "".join(f"{k}: " + " ".join(f"{v:.12e}" for v in m[:3].ravel()) + "\n" for k, m in CAM_TO_POSE.items()))
    (calib / "calib_cam_to_velo.txt").write_text(" ".join(f"{v:.12e}" for v in CAM0_TO_VELO[:3].ravel()) + "\n")
    for name in ("image_02", "image_03"):
        (calib / f"{name}.yaml").write_text(
            "%YAML:1.0\n---\nmodel_type: MEI\n"
            f"camera_name: {name}\nimage_width: {KITTI_SIZE}\nimage_height: {KITTI_SIZE}\n"
            f"mirror_parameters:\n   xi: {MEI['xi']:.16e}\n"
            "distortion_parameters:\n" + "".join(f"   {k}: {MEI[k]:.16e}\n" for k in ("k1", "k2", "p1", "p2"))
            + "projection_parameters:\n" + "".join(f"   {k}: {MEI[k]:.16e}\n" for k in ("gamma1", "gamma2", "u0", "v0")))
    for cam in ("image_02", "image_03"):
        images = root / "data_2d_raw" / SEQUENCE / cam / "data_rgb"
        images.mkdir(parents=True)
        for f in frames:
            rgb = rng.integers(0, 256, (KITTI_SIZE, KITTI_SIZE, 3), dtype=np.uint8)
            Image.fromarray(rgb).save(images / f"{f:010d}.png")
    scans = root / "data_3d_raw" / SEQUENCE / "velodyne_points" / "data"
    scans.mkdir(parents=True)
    for f in frames:
        xyz = rng.uniform(-25, 25, (points, 3)) * [1, 1, 0.2]
        cloud = np.concatenate([xyz, rng.uniform(0, 1, (points, 1))], 1).astype(np.float32)
        cloud.tofile(scans / f"{f:010d}.bin")
    return root


SCENES = ("0a5c013435", "1ada7a0617")
DSLR_SIZE = (44, 66)  # (height, width): a 1168x1752 DSLR frame shrunk
FISHEYE_LINE = "1 OPENCV_FISHEYE 66 44 22.6 22.7 33.1 22.2 -0.03 0.004 -0.001 0.0002"


def write_scannetpp(root: Path, n: int = 3, seed: int = 0) -> dict[str, np.ndarray]:
    """Two scenes; returns the rendered depth (metres, after the mm rounding) by '<scene>/<stem>'."""
    rng = np.random.default_rng(seed)
    (root / "splits").mkdir(parents=True)
    (root / "splits" / "nvs_sem_val.txt").write_text("\n".join(SCENES) + "\n")
    depths = {}
    for scene in SCENES:
        dslr = root / "data" / scene / "dslr"
        for sub in ("resized_images", "resized_anon_masks", "colmap", "nerfstudio", "render_depth"):
            (dslr / sub).mkdir(parents=True)
        (dslr / "colmap" / "cameras.txt").write_text("# Camera list with one line of data per camera:\n"
                                                     + FISHEYE_LINE + "\n")
        _, _, w, h, fx, fy, cx, cy, *k = FISHEYE_LINE.split()
        names = [f"DSC{i:05d}.JPG" for i in range(1, n + 1)]
        transforms = {"fl_x": float(fx), "fl_y": float(fy), "cx": float(cx), "cy": float(cy), "w": int(w), "h": int(h),
                      **{f"k{i + 1}": float(v) for i, v in enumerate(k)}, "camera_model": "OPENCV_FISHEYE",
                      "frames": [{"file_path": x} for x in names[:-1]], "test_frames": [{"file_path": names[-1]}]}
        (dslr / "nerfstudio" / "transforms.json").write_text(json.dumps(transforms))
        (dslr / "train_test_lists.json").write_text(json.dumps({"train": names[:-1], "test": names[-1:]}))
        for name in names:
            Image.fromarray(rng.integers(0, 256, DSLR_SIZE + (3,), dtype=np.uint8)).save(dslr / "resized_images" / name)
            mm = rng.integers(300, 9000, DSLR_SIZE).astype(np.uint16)
            mm[:3] = 0  # no render there
            Image.fromarray(mm).save(dslr / "render_depth" / name.replace(".JPG", ".png"))
            mask = np.full(DSLR_SIZE, 255, np.uint8)
            mask[-4:, :5] = 0  # an anonymized corner
            Image.fromarray(mask).save(dslr / "resized_anon_masks" / name.replace(".JPG", ".png"))
            depths[f"{scene}/{name[:-4]}"] = mm.astype(np.float32) / 1000.0
    return depths
