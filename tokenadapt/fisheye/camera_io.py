r"""Cameras as users have them: KITTI-360 calibration YAML, COLMAP ``cameras.txt``, nerfstudio ``transforms.json``.

:func:`read_camera` takes a file or an already parsed dict and returns a ``tokenadapt.fisheye``
camera in float64; :func:`write_camera` writes one back, and ``read_camera(write_camera(c, path))``
gives ``c`` again (same class, size and parameters).

==================  ==========================================  ==============================
format              models                                      camera class
==================  ==========================================  ==============================
KITTI-360 ``.yaml``  ``model_type: MEI``                         :class:`UnifiedCamera`
COLMAP ``.txt``      ``SIMPLE_PINHOLE``, ``PINHOLE``             :class:`Pinhole`
                     ``SIMPLE_RADIAL``, ``RADIAL``, ``OPENCV``   :class:`BrownConrady`
                     ``OPENCV_FISHEYE``                          :class:`KannalaBrandt`
nerfstudio ``.json`` ``PINHOLE``, ``OPENCV``, ``OPENCV_FISHEYE`` as COLMAP's
==================  ==========================================  ==============================

**Pixel conventions.** This package puts pixel centres at integer coordinates (OpenCV). COLMAP
puts the top-left pixel's centre at ``(0.5, 0.5)`` and nerfstudio casts rays through ``i + 0.5``
with the same intrinsics, so their ``cx, cy`` are 0.5 larger: reading subtracts 0.5, writing adds
it. KITTI-360's YAML is camodocal's ``CataCamera`` format (``gamma1, gamma2, u0, v0``), whose
principal point is in OpenCV's convention already; it is read as is.

**Parsing.** The KITTI-360 files start ``%YAML:1.0`` (OpenCV ``FileStorage``), which PyYAML rejects; a
small reader for the subset they use (nested ``key: value`` maps of numbers and strings) parses them,
so neither OpenCV nor PyYAML is needed. Nothing read is ever executed.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from tokenadapt._atomic import atomic_write
from tokenadapt.fisheye.brown_conrady import BrownConrady
from tokenadapt.fisheye.camera import Camera
from tokenadapt.fisheye.kannala_brandt import KannalaBrandt
from tokenadapt.fisheye.pinhole import Pinhole
from tokenadapt.fisheye.unified import UnifiedCamera

__all__ = ["COLMAP_MODELS", "NERFSTUDIO_MODELS", "read_camera", "read_colmap_cameras", "write_camera"]

# COLMAP model name -> its parameter list (COLMAP's src/colmap/sensor/models.h order).
COLMAP_MODELS: dict[str, tuple[str, ...]] = {
    "SIMPLE_PINHOLE": ("f", "cx", "cy"),
    "PINHOLE": ("fx", "fy", "cx", "cy"),
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k1"),
    "RADIAL": ("f", "cx", "cy", "k1", "k2"),
    "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
    "OPENCV_FISHEYE": ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4"),
}
NERFSTUDIO_MODELS: tuple[str, ...] = ("PINHOLE", "OPENCV", "OPENCV_FISHEYE")
_CENTRE_SHIFT = 0.5  # COLMAP / nerfstudio principal point minus ours
_COLMAP_LINE = re.compile(r"^\s*\d+\s+[A-Z_]+\s+\d+\s+\d+(\s+\S+)*\s*$")


def read_camera(source: str | os.PathLike[str] | Mapping[str, Any], *, camera_id: int | None = None) -> Camera:
    """A camera from a calibration file, a parsed calibration dict, or one COLMAP ``cameras.txt`` line.

    Args:
        source: a path (``.yaml`` / ``.yml``: KITTI-360; ``.txt``: COLMAP ``cameras.txt``; ``.json``:
            nerfstudio ``transforms.json``), a dict as those files parse to, or a COLMAP camera line.
        camera_id: which camera of a ``cameras.txt`` holding several (default: its only one).

    >>> cam = read_camera("1 PINHOLE 640 480 500 500 320.5 240.5")
    >>> type(cam).__name__, float(cam.cx), cam.width
    ('Pinhole', 320.0, 640)
    """
    if isinstance(source, Mapping):
        if "model_type" in source:
            return _from_kitti360(source, "the given dict")
        if "camera_model" in source or "fl_x" in source or "frames" in source:
            return _from_nerfstudio(source, "the given dict")
        raise ValueError(f"a camera dict with keys {sorted(source)[:8]} is neither a KITTI-360 calibration "
                         "('model_type') nor a nerfstudio transforms.json ('camera_model', 'fl_x'); give one of those")
    if not isinstance(source, (str, os.PathLike)):
        raise TypeError(f"source has type {type(source).__name__}; expected a path, a dict or a COLMAP line")
    if isinstance(source, str) and _COLMAP_LINE.match(source) and not Path(source).exists():
        return _from_colmap_line(source, "the given line")[1]
    path = Path(source)
    if not path.is_file():
        raise FileNotFoundError(f"camera file {str(path)!r} does not exist")
    suffix = path.suffix.lower()
    if suffix in (".yaml", ".yml"):
        return _from_kitti360(parse_opencv_yaml(path.read_text()), str(path))
    if suffix == ".json":
        return _from_nerfstudio(json.loads(path.read_text()), str(path))
    if suffix == ".txt":
        cameras = read_colmap_cameras(path)
        if camera_id is None:
            if len(cameras) != 1:
                raise ValueError(f"{path} holds cameras {sorted(cameras)}; pass camera_id= to pick one")
            return next(iter(cameras.values()))
        if camera_id not in cameras:
            raise ValueError(f"camera_id={camera_id} is not in {path}; it holds {sorted(cameras)}")
        return cameras[camera_id]
    raise ValueError(f"{path}: unknown calibration file type {suffix!r}; expected .yaml (KITTI-360), "
                     ".txt (COLMAP cameras.txt) or .json (nerfstudio transforms.json)")


def read_colmap_cameras(path: str | os.PathLike[str]) -> dict[int, Camera]:
    """Every camera of a COLMAP ``cameras.txt``, by ``CAMERA_ID``; ``#`` lines are comments."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"COLMAP cameras file {str(path)!r} does not exist")
    cameras: dict[int, Camera] = {}
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip() and not line.lstrip().startswith("#"):
            cam_id, camera = _from_colmap_line(line, f"{path}:{number}")
            cameras[cam_id] = camera
    if not cameras:
        raise ValueError(f"{path} lists no camera; expected lines 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS...'")
    return cameras


