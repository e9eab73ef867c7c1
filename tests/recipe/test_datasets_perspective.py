"""The perspective training-set reader and the dataset registry."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from PIL import Image

from tokenadapt.fisheye import BrownConrady, Pinhole, perspective_to_fisheye
from tokenadapt.recipe.data import as_image_dataset
from tokenadapt.recipe.datasets import DatasetOption, dataset_names, dataset_options, load_dataset, register_dataset


def _save(path, image):
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray((image.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)).save(path)


def _smooth(h, w):
    v, u = torch.meshgrid(torch.linspace(0, 1, h), torch.linspace(0, 1, w), indexing="ij")
    return torch.stack([0.5 + 0.4 * torch.sin(15 * u), 0.5 + 0.4 * torch.cos(12 * v), 0.5 + 0.3 * torch.sin(9 * (u + v))])


def test_fixed_fov(tmp_path):
    _save(tmp_path / "a" / "0.png", _smooth(40, 80))
    _save(tmp_path / "b.jpg", _smooth(40, 80))
    data = load_dataset("perspective", tmp_path, size="20x20", fov_deg=90.0)
    assert len(data) == 2 and data.stems == ["a/0", "b"]
    item = data[0]
    assert item["image"].shape == (3, 20, 20) and item["camera"]["model"] == "pinhole"
    # Resized to 20x40, the centre 20 columns keep half the width: tan(fov/2) halves.
    assert data.source_fov == pytest.approx(2 * math.degrees(math.atan(0.5)), abs=1e-9)
    assert as_image_dataset(data)[1].shape == (3, 20, 20)  # what the trainer reads


def test_colmap_pinhole_camera(tmp_path):
    _save(tmp_path / "img" / "0.png", _smooth(30, 40))
    (tmp_path / "cameras.txt").write_text("1 PINHOLE 40 30 20.0 20.0 20.0 15.0\n")
    data = load_dataset("perspective", tmp_path / "img", size=(30, 40), camera=str(tmp_path / "cameras.txt"))
    assert data.source_fov == pytest.approx(2 * math.degrees(math.atan(1.0)))
    torch.testing.assert_close(data[0]["image"], torch.from_numpy(
        np.asarray(Image.open(tmp_path / "img" / "0.png"), dtype=np.float32) / 255).permute(2, 0, 1))


def test_distorted_images_come_back_on_their_pinhole(tmp_path):
    # Photograph a smooth scene through OpenCV distortion, then read it back undistorted.
    pinhole = Pinhole(60.0, 60.0, 39.5, 29.5, 80, 60).to(dtype=torch.float64)
    lens = BrownConrady(60.0, 60.0, 39.5, 29.5, 80, 60, k1=-0.15, k2=0.02, p1=1e-3).to(dtype=torch.float64)
    scene = _smooth(60, 80)
    photo, _ = perspective_to_fisheye(scene.double(), pinhole, lens)
    _save(tmp_path / "img" / "0.png", photo.float())
    line = "1 OPENCV 80 60 60.0 60.0 40.0 30.0 -0.15 0.02 0.001 0.0"
    data = load_dataset("perspective", tmp_path / "img", size="60x80", camera={"fl_x": 60.0, "fl_y": 60.0,
                        "cx": 40.0, "cy": 30.0, "w": 80, "h": 60, "k1": -0.15, "k2": 0.02, "p1": 1e-3,
                        "camera_model": "OPENCV"})
    back = data[0]["image"]
    inner = (slice(None), slice(8, -8), slice(8, -8))
    err, before = (back - scene)[inner].abs().mean(), (photo.float() - scene)[inner].abs().mean()
    assert err < 0.005 and before > 5 * err  # undistortion undoes the lens (measured: 0.0015 vs 0.0167)
    with pytest.raises(ValueError, match="undistort=False"):
        load_dataset("perspective", tmp_path / "img", size=20, camera=line, undistort=False)


def test_perspective_errors(tmp_path):
    _save(tmp_path / "0.png", _smooth(30, 40))
    with pytest.raises(ValueError, match="exactly one of camera="):
        load_dataset("perspective", tmp_path, size=20)
    with pytest.raises(ValueError, match="needs option.*size"):
        load_dataset("perspective", tmp_path, fov_deg=60.0)
    with pytest.raises(ValueError, match="fov_deg=200"):
        load_dataset("perspective", tmp_path, size=20, fov_deg=200)
    with pytest.raises(ValueError, match="camera is 30x50 .* images are 30x40"):
        load_dataset("perspective", tmp_path, size=20, camera="1 PINHOLE 50 30 20 20 25 15")[0]
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no images"):
        load_dataset("perspective", tmp_path / "empty", size=20, fov_deg=60.0)


def test_registry():
    assert dataset_names() == ["kitti360", "perspective", "scannetpp"]
    options = {o.name: o for o in dataset_options("kitti360")}
    assert options["sequence"].required and options["camera"].choices == ("image_02", "image_03")
    assert all(isinstance(o, DatasetOption) and o.help for n in dataset_names() for o in dataset_options(n))
    with pytest.raises(ValueError, match="'waymo' is unknown; registered datasets: \\['kitti360'"):
        load_dataset("waymo", ".")
    with pytest.raises(ValueError, match="'kitti360' is already registered"):
        register_dataset("kitti360", dict, ())


def test_camera_dict_round_trip_for_the_new_models():
    from tokenadapt.fisheye import UnifiedCamera
    from tokenadapt.recipe.data import camera_from_dict, camera_to_dict

    for cam in (BrownConrady(60.0, 61.0, 39.5, 29.5, 80, 60, k1=-0.15, k3=0.01, p2=1e-3),
                UnifiedCamera(60.0, 61.0, 39.5, 29.5, 2.2, 80, 60, k1=0.02, k2=1.6, p1=4e-4)):
        back = camera_from_dict(camera_to_dict(cam), height=60, width=80)
        assert type(back) is type(cam)
        assert {n: float(v) for n, v in back.params().items()} == {n: float(v) for n, v in cam.params().items()}
    with pytest.raises(ValueError, match="expected one camera of the models"):
        camera_to_dict(BrownConrady(torch.ones(2), 1.0, 0.0, 0.0, 4, 4))
