"""Data for the fisheye recipe: evaluation folders with ground truth, and training image folders.

Evaluation dataset folder
-------------------------
::

    my_benchmark/
      dataset.json            # optional; see below
      images/<stem>.png|jpg   # RGB (or grey) images, any size, searched recursively
      depth/<stem>.npy|.npz|.png
      masks/<stem>.png        # optional; non-zero = pixel may be scored

``<stem>`` is the image's path under ``images/`` without its extension (``seq1/000.png`` pairs
with ``depth/seq1/000.npy``). Ground truth has the image's height and width and is in metres:

* ``.npy``: one float array ``(H, W)``;
* ``.npz``: the array named ``depth`` (or the file's only array);
* ``.png``: 16-bit integers, divided by ``png_depth_scale`` (1000 = millimetres).

0, negative and non-finite values mean "no measurement". ``dataset.json`` (all keys optional)::

    {
      "depth_kind": "zdepth",        # or "raydist": distance along the ray (ScanNet++, KITTI-360 fisheye)
      "png_depth_scale": 1000,       # PNG value / scale = metres
      "depth_cap": 10.0,             # evaluation cap in metres (MiDaS protocol); default 80
      "min_depth": 0.001,            # smallest depth scored
      "camera": {"model": "kannala_brandt", "width": 616, "height": 462,
                 "fx": 200.0, "fy": 200.0, "cx": 308.0, "cy": 231.0,
                 "k1": 1.0, "k2": 0.0, "k3": 0.0, "k4": 0.0}
    }

The camera is needed only to turn ray distance into z-depth and for the ``rectify`` baseline;
prediction never needs it. ``model`` is ``"kannala_brandt"``, ``"pinhole"``, ``"unified"`` (with
optional ``xi``, ``k1, k2, p1, p2``) or ``"brown_conrady"`` (``k1, k2, k3, p1, p2``);
:func:`camera_to_dict` writes one from a camera.

Training image folder
---------------------
Any folder of perspective images (``.jpg``, ``.jpeg``, ``.png``, searched recursively) becomes an
:class:`ImageFolder` of ``(3, H, W)`` tensors in ``[0, 1]``, resized to cover the training size and
cropped. :func:`as_image_dataset` also accepts any ``torch.utils.data.Dataset``.
"""

from __future__ import annotations

import json
import math
import os
import warnings
import zipfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import Dataset

from tokenadapt.recipe.errors import UnreadableFileError, unreadable

__all__ = [
    "IMAGE_EXTENSIONS",
    "DatasetMeta",
    "DepthDataset",
    "ImageFolder",
    "as_image_dataset",
    "camera_from_dict",
    "camera_to_dict",
    "load_depth",
    "load_image",
    "read_dataset_meta",
    "resize_crop",
]

IMAGE_EXTENSIONS: tuple[str, ...] = (".jpg", ".jpeg", ".png")
DEPTH_EXTENSIONS: tuple[str, ...] = (".npy", ".npz", ".png")
DepthKind = Literal["zdepth", "raydist"]


def require_pil() -> Any:
    try:
        from PIL import Image
    except ImportError as err:  # pragma: no cover - exercised only without the extra
        raise ImportError("reading images needs pillow; install it with pip install 'tokenadapt[recipe]'") from err
    return Image


def load_image(path: str | os.PathLike[str]) -> torch.Tensor:
    """Read an image file as an RGB tensor ``(3, H, W)``, float32 in ``[0, 1]``."""
    image = require_pil().open(path)
    image.load()
    array = np.asarray(image.convert("RGB"), dtype=np.float32) / 255.0  # (H, W, 3)
    return torch.from_numpy(array).permute(2, 0, 1).contiguous()


def _read_depth(path: Path, suffix: str, png_depth_scale: float) -> np.ndarray:
    if suffix == ".npy":
        return np.load(path, allow_pickle=False)
    if suffix == ".npz":
        with np.load(path, allow_pickle=False) as archive:
            names = list(archive.keys())
            if "depth" in names:
                return archive["depth"]
            if len(names) == 1:
                return archive[names[0]]
            raise UnreadableFileError(f"{path} holds arrays {names}; expected one named 'depth' or a single array")
    raw = np.asarray(require_pil().open(path))
    if raw.dtype not in (np.uint16, np.int32, np.uint8):
        raise UnreadableFileError(f"{path} is a {raw.dtype} PNG; expected 16-bit integer depth")
    return raw.astype(np.float32) / float(png_depth_scale)


