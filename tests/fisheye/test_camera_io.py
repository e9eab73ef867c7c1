"""Calibration files: KITTI-360 MEI YAML, COLMAP cameras.txt, nerfstudio transforms.json; read(write(c)) == c."""

import json

import cv2
import numpy as np
import pytest
import torch

from tokenadapt.fisheye import (
    BrownConrady,
    KannalaBrandt,
    Pinhole,
    UnifiedCamera,
    read_camera,
    read_colmap_cameras,
    write_camera,
)
from tokenadapt.fisheye.camera_io import COLMAP_MODELS, parse_opencv_yaml

# The layout of KITTI-360's calibration/image_02.yaml (OpenCV FileStorage, camodocal's CataCamera keys).
KITTI_YAML = """%YAML:1.0
---
model_type: MEI
camera_name: image_02
image_width: 1400
image_height: 1400
mirror_parameters:
   xi: 2.2134047507854890e+00
distortion_parameters:
   k1: 1.6798235660113681e-02
   k2: 1.6548773243373522e+00
   p1: 4.2223943394772046e-04
   p2: 4.2462134260997584e-04
projection_parameters:
   gamma1: 1.3363220825849971e+03
   gamma2: 1.3357883350012958e+03
   u0: 7.1694323510126321e+02
   v0: 7.0576498308221585e+02
"""


def _same(a, b):
    assert type(a) is type(b) and (a.width, a.height) == (b.width, b.height)
    pa, pb = a.params(), b.params()
    assert set(pa) == set(pb)
    for name in pa:
        torch.testing.assert_close(pa[name].double(), pb[name].double(), atol=1e-12, rtol=0, msg=name)


def f64(*values):
    return [torch.tensor(v, dtype=torch.float64) for v in values]


CAMERAS = {
    "unified": lambda: UnifiedCamera(*f64(1336.3, 1335.8, 716.9, 705.8, 2.21), 1400, 1400,
                                     *f64(0.0168, 1.65, 4.2e-4, 4.2e-4)),
    "kannala_brandt": lambda: KannalaBrandt(*f64(600.1, 600.3, 875.5, 583.2, -0.03, 0.004, -0.001, 2e-4), 1752, 1168),
    "pinhole": lambda: Pinhole(*f64(500.0, 510.0, 319.5, 239.25), 640, 480),
    "brown_conrady": lambda: BrownConrady(*f64(500.0, 505.0, 320.1, 241.7), 640, 480,
                                          **dict(zip(("k1", "k2", "p1", "p2"), f64(-0.1, 0.02, 1e-3, -5e-4)))),
}
SUFFIXES = {"unified": [".yaml"], "kannala_brandt": [".txt", ".json"], "pinhole": [".txt", ".json"],
            "brown_conrady": [".txt", ".json"]}


@pytest.mark.parametrize(("name", "suffix"), [(n, s) for n, ss in SUFFIXES.items() for s in ss])
def test_read_of_write_is_the_camera(tmp_path, name, suffix):
    camera = CAMERAS[name]()
    path = write_camera(camera, tmp_path / f"camera{suffix}")
    _same(read_camera(path), camera)


def test_kitti360_yaml(tmp_path):
    path = tmp_path / "image_02.yaml"
    path.write_text(KITTI_YAML)
    cam = read_camera(path)
    assert isinstance(cam, UnifiedCamera) and (cam.width, cam.height) == (1400, 1400) and cam.dtype == torch.float64
    expected = dict(fx=1336.3220825849971, fy=1335.7883350012958, cx=716.94323510126321, cy=705.76498308221585,
                    xi=2.2134047507854890, k1=0.016798235660113681, k2=1.6548773243373522,
                    p1=4.2223943394772046e-04, p2=4.2462134260997584e-04)
    assert {n: float(v) for n, v in cam.params().items()} == expected
    _same(read_camera(parse_opencv_yaml(KITTI_YAML)), cam)  # a parsed dict reads the same
    # Written back, the file keeps the layout KITTI-360's toolkit parses.
    text = write_camera(cam, tmp_path / "out.yaml").read_text()
    assert text.startswith("%YAML:1.0\n---\nmodel_type: MEI\n") and "   gamma1: 1336.322" in text


def test_kitti360_yaml_errors(tmp_path):
    bad = tmp_path / "image_02.yaml"
    bad.write_text(KITTI_YAML.replace("model_type: MEI", "model_type: KANNALA_BRANDT"))
    with pytest.raises(ValueError, match="model_type='KANNALA_BRANDT'; expected 'MEI'"):
        read_camera(bad)
    bad.write_text(KITTI_YAML.replace("   xi:", "   chi:"))
    with pytest.raises(ValueError, match="mirror_parameters.xi"):
        read_camera(bad)
    with pytest.raises(FileNotFoundError, match="nothere.yaml"):
        read_camera(tmp_path / "nothere.yaml")
    with pytest.raises(ValueError, match="unified"):
        write_camera(CAMERAS["pinhole"](), tmp_path / "x.yaml")


