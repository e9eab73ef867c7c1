"""The KITTI-360 reader on a miniature tree: the LiDAR ground truth against cv2.omnidir, options, errors."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from dataset_trees import CAM0_TO_VELO, CAM_TO_POSE, KITTI_SIZE, MEI, SEQUENCE, write_kitti360

from tokenadapt.fisheye import UnifiedCamera
from tokenadapt.recipe import evaluate
from tokenadapt.recipe.data import camera_from_dict
from tokenadapt.recipe.datasets import load_dataset


@pytest.fixture
def root(tmp_path):
    return write_kitti360(tmp_path / "KITTI-360")


def _expected(root, frame, camera="image_02", kind="raydist"):
    """Ground truth computed independently: the chain as the toolkit documents it, cv2.omnidir.projectPoints."""
    scan = np.fromfile(root / "data_3d_raw" / SEQUENCE / "velodyne_points" / "data" / f"{frame:010d}.bin",
                       dtype=np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
    # Tr(cam_k -> velo) = Tr(cam_0 -> velo) @ Tr(cam_k -> cam_0), Tr(cam_k -> cam_0) = inv(pose_0) @ pose_k.
    velo_to_cam = np.linalg.inv(CAM0_TO_VELO @ np.linalg.inv(CAM_TO_POSE["image_00"]) @ CAM_TO_POSE[camera])
    cam = scan @ velo_to_cam[:3, :3].T + velo_to_cam[:3, 3]
    K = np.array([[MEI["gamma1"], 0, MEI["u0"]], [0, MEI["gamma2"], MEI["v0"]], [0, 0, 1.0]])
    D = np.array([[MEI["k1"], MEI["k2"], MEI["p1"], MEI["p2"]]])
    rvec = cv2.Rodrigues(velo_to_cam[:3, :3])[0]
    uv = cv2.omnidir.projectPoints(scan[:, None], rvec, velo_to_cam[:3, 3], K, MEI["xi"], D)[0][:, 0]
    np.testing.assert_allclose(  # the same pixels from the camera-frame points: the chain agrees
        cv2.omnidir.projectPoints(cam[:, None], np.zeros(3), np.zeros(3), K, MEI["xi"], D)[0][:, 0], uv, atol=1e-6)
    dist = np.linalg.norm(cam, axis=1)
    visible = cam[:, 2] / dist > -1 / MEI["xi"]  # the unified model's half-sphere limit for xi > 1
    value = dist if kind == "raydist" else cam[:, 2]
    depth = np.zeros((KITTI_SIZE, KITTI_SIZE))
    best = np.full((KITTI_SIZE, KITTI_SIZE), np.inf)
    for (u, v), d, val, ok in zip(np.rint(uv).astype(int), dist, value, visible):
        if ok and val > 0 and 0 <= u < KITTI_SIZE and 0 <= v < KITTI_SIZE and d < best[v, u]:
            best[v, u], depth[v, u] = d, val
    return depth


@pytest.mark.parametrize("camera", ["image_02", "image_03"])
def test_lidar_ground_truth_matches_cv2_omnidir(root, camera):
    data = load_dataset("kitti360", root, sequence=SEQUENCE, camera=camera)
    assert len(data) == 3 and data.stems[1] == f"{SEQUENCE}/{camera}/0000000001"
    item = data[1]
    assert item["image"].shape == (3, KITTI_SIZE, KITTI_SIZE) and item["mask"].all()
    expected = _expected(root, 1, camera)
    assert (expected > 0).sum() > 20  # the scan is seen
    np.testing.assert_allclose(item["depth"].numpy(), expected, rtol=1e-6, atol=0)


def test_zdepth_and_frames_and_sequence_number(root):
    data = load_dataset("kitti360", root, sequence="3", frames="1:3", depth_kind="zdepth")
    assert data.frames == [1, 2] and data.meta.depth_kind == "zdepth"
    np.testing.assert_allclose(data[0]["depth"].numpy(), _expected(root, 1, kind="zdepth"), rtol=1e-6, atol=0)
    assert load_dataset("kitti360", root, sequence=3, frames="0::2").frames == [0, 2]


def test_meta_camera_and_size(root):
    data = load_dataset("kitti360", root, sequence=SEQUENCE)
    cam = camera_from_dict(data.meta.camera, height=KITTI_SIZE, width=KITTI_SIZE)
    assert isinstance(cam, UnifiedCamera) and data.meta.depth_kind == "raydist"
    assert float(cam.p1) == pytest.approx(MEI["p1"])
    half = load_dataset("kitti360", root, sequence=SEQUENCE, resize="35x35")
    assert float(half.camera.fx) == pytest.approx(MEI["gamma1"] / 2)
    assert float(half.camera.cx) == pytest.approx((MEI["u0"] + 0.5) / 2 - 0.5)
    item = half[0]
    assert item["image"].shape == (3, 35, 35) and item["depth"].shape == (35, 35)
    # Projected at the output size, the ground truth lands where the full-size one does, halved.
    full = data[0]["depth"].numpy()
    v, u = np.nonzero(item["depth"].numpy())
    assert len(v) > 10
    near = [full[max(0, 2 * y - 1):2 * y + 2, max(0, 2 * x - 1):2 * x + 2] for y, x in zip(v, u)]
    assert np.mean([np.any(np.abs(n - d) < 1e-4) for n, d in zip(near, item["depth"].numpy()[v, u])]) > 0.8


def test_toolkit_projection_without_tangential_terms(root):
    data = load_dataset("kitti360", root, sequence=SEQUENCE, tangential=False)
    assert float(data.camera.p1) == 0.0 and float(data.camera.k2) == pytest.approx(MEI["k2"])


def test_evaluates_end_to_end(root, adapter):
    data = load_dataset("kitti360", root, sequence=SEQUENCE, frames="0:2")
    for depth in ("zdepth", "raydist"):  # ray distance scored as z-depth (through the MEI camera) and as stored
        mean = evaluate(adapter, data, size=(28, 28), depth=depth).variants["base"]["mean"]
        assert mean["images"] == 2 and np.isfinite(mean["abs_rel"])
        assert ">90" in mean["bins"]  # a KITTI-360 fisheye sees past 90 degrees: binned there too


def test_layout_errors(root, tmp_path):
    with pytest.raises(FileNotFoundError, match="image_02 images of 2013_05_28_drive_0009_sync.*data_2d_raw"):
        load_dataset("kitti360", root, sequence=9)
    with pytest.raises(ValueError, match=r"camera='image_00'.*\['image_02', 'image_03'\]"):
        load_dataset("kitti360", root, sequence=SEQUENCE, camera="image_00")
    with pytest.raises(ValueError, match="needs option.*sequence"):
        load_dataset("kitti360", root)
    with pytest.raises(ValueError, match="selects none"):
        load_dataset("kitti360", root, sequence=SEQUENCE, frames="10:20")
    (root / "calibration" / "calib_cam_to_velo.txt").unlink()
    with pytest.raises(FileNotFoundError, match=r"camera-to-Velodyne calibration not found: expected .*calib_cam_to_velo.txt"):
        load_dataset("kitti360", root, sequence=SEQUENCE)


def test_scan_without_image_pairs_and_bad_scan(root):
    scans = root / "data_3d_raw" / SEQUENCE / "velodyne_points" / "data"
    for f in scans.glob("*.bin"):
        f.unlink()
    with pytest.raises(FileNotFoundError, match="no frame of .* has both an image"):
        load_dataset("kitti360", root, sequence=SEQUENCE)
    np.zeros(5, np.float32).tofile(scans / "0000000000.bin")
    with pytest.raises(ValueError, match="multiple of 4"):
        load_dataset("kitti360", root, sequence=SEQUENCE)[0]


def test_nearest_point_wins_and_points_behind_are_kept(root):
    from tokenadapt.recipe.datasets.kitti360 import load_kitti360_calibration, project_scan

    camera, velo_to_cam = load_kitti360_calibration(root, "image_02")
    cam_to_velo = np.linalg.inv(velo_to_cam)
    ray = np.array([np.sin(np.radians(95.0)), 0.0, np.cos(np.radians(95.0))])  # behind the image plane, imaged
    pts_cam = np.stack([ray * 10.0, ray * 4.0, ray * 7.0])
    pts = pts_cam @ cam_to_velo[:3, :3].T + cam_to_velo[:3, 3]
    depth = project_scan(np.concatenate([pts, np.zeros((3, 1))], 1), velo_to_cam, camera)
    assert (depth > 0).sum() == 1 and depth.max() == pytest.approx(4.0, rel=1e-6)
    assert project_scan(np.concatenate([pts, np.zeros((3, 1))], 1), velo_to_cam, camera, "zdepth").max() == 0
    u, v = camera.project(torch.from_numpy(pts_cam[:1]))[0][0].tolist()
    assert depth[round(v), round(u)] > 0
