"""Readers for datasets as their owners ship them, registered by name: ``load_dataset("kitti360", root, ...)``.

=============  ===================================================================  =========================
name           what                                                                  items
=============  ===================================================================  =========================
``scannetpp``  ScanNet++ DSLR fisheye images, COLMAP camera, rendered depth (mm)     evaluation (as DepthDataset)
``kitti360``   KITTI-360 fisheye ``image_02``/``image_03``, MEI camera, Velodyne GT  evaluation (as DepthDataset)
``perspective`` a folder of perspective images with a COLMAP / JSON camera or a FOV  training images
=============  ===================================================================  =========================

Evaluation readers yield the items of :class:`~tokenadapt.recipe.data.DepthDataset` (``image``,
``depth`` in metres with 0 = none, ``mask``, ``stem``) and carry ``meta``
(:class:`~tokenadapt.recipe.data.DatasetMeta`, with the camera) and ``camera``, so
:func:`tokenadapt.recipe.evaluate` scores them as it scores an evaluation folder.
:func:`dataset_options` lists each reader's options (name, type, default, help) for a command line.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any, Callable

from torch.utils.data import Dataset

__all__ = ["DatasetOption", "dataset_names", "dataset_options", "load_dataset", "register_dataset"]


@dataclass(frozen=True)
class DatasetOption:
    """One keyword option of a reader, described for a command line (``--<name with dashes>``)."""

    name: str
    type: type
    default: Any
    help: str
    choices: tuple[str, ...] | None = None
    required: bool = False


_REGISTRY: dict[str, tuple[Callable[..., Dataset], tuple[DatasetOption, ...]]] = {}


def register_dataset(name: str, loader: Callable[..., Dataset], options: tuple[DatasetOption, ...]) -> None:
    """Register ``loader(root, **options)`` under ``name``; a name registered twice is an error."""
    if name in _REGISTRY:
        raise ValueError(f"dataset {name!r} is already registered (by {_REGISTRY[name][0].__qualname__}); "
                         "pick another name")
    _REGISTRY[name] = (loader, tuple(options))


def dataset_names() -> list[str]:
    """The registered names, sorted."""
    return sorted(_REGISTRY)


def dataset_options(name: str) -> tuple[DatasetOption, ...]:
    """The options ``load_dataset(name, root, ...)`` takes."""
    return _entry(name)[1]


def load_dataset(name: str, root: str | os.PathLike[str], **options: Any) -> Dataset:
    """The dataset ``name`` read from ``root`` (its owner's layout); ``options`` as :func:`dataset_options` lists.

    Unknown options are an error that lists the known ones; options left out take their defaults.
    """
    loader, known = _entry(name)
    names = {o.name for o in known}
    unknown = sorted(set(options) - names)
    if unknown:
        raise ValueError(f"dataset {name!r} has no option(s) {unknown}; its options are {sorted(names)}")
    missing = [o.name for o in known if o.required and options.get(o.name) is None]
    if missing:
        raise ValueError(f"dataset {name!r} needs option(s) {missing}; e.g. load_dataset({name!r}, root, "
                         f"{missing[0]}=...)")
    return loader(root, **options)


def _entry(name: str) -> tuple[Callable[..., Dataset], tuple[DatasetOption, ...]]:
    if name not in _REGISTRY:
        raise ValueError(f"dataset {name!r} is unknown; registered datasets: {dataset_names()}")
    return _REGISTRY[name]


# The readers register themselves on import (light modules: numpy and torch only at import time).
from tokenadapt.recipe.datasets import kitti360, perspective, scannetpp  # noqa: E402,F401