def load_depth(path: str | os.PathLike[str], *, png_depth_scale: float = 1000.0) -> np.ndarray:
    """Read ground-truth depth ``(H, W)`` float32 in metres from ``.npy``, ``.npz`` or 16-bit ``.png``."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in DEPTH_EXTENSIONS:
        raise ValueError(f"{path}: depth files must end in {DEPTH_EXTENSIONS}")
    try:
        depth = _read_depth(path, suffix, png_depth_scale)
    except (FileNotFoundError, UnreadableFileError):
        raise
    except (OSError, EOFError, ValueError, zipfile.BadZipFile) as err:  # numpy's and PIL's errors for a bad file
        if "allow_pickle" in str(err):  # an object array: reading it would unpickle
            raise UnreadableFileError(
                f"depth file {str(path)!r} holds Python objects (a pickled object array), not numbers; it is not "
                "unpickled (loading never runs code). Save the depth as numbers: np.save(path, depth.astype('float32'))"
            ) from None
        raise unreadable(path, "depth file", err, "write it again with np.save / np.savez or as a 16-bit PNG") from err
    if not np.issubdtype(depth.dtype, np.number) or np.issubdtype(depth.dtype, np.complexfloating):
        raise UnreadableFileError(f"depth file {str(path)!r} holds {depth.dtype} values; expected real numbers "
                                  "(metres), e.g. float32")
    depth = np.asarray(depth, dtype=np.float32).squeeze()
    if depth.ndim != 2:
        raise ValueError(f"{path} holds depth of shape {depth.shape}; expected (H, W)")
    return depth


@dataclass(frozen=True)
class DatasetMeta:
    """What ``dataset.json`` declares about an evaluation folder (every field has a default)."""

    depth_kind: DepthKind = "zdepth"  # "raydist" for distance along each pixel's ray
    png_depth_scale: float = 1000.0  # 16-bit PNG value / scale = metres
    depth_cap: float | None = None  # evaluation cap in metres; None lets evaluate() pick
    min_depth: float = 1e-3  # smallest depth scored
    camera: dict[str, Any] | None = field(default=None, hash=False)  # see the module docstring

    def __post_init__(self) -> None:
        if self.depth_kind not in ("zdepth", "raydist"):
            raise ValueError(f"depth_kind={self.depth_kind!r} in dataset.json; expected 'zdepth' or 'raydist'")
        if not self.png_depth_scale > 0:
            raise ValueError(f"png_depth_scale={self.png_depth_scale!r}; expected a positive number")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DatasetMeta:
        unknown = sorted(set(data) - set(cls.__dataclass_fields__))
        if unknown:
            raise ValueError(
                f"dataset.json has unknown keys {unknown}; expected some of {sorted(cls.__dataclass_fields__)}"
            )
        return cls(**data)


def read_dataset_meta(path: str | os.PathLike[str]) -> DatasetMeta:
    """An evaluation folder's ``dataset.json``; every error names the file."""
    try:
        data = json.loads(Path(path).read_text())
    except UnicodeDecodeError as err:
        raise unreadable(path, "dataset.json", err, "it must be UTF-8 JSON text") from None
    except json.JSONDecodeError as err:
        raise UnreadableFileError(
            f"{str(path)!r} is not valid JSON ({err.msg} at line {err.lineno}, column {err.colno}); fix it or remove "
            "it (every key is optional; see tokenadapt.recipe.data)") from None
    if not isinstance(data, dict):
        raise ValueError(f"{str(path)!r} holds a JSON {type(data).__name__}; expected an object like "
                         '{"depth_kind": "zdepth"} (see tokenadapt.recipe.data)')
    try:
        return DatasetMeta.from_dict(data)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{str(path)!r}: {err}") from None


def list_files(root: Path, extensions: tuple[str, ...]) -> list[Path]:
    return sorted(p for p in root.rglob("*") if p.is_file() and p.suffix.lower() in extensions)