# COLMAP lines and what OpenCV computes from them (principal point 0.5 smaller in OpenCV's convention).
COLMAP_LINES = {
    "SIMPLE_PINHOLE": "3 SIMPLE_PINHOLE 640 480 500.0 320.0 240.0",
    "PINHOLE": "1 PINHOLE 640 480 500.0 510.0 320.0 240.0",
    "SIMPLE_RADIAL": "2 SIMPLE_RADIAL 640 480 500.0 320.0 240.0 -0.05",
    "RADIAL": "4 RADIAL 640 480 500.0 320.0 240.0 -0.05 0.01",
    "OPENCV": "5 OPENCV 640 480 500.0 505.0 320.0 240.0 -0.1 0.02 0.001 -0.0005",
    "OPENCV_FISHEYE": "6 OPENCV_FISHEYE 1752 1168 600.0 601.0 876.0 584.0 -0.03 0.004 -0.001 0.0002",
}


def _opencv_of(line):
    _, model, _, _, *values = line.split()
    p = dict(zip(COLMAP_MODELS[model], map(float, values)))
    fx, fy = (p["f"], p["f"]) if "f" in p else (p["fx"], p["fy"])
    K = np.array([[fx, 0, p["cx"] - 0.5], [0, fy, p["cy"] - 0.5], [0, 0, 1.0]])
    if model == "OPENCV_FISHEYE":
        return K, np.array([p[k] for k in ("k1", "k2", "k3", "k4")]), True
    return K, np.array([p.get(k, 0.0) for k in ("k1", "k2", "p1", "p2")]), False


@pytest.mark.parametrize("model", list(COLMAP_LINES))
def test_colmap_line_projects_like_opencv(model):
    line = COLMAP_LINES[model]
    cam = read_camera(line)
    assert isinstance(cam, {"OPENCV_FISHEYE": KannalaBrandt, "PINHOLE": Pinhole, "SIMPLE_PINHOLE": Pinhole}
                      .get(model, BrownConrady))
    K, D, fisheye = _opencv_of(line)
    pts = np.random.default_rng(0).uniform(-0.4, 0.4, (100, 3)) + [0, 0, 1.5]
    if fisheye:
        expected = cv2.fisheye.projectPoints(pts[:, None], np.zeros(3), np.zeros(3), K, D)[0][:, 0]
    else:
        expected = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, D)[0][:, 0]
    pixels, valid = cam.project(torch.from_numpy(pts))
    assert valid.all()
    np.testing.assert_allclose(pixels.numpy(), expected, atol=1e-6, rtol=0)


def test_colmap_cameras_txt(tmp_path):
    path = tmp_path / "cameras.txt"
    path.write_text("# Camera list with one line of data per camera:\n# Number of cameras: 2\n"
                    + COLMAP_LINES["PINHOLE"] + "\n\n" + COLMAP_LINES["OPENCV_FISHEYE"] + "\n")
    assert sorted(read_colmap_cameras(path)) == [1, 6]
    with pytest.raises(ValueError, match=r"holds cameras \[1, 6\]; pass camera_id="):
        read_camera(path)
    assert isinstance(read_camera(path, camera_id=6), KannalaBrandt)
    with pytest.raises(ValueError, match="camera_id=2 is not in"):
        read_camera(path, camera_id=2)


@pytest.mark.parametrize("model", ["FOV", "THIN_PRISM_FISHEYE", "FULL_OPENCV"])
def test_unknown_colmap_model_is_refused_by_name(model):
    with pytest.raises(ValueError, match=f"{model}.*known models.*OPENCV_FISHEYE"):
        read_camera(f"1 {model} 640 480 500 320 240 0.1")


def test_colmap_parameter_count_and_k3():
    with pytest.raises(ValueError, match=r"PINHOLE takes 4 parameters"):
        read_camera("1 PINHOLE 640 480 500 320 240")
    cam = BrownConrady(500.0, 500.0, 320.0, 240.0, 640, 480, k3=0.01)
    with pytest.raises(ValueError, match="k3=.*nerfstudio"):
        write_camera(cam, "cameras.txt")


def test_nerfstudio_transforms_as_scannetpp_writes_them(tmp_path):
    # ScanNet++ dslr/nerfstudio/transforms.json: the COLMAP camera's parameters at the top level, plus frames.
    data = {"fl_x": 600.0, "fl_y": 601.0, "cx": 876.0, "cy": 584.0, "w": 1752, "h": 1168,
            "k1": -0.03, "k2": 0.004, "k3": -0.001, "k4": 0.0002, "camera_model": "OPENCV_FISHEYE",
            "frames": [{"file_path": "DSC00001.JPG", "transform_matrix": np.eye(4).tolist()}],
            "test_frames": [{"file_path": "DSC00002.JPG", "transform_matrix": np.eye(4).tolist()}]}
    path = tmp_path / "transforms.json"
    path.write_text(json.dumps(data))
    from_json, from_colmap = read_camera(path), read_camera(COLMAP_LINES["OPENCV_FISHEYE"])
    _same(from_json, from_colmap)
    _same(read_camera(data), from_colmap)
    with pytest.raises(ValueError, match="EQUIRECTANGULAR.*known models"):
        read_camera({**data, "camera_model": "EQUIRECTANGULAR"})
    with pytest.raises(ValueError, match="fl_y"):
        read_camera({k: v for k, v in data.items() if k != "fl_y"})


def test_source_errors(tmp_path):
    with pytest.raises(ValueError, match="neither a KITTI-360"):
        read_camera({"fx": 1.0})
    with pytest.raises(TypeError, match="int"):
        read_camera(3)
    (tmp_path / "cam.xml").write_text("<x/>")
    with pytest.raises(ValueError, match="'.xml'"):
        read_camera(tmp_path / "cam.xml")
    with pytest.raises(ValueError, match="is not 'key: value'"):
        parse_opencv_yaml("%YAML:1.0\n- 1\n")
