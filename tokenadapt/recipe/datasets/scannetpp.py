r"""ScanNet++ DSLR fisheye images with depth rendered from the laser-scan mesh, read in the toolkit's layout.

Layout (the ScanNet++ download, plus the toolkit's ``python -m common.render`` output)::

    <data_root>/splits/<split>.txt                  scene ids, one a line (nvs_sem_train, nvs_sem_val, ...)
    <data_root>/data/<scene>/dslr/resized_images/DSC01234.JPG     fisheye images (1752x1168)
    <data_root>/data/<scene>/dslr/resized_anon_masks/DSC01234.png 255 = keep, 0 = anonymized (optional)
    <data_root>/data/<scene>/dslr/colmap/cameras.txt              one OPENCV_FISHEYE camera
    <data_root>/data/<scene>/dslr/nerfstudio/transforms.json      the same camera (fl_x, ..., k1..k4)
    <data_root>/data/<scene>/dslr/train_test_lists.json           {"train": [...], "test": [...]}
    <depth_root>/<scene>/dslr/render_depth/DSC01234.png           uint16 millimetres, 0 = none

``depth_root`` is render.yml's ``output_dir``; the toolkit's default is ``<data_root>/data``. ``root`` may
also be one scene folder (``<data_root>/data/<scene>``).

**Choices.** The DSLR camera comes from ``colmap/cameras.txt`` (``camera_source="nerfstudio"`` reads
``transforms.json``); both hold COLMAP's parameters, whose principal point this package shifts by
-0.5 px (see ``tokenadapt.fisheye.camera_io``; the toolkit's own ``undistort.py`` passes it to
OpenCV unshifted). The toolkit does not say whether its rasterizer (renderpy) writes z-depth or ray
distance; ``depth_kind="zdepth"`` (a depth buffer's usual content) is the default, and
``depth_kind="raydist"`` reads the maps as ray distance. The images scored are ``images="all"`` of
``train_test_lists.json`` (or ``"train"`` / ``"test"``). The evaluation cap is 20 m, the far plane of
the toolkit's ``common/configs/render.yml``, beyond which the renders hold no depth.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from tokenadapt.fisheye import read_camera
from tokenadapt.recipe.data import DatasetMeta, camera_to_dict, load_depth, load_image, require_pil
from tokenadapt.recipe.datasets._common import EvalDataset, Geometry, need, parse_size
from tokenadapt.recipe.datasets.registry import DatasetOption, register_dataset

__all__ = ["ScanNetPP"]

_LAYOUT = "see tokenadapt.recipe.datasets.scannetpp for the layout of ScanNet++ and the toolkit's render output"


def _scene_list(value: Any) -> list[str]:
    names = value.split(",") if isinstance(value, str) else list(value)
    return [str(n).strip() for n in names if str(n).strip()]


class ScanNetPP(EvalDataset):
    """ScanNet++ DSLR images of one or more scenes with rendered depth (see the module docstring).

    Args:
        root: ScanNet++'s ``data_root`` (holding ``data/`` and ``splits/``) or one scene folder.
        scenes: scene ids (a list or ``"id1,id2"``); or
        split: the name of a ``splits/<split>.txt`` file listing them.
        images: which of ``train_test_lists.json`` to read: ``"all"``, ``"train"`` or ``"test"``.
        depth_root: where the rendered ``<scene>/dslr/render_depth/`` folders are; ``None`` = ``data/``.
        resize: output ``(h, w)`` (resize to cover, centre-crop; camera and depth follow); ``None`` = as stored.
        depth_kind: how to read the rendered maps, ``"zdepth"`` or ``"raydist"``.
        camera_source: ``"colmap"`` (``dslr/colmap/cameras.txt``) or ``"nerfstudio"``.
        masks: score only pixels the anonymization masks keep (where a mask file exists).
    """

    def __init__(self, root: str | os.PathLike[str], *, scenes: Any = None, split: str | None = None,
                 images: Literal["all", "train", "test"] = "all", depth_root: str | os.PathLike[str] | None = None,
                 resize: Any = None, depth_kind: Literal["zdepth", "raydist"] = "zdepth",
                 camera_source: Literal["colmap", "nerfstudio"] = "colmap", masks: bool = True) -> None:
        if images not in ("all", "train", "test"):
            raise ValueError(f"images={images!r}; expected 'all', 'train' or 'test'")
        if camera_source not in ("colmap", "nerfstudio"):
            raise ValueError(f"camera_source={camera_source!r}; expected 'colmap' or 'nerfstudio'")
        root = Path(need(Path(root), "ScanNet++ folder", _LAYOUT))
        data, scene_ids = self._scenes(root, scenes, split)
        depth_dir = Path(depth_root) if depth_root is not None else data
        self.scenes = scene_ids
        self.image_files, self.depth_files, self.mask_files, self.stems = [], [], [], []
        camera = None
        for scene in scene_ids:
            dslr = need(data / scene / "dslr", f"DSLR folder of scene {scene}", _LAYOUT)
            cam_file = dslr / ("colmap/cameras.txt" if camera_source == "colmap" else "nerfstudio/transforms.json")
            scene_camera = read_camera(need(cam_file, f"DSLR camera of scene {scene}", _LAYOUT))
            if camera is None:
                camera = scene_camera
            elif (scene_camera.width, scene_camera.height) != (camera.width, camera.height):
                raise ValueError(f"scene {scene}'s DSLR images are {scene_camera.width}x{scene_camera.height}, "
                                 f"scene {scene_ids[0]}'s {camera.width}x{camera.height}; read them separately")
            for name in self._names(dslr, images):
                stem = Path(name).stem
                self.image_files.append(need(dslr / "resized_images" / name, f"image {name} of scene {scene}", _LAYOUT))
                self.depth_files.append(need(depth_dir / scene / "dslr" / "render_depth" / f"{stem}.png",
                                             f"rendered depth of {scene}/{name}",
                                             "render it with the toolkit's python -m common.render, or pass "
                                             "depth_root= (render.yml's output_dir)"))
                mask = dslr / "resized_anon_masks" / f"{stem}.png"
                self.mask_files.append(mask if masks and mask.is_file() else None)
                self.stems.append(f"{scene}/{stem}")
        if not self.stems or camera is None:
            raise FileNotFoundError(f"no DSLR images listed for scenes {scene_ids} (images={images!r})")
        self.geometry = Geometry(camera.height, camera.width, parse_size(resize))
        self.camera = self.geometry.camera(camera)
        self.meta = DatasetMeta(depth_kind=depth_kind, camera=camera_to_dict(self.camera), depth_cap=20.0)

    @staticmethod
    def _scenes(root: Path, scenes: Any, split: str | None) -> tuple[Path, list[str]]:
        if (root / "dslr").is_dir():  # one scene folder
            return root.parent, [root.name]
        data = need(root / "data", "ScanNet++ data/ folder", _LAYOUT)
        if scenes is not None:
            ids = _scene_list(scenes)
        elif split is not None:
            ids = _scene_list(need(root / "splits" / f"{split}.txt", f"split file {split!r}", _LAYOUT)
                              .read_text().split())
        else:
            raise ValueError(f"{root} holds many scenes; pass scenes='<id>[,<id>...]' or split='<name>' "
                             f"(a file of {root / 'splits'})")
        if not ids:
            raise ValueError(f"scenes={scenes!r} / split={split!r} names no scene")
        return data, ids

    @staticmethod
    def _names(dslr: Path, images: str) -> list[str]:
        lists = dslr / "train_test_lists.json"
        if lists.is_file():
            listed = json.loads(lists.read_text())
            keys = ("train", "test") if images == "all" else (images,)
            return [n for k in keys for n in listed.get(k, [])]
        if images != "all":
            raise FileNotFoundError(f"images={images!r} needs {lists}, which does not exist")
        return sorted(p.name for p in (dslr / "resized_images").glob("*") if p.suffix.lower() in (".jpg", ".png"))

    def _load(self, index: int) -> tuple[torch.Tensor, np.ndarray, np.ndarray]:
        image = load_image(self.image_files[index])
        depth = load_depth(self.depth_files[index], png_depth_scale=1000.0)  # millimetres
        mask = np.ones(depth.shape, dtype=bool)
        if self.mask_files[index] is not None:
            raw = np.asarray(require_pil().open(self.mask_files[index]))
            mask = (raw[..., 0] if raw.ndim == 3 else raw) != 0
        g = self.geometry
        return g.image(image), g.depth(depth), g.depth(mask)


OPTIONS = (
    DatasetOption("scenes", str, None, "scene ids, comma-separated (or give --split)"),
    DatasetOption("split", str, None, "a splits/<name>.txt file listing the scenes, e.g. nvs_sem_val"),
    DatasetOption("images", str, "all", "images of train_test_lists.json", choices=("all", "train", "test")),
    DatasetOption("depth_root", str, None, "render.yml's output_dir; default: <root>/data"),
    DatasetOption("resize", str, None, "output HxW, e.g. 462x616 (the paper's test size); default: as stored"),
    DatasetOption("depth_kind", str, "zdepth", "what the rendered maps hold", choices=("zdepth", "raydist")),
    DatasetOption("camera_source", str, "colmap", "calibration file", choices=("colmap", "nerfstudio")),
    DatasetOption("masks", bool, True, "score only pixels the anonymization masks keep"),
)
register_dataset("scannetpp", ScanNetPP, OPTIONS)