class DepthDataset(Dataset):
    """An evaluation folder (see the module docstring) as a dataset of dicts.

    Each item: ``{"image": (3, H, W) float32 in [0, 1], "depth": (H, W) float32 metres (0 = none),
    "mask": (H, W) bool, "stem": str}``. Images without a depth file are an error.

    Args:
        root: the dataset folder.
    """

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)
        images_dir = self.root / "images"
        if not images_dir.is_dir():
            raise FileNotFoundError(
                f"{str(self.root)!r} has no images/ folder; an evaluation dataset holds images/, depth/ and "
                "optionally masks/ and dataset.json (see tokenadapt.recipe.data)"
            )
        meta_file = self.root / "dataset.json"
        self.meta = read_dataset_meta(meta_file) if meta_file.is_file() else DatasetMeta()
        self.images = list_files(images_dir, IMAGE_EXTENSIONS)
        if not self.images:
            raise FileNotFoundError(f"no images ({', '.join(IMAGE_EXTENSIONS)}) under {images_dir}")
        self.stems = [p.relative_to(images_dir).with_suffix("").as_posix() for p in self.images]
        self.depths = [self._find(self.root / "depth", s, DEPTH_EXTENSIONS) for s in self.stems]
        missing = [s for s, d in zip(self.stems, self.depths) if d is None]
        if missing:
            raise FileNotFoundError(
                f"{len(missing)} image(s) in {images_dir} have no ground truth, e.g. {missing[:3]}; add "
                f"depth/<stem>{{{','.join(DEPTH_EXTENSIONS)}}} for each"
            )
        self.masks = [self._find(self.root / "masks", s, (".png",)) for s in self.stems]

    @staticmethod
    def _find(folder: Path, stem: str, extensions: tuple[str, ...]) -> Path | None:
        for ext in extensions:
            candidate = folder / f"{stem}{ext}"
            if candidate.is_file():
                return candidate
        return None

    def __len__(self) -> int:
        return len(self.images)

    def __getitem__(self, index: int) -> dict[str, Any]:
        try:
            image = load_image(self.images[index])
        except (OSError, ValueError, SyntaxError, EOFError) as err:  # PIL's errors for a file it cannot decode
            raise unreadable(self.images[index], "image", err, "fix or remove it (with its depth file)") from err
        depth = load_depth(self.depths[index], png_depth_scale=self.meta.png_depth_scale)
        if depth.shape != tuple(image.shape[1:]):
            raise ValueError(
                f"{self.depths[index]} is {depth.shape[0]}x{depth.shape[1]} but its image "
                f"{self.images[index].name} is {image.shape[1]}x{image.shape[2]}; ground truth must match the image"
            )
        depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
        mask = torch.ones(depth.shape, dtype=torch.bool)
        if self.masks[index] is not None:
            mask_array = np.asarray(require_pil().open(self.masks[index]))
            mask_array = mask_array[..., 0] if mask_array.ndim == 3 else mask_array
            if mask_array.shape != depth.shape:
                raise ValueError(f"{self.masks[index]} is {mask_array.shape}, expected the image's {depth.shape}")
            mask = torch.from_numpy(mask_array != 0)
        return {"image": image, "depth": torch.from_numpy(depth), "mask": mask, "stem": self.stems[index]}


def resize_crop(image: torch.Tensor, size: tuple[int, int], *, offset: tuple[float, float] = (0.5, 0.5)) -> torch.Tensor:
    """Resize ``(3, H, W)`` (or ``(B, 3, H, W)``) to cover ``size = (h, w)``, then crop to it.

    Args:
        image: the image(s) in ``[0, 1]``.
        size: the output ``(height, width)``.
        offset: where the crop sits in the resized image, ``(0.5, 0.5)`` = centre, ``(0, 0)`` = top-left.

    >>> resize_crop(torch.rand(3, 40, 80), (28, 28)).shape
    torch.Size([3, 28, 28])
    """
    batched = image.ndim == 4
    x = image if batched else image[None]
    height, width = x.shape[-2:]
    resized, top, left = cover_crop(height, width, size, offset=offset)
    if resized != (height, width):
        x = F.interpolate(x, size=resized, mode="bilinear", align_corners=False, antialias=True).clamp(0, 1)
    x = x[..., top : top + size[0], left : left + size[1]]
    return x if batched else x[0]