def write_camera(camera: Camera, path: str | os.PathLike[str], *, camera_id: int = 1,
                 name: str = "image_02") -> Path:
    """Write ``camera`` in the format its suffix names (see :func:`read_camera`); returns the path.

    Args:
        camera: an unbatched camera.
        path: ``.yaml`` (KITTI-360, unified cameras only), ``.txt`` (COLMAP) or ``.json`` (nerfstudio;
            a file with the camera keys only, no frames).
        camera_id: the COLMAP ``CAMERA_ID``.
        name: the KITTI-360 ``camera_name``.
    """
    if camera.batch_shape:
        raise ValueError(f"camera holds a batch of {camera.batch_shape[0]}; a calibration file describes one")
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix in (".yaml", ".yml"):
        text = _to_kitti360(camera, name)
    elif suffix == ".txt":
        text = ("# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
                f"# Number of cameras: 1\n{_to_colmap_line(camera, camera_id)}\n")
    elif suffix == ".json":
        text = json.dumps(_to_nerfstudio(camera), indent=4) + "\n"
    else:
        raise ValueError(f"{path}: unknown calibration file type {suffix!r}; expected .yaml, .txt or .json")
    return atomic_write(path, lambda f: f.write(text.encode()))  # a reader never sees half a file


# ----------------------------------------------------------------------------- KITTI-360 (MEI YAML)