def cover_crop(height: int, width: int, size: tuple[int, int], *,
               offset: tuple[float, float] = (0.5, 0.5)) -> tuple[tuple[int, int], int, int]:
    """The geometry of `resize_crop`: the ``(h, w)`` that covers ``size``, and the crop's ``top, left`` in it.

    >>> cover_crop(40, 80, (28, 28))
    ((28, 56), 0, 14)
    """
    scale = max(size[0] / height, size[1] / width)
    resized = (max(size[0], math.ceil(height * scale - 1e-6)), max(size[1], math.ceil(width * scale - 1e-6)))
    return resized, round((resized[0] - size[0]) * offset[0]), round((resized[1] - size[1]) * offset[1])


def image_size(size: Any) -> tuple[int, int]:
    """``(height, width)`` from one int or a pair of positive ints; anything else is refused."""
    if isinstance(size, int):
        size = (size, size)
    if not (isinstance(size, (tuple, list)) and len(size) == 2 and all(isinstance(s, int) and s > 0 for s in size)):
        raise ValueError(f"size={size!r}; expected (height, width) as two positive ints, or one int")
    return int(size[0]), int(size[1])


class ImageFolder(Dataset):
    """Perspective training images: every ``.jpg`` / ``.jpeg`` / ``.png`` under ``root`` (recursive).

    Items are ``(3, h, w)`` float32 tensors in ``[0, 1]``. The dataset is picklable, so it works with
    ``DataLoader(num_workers>0)``.

    Args:
        root: the folder.
        size: output ``(height, width)`` (or one int for a square).
        crop: ``"center"``, or ``"random"`` (a random crop position per item, from torch's RNG).
        strict: raise on an unreadable image instead of skipping it.

    Attributes:
        skipped: ``(path, reason)`` of the images left out when the folder was scanned.
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        size: int | tuple[int, int],
        *,
        crop: Literal["center", "random"] = "center",
        strict: bool = False,
    ) -> None:
        self.root = Path(root)
        self.size = image_size(size)
        if crop not in ("center", "random"):
            raise ValueError(f"crop={crop!r}; expected 'center' or 'random'")
        self.crop = crop
        self.strict = strict
        if not self.root.is_dir():
            raise FileNotFoundError(f"image folder {str(self.root)!r} does not exist or is not a folder")
        found = list_files(self.root, IMAGE_EXTENSIONS)
        self.files: list[Path] = []
        self.skipped: list[tuple[Path, str]] = []
        image_module = require_pil()
        for path in found:
            try:
                with image_module.open(path) as image:  # header only: cheap
                    image.verify()
            except Exception as err:  # PIL raises many types for broken files
                if strict:
                    raise ValueError(f"cannot read image {path}: {err}; fix or remove it, or pass strict=False") from err
                self.skipped.append((path, f"{type(err).__name__}: {err}"))
            else:
                self.files.append(path)
        if self.skipped:
            warnings.warn(f"skipped {len(self.skipped)} unreadable image(s) under {self.root}, e.g. "
                          f"{self.skipped[0][0]}", stacklevel=2)
        if not self.files:
            raise FileNotFoundError(
                f"no readable images with extensions {', '.join(IMAGE_EXTENSIONS)} under {str(self.root)!r} "
                f"(searched recursively; {len(self.skipped)} unreadable)"
            )

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, index: int) -> torch.Tensor:
        # A file that passed the header check can still fail to decode (truncated data).
        for attempt in range(len(self.files)):
            path = self.files[(index + attempt) % len(self.files)]
            try:
                image = load_image(path)
            except Exception as err:
                if self.strict:
                    raise ValueError(f"cannot decode image {path}: {err}") from err
                warnings.warn(f"skipping undecodable image {path}: {err}", stacklevel=2)
                continue
            offset = (0.5, 0.5) if self.crop == "center" else tuple(torch.rand(2).tolist())
            return resize_crop(image, self.size, offset=offset)  # type: ignore[arg-type]
        raise ValueError(f"no image under {self.root} could be decoded")


class _ImagesOf(Dataset):
    """A user's dataset viewed as images: takes ``item["image"]``, ``item[0]`` or the item itself."""

    def __init__(self, dataset: Dataset, size: tuple[int, int] | None) -> None:
        self.dataset = dataset
        self.size = size

    def __len__(self) -> int:
        return len(self.dataset)  # type: ignore[arg-type]

    def __getitem__(self, index: int) -> torch.Tensor:
        item = self.dataset[index]
        if isinstance(item, dict):
            item = item["image"]
        elif isinstance(item, (tuple, list)):
            item = item[0]
        if not isinstance(item, torch.Tensor) or item.ndim != 3 or item.shape[0] != 3:
            got = tuple(item.shape) if isinstance(item, torch.Tensor) else type(item).__name__
            raise ValueError(f"item {index} of {type(self.dataset).__name__} is {got}; expected a (3, H, W) tensor")
        image = item.float()
        return resize_crop(image, self.size) if self.size is not None and tuple(image.shape[1:]) != self.size else image


def as_image_dataset(
    source: str | os.PathLike[str] | Dataset,
    size: int | tuple[int, int] | None = None,
    **folder_kwargs: Any,
) -> Dataset:
    """A dataset of ``(3, h, w)`` images from a folder path or any torch ``Dataset``.

    Args:
        source: an image folder (see :class:`ImageFolder`) or a dataset whose items are images,
            ``(image, ...)`` tuples or dicts with an ``"image"`` key.
        size: the output ``(height, width)``; needed for a folder, optional for a dataset.
        **folder_kwargs: passed to :class:`ImageFolder` (``crop``, ``strict``).
    """
    if isinstance(source, Dataset):
        return _ImagesOf(source, image_size(size) if size is not None else None)
    if isinstance(source, (str, os.PathLike)):
        if size is None:
            raise ValueError("size=(height, width) is needed to read an image folder")
        return ImageFolder(source, size, **folder_kwargs)
    raise TypeError(f"expected an image folder path or a torch Dataset, got {type(source).__name__}")


_CAMERA_MODELS = {"brown_conrady": "BrownConrady", "kannala_brandt": "KannalaBrandt", "pinhole": "Pinhole",
                  "unified": "UnifiedCamera"}


def camera_to_dict(camera: Any) -> dict[str, Any]:
    """dataset.json's ``"camera"`` entry for an unbatched ``tokenadapt.fisheye`` camera (inverse of
    :func:`camera_from_dict`)."""
    models = {cls: model for model, cls in _CAMERA_MODELS.items()}
    model = models.get(type(camera).__name__)
    if model is None or camera.batch_shape:
        raise ValueError(f"{camera!r}: expected one camera of the models {sorted(_CAMERA_MODELS)}")
    return {"model": model, "width": camera.width, "height": camera.height,
            **{n: float(t) for n, t in camera.params().items()}}


def camera_from_dict(spec: dict[str, Any], *, height: int | None = None, width: int | None = None) -> Any:
    """Build a ``tokenadapt.fisheye`` camera from dataset.json's ``"camera"`` entry.

    Args:
        spec: ``{"model": "kannala_brandt" | "pinhole" | "unified", "width", "height", ...}`` with
            the camera class's parameters (e.g. ``fx, fy, cx, cy, k1..k4``).
        height: the images' height, checked against the camera's.
        width: the images' width, checked against the camera's.
    """
    import tokenadapt.fisheye as fisheye

    params = dict(spec)
    model = params.pop("model", None)
    if model not in _CAMERA_MODELS:
        raise ValueError(f"camera model {model!r} in dataset.json; expected one of {sorted(_CAMERA_MODELS)}")
    if (height, width) != (None, None) and (params.get("height"), params.get("width")) != (height, width):
        raise ValueError(
            f"dataset.json's camera is {params.get('height')}x{params.get('width')} (height x width) but the "
            f"images are {height}x{width}; give the camera of the images as stored"
        )
    try:
        return getattr(fisheye, _CAMERA_MODELS[model])(**params)
    except TypeError as err:
        raise ValueError(f"dataset.json camera {spec}: {err}") from err