def parse_opencv_yaml(text: str) -> dict[str, Any]:
    """The subset of OpenCV ``FileStorage`` YAML that calibration files use: nested maps of scalars.

    >>> parse_opencv_yaml("%YAML:1.0\\n---\\nmodel_type: MEI\\nmirror_parameters:\\n   xi: 2.5e+00\\n")
    {'model_type': 'MEI', 'mirror_parameters': {'xi': 2.5}}
    """
    root: dict[str, Any] = {}
    stack: list[tuple[int, dict[str, Any]]] = [(-1, root)]
    for number, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].rstrip() if not raw.lstrip().startswith("%") else ""
        if not line.strip() or line.strip() == "---":
            continue
        indent = len(line) - len(line.lstrip())
        key, sep, value = line.strip().partition(":")
        if not sep or not key:
            raise ValueError(f"line {number} {raw.strip()!r} is not 'key: value'; only nested maps of scalars "
                             "are read (OpenCV FileStorage YAML as KITTI-360 writes it)")
        while indent <= stack[-1][0]:
            stack.pop()
        parent = stack[-1][1]
        value = value.strip()
        if value == "":
            child: dict[str, Any] = {}
            parent[key.strip()] = child
            stack.append((indent, child))
        else:
            parent[key.strip()] = _scalar(value)
    return root


def _scalar(text: str) -> Any:
    if len(text) >= 2 and text[0] == text[-1] and text[0] in "'\"":
        return text[1:-1]
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def _from_kitti360(data: Mapping[str, Any], where: str) -> UnifiedCamera:
    model = data.get("model_type")
    if model != "MEI":
        raise ValueError(f"{where}: model_type={model!r}; expected 'MEI' (the only model KITTI-360's fisheye "
                         "calibration files use)")
    try:
        xi = data["mirror_parameters"]["xi"]
        dist = data["distortion_parameters"]
        proj = data["projection_parameters"]
        values = [proj["gamma1"], proj["gamma2"], proj["u0"], proj["v0"], xi]
        ks = {n: dist[n] for n in ("k1", "k2", "p1", "p2")}
        width, height = int(data["image_width"]), int(data["image_height"])
    except (KeyError, TypeError) as err:
        raise ValueError(f"{where}: a KITTI-360 MEI calibration needs image_width, image_height, "
                         f"mirror_parameters.xi, distortion_parameters.k1/k2/p1/p2 and projection_parameters."
                         f"gamma1/gamma2/u0/v0; {err} is missing") from err
    return UnifiedCamera(*_f64(values), width, height, **dict(zip(ks, _f64(list(ks.values())))))


def _to_kitti360(camera: Camera, name: str) -> str:
    if not isinstance(camera, UnifiedCamera):
        raise ValueError(f"KITTI-360 YAML holds MEI (unified) cameras, not {type(camera).__name__}; write it "
                         "as COLMAP .txt or nerfstudio .json instead")
    p = {n: float(t) for n, t in camera.params().items()}
    return (f"%YAML:1.0\n---\nmodel_type: MEI\ncamera_name: {name}\nimage_width: {camera.width}\n"
            f"image_height: {camera.height}\nmirror_parameters:\n   xi: {p['xi']!r}\ndistortion_parameters:\n"
            + "".join(f"   {n}: {p[n]!r}\n" for n in ("k1", "k2", "p1", "p2"))
            + "projection_parameters:\n"
            + "".join(f"   {k}: {p[n]!r}\n" for k, n in (("gamma1", "fx"), ("gamma2", "fy"), ("u0", "cx"), ("v0", "cy"))))


# ----------------------------------------------------------------------------- COLMAP

def _from_colmap_line(line: str, where: str) -> tuple[int, Camera]:
    fields = line.split()
    if len(fields) < 4:
        raise ValueError(f"{where}: {line.strip()!r} is not 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS...'")
    model = fields[1]
    if model not in COLMAP_MODELS:
        raise ValueError(f"{where}: COLMAP camera model {model!r} is not supported; known models: "
                         f"{sorted(COLMAP_MODELS)}")
    names = COLMAP_MODELS[model]
    try:
        cam_id, width, height = int(fields[0]), int(fields[2]), int(fields[3])
        values = [float(v) for v in fields[4:]]
    except ValueError as err:
        raise ValueError(f"{where}: {line.strip()!r}: {err}") from err
    if len(values) != len(names):
        raise ValueError(f"{where}: {model} takes {len(names)} parameters {list(names)}, got {len(values)}")
    p = dict(zip(names, values))
    if "f" in p:
        p["fx"] = p["fy"] = p.pop("f")
    p["cx"] -= _CENTRE_SHIFT
    p["cy"] -= _CENTRE_SHIFT
    return cam_id, _build(model, p, width, height)


def _build(model: str, p: dict[str, float], width: int, height: int) -> Camera:
    """The camera of a COLMAP / nerfstudio model from its (OpenCV-convention) parameters; missing ones are 0."""
    get = lambda *names: _f64([p.get(n, 0.0) for n in names])
    if model in ("SIMPLE_PINHOLE", "PINHOLE"):
        return Pinhole(*get("fx", "fy", "cx", "cy"), width, height)
    if model == "OPENCV_FISHEYE":
        return KannalaBrandt(*get("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4"), width, height)
    ks = dict(zip(("k1", "k2", "k3", "p1", "p2"), get("k1", "k2", "k3", "p1", "p2")))
    return BrownConrady(*get("fx", "fy", "cx", "cy"), width, height, **ks)


def _colmap_params(camera: Camera) -> tuple[str, dict[str, float]]:
    p = {n: float(t) for n, t in camera.params().items()}
    p["cx"] += _CENTRE_SHIFT
    p["cy"] += _CENTRE_SHIFT
    if isinstance(camera, KannalaBrandt):
        return "OPENCV_FISHEYE", p
    if isinstance(camera, BrownConrady):
        return "OPENCV", p
    if isinstance(camera, Pinhole):
        return "PINHOLE", p
    raise ValueError(f"COLMAP and nerfstudio have no model for {type(camera).__name__}; write a unified "
                     "camera as KITTI-360 .yaml")


def _to_colmap_line(camera: Camera, camera_id: int) -> str:
    model, p = _colmap_params(camera)
    if model == "OPENCV" and p["k3"] != 0:
        raise ValueError(f"k3={p['k3']!r}: COLMAP's OPENCV model has no k3; write the camera as nerfstudio .json")
    return " ".join([str(camera_id), model, str(camera.width), str(camera.height)]
                    + [repr(p[n]) for n in COLMAP_MODELS[model]])


# ----------------------------------------------------------------------------- nerfstudio

def _from_nerfstudio(data: Mapping[str, Any], where: str) -> Camera:
    if "fl_x" not in data and data.get("frames"):
        data = {**data, **data["frames"][0]}  # per-frame intrinsics: the first frame's
    model = data.get("camera_model", "OPENCV")  # nerfstudio's default
    if model not in NERFSTUDIO_MODELS:
        raise ValueError(f"{where}: nerfstudio camera_model {model!r} is not supported; known models: "
                         f"{list(NERFSTUDIO_MODELS)}")
    try:
        p = {n: float(data[n]) for n in ("fl_x", "fl_y", "cx", "cy")}
        width, height = int(data["w"]), int(data["h"])
    except KeyError as err:
        raise ValueError(f"{where}: a nerfstudio camera needs fl_x, fl_y, cx, cy, w and h; {err} is missing") from err
    p["fx"], p["fy"] = p.pop("fl_x"), p.pop("fl_y")
    p["cx"] -= _CENTRE_SHIFT
    p["cy"] -= _CENTRE_SHIFT
    extra = ("k1", "k2", "k3", "k4") if model == "OPENCV_FISHEYE" else ("k1", "k2", "k3", "p1", "p2")
    if model == "OPENCV" and float(data.get("k4", 0.0)) != 0.0:
        raise ValueError(f"{where}: k4={data['k4']!r} on an OPENCV camera (a rational model) is not supported")
    p.update({n: float(data.get(n, 0.0)) for n in extra})
    return _build(model, p, width, height)


def _to_nerfstudio(camera: Camera) -> dict[str, Any]:
    model, p = _colmap_params(camera)
    out: dict[str, Any] = {"camera_model": model, "fl_x": p["fx"], "fl_y": p["fy"], "cx": p["cx"], "cy": p["cy"],
                           "w": camera.width, "h": camera.height}
    names = {"OPENCV_FISHEYE": ("k1", "k2", "k3", "k4"), "OPENCV": ("k1", "k2", "k3", "p1", "p2")}.get(model, ())
    return out | {n: p[n] for n in names}


def _f64(values: list[Any]) -> list[torch.Tensor]:
    try:
        return [torch.tensor(float(v), dtype=torch.float64) for v in values]
    except (TypeError, ValueError) as err:
        raise ValueError(f"camera parameters {values}: expected numbers ({err})") from err
