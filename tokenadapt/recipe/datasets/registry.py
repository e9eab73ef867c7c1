"""The registry of dataset readers: ``register_dataset``, ``load_dataset`` and the options a CLI shows."""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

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
_PURPOSE: dict[str, str] = {}
PURPOSES = ("eval", "train")


def register_dataset(name: str, loader: Callable[..., Dataset], options: tuple[DatasetOption, ...],
                     purpose: str = "eval") -> None:
    """Register ``loader(root, **options)`` under ``name``; a name registered twice is an error.

    Args:
        purpose: ``"eval"`` (items with ground truth, for `evaluate`) or ``"train"`` (perspective
            images for `train_tokens`); the CLI offers each reader where it fits.
    """
    if name in _REGISTRY:
        raise ValueError(f"dataset {name!r} is already registered (by {_REGISTRY[name][0].__qualname__}); "
                         "pick another name")
    if purpose not in PURPOSES:
        raise ValueError(f"purpose={purpose!r}; use one of {list(PURPOSES)}")
    _REGISTRY[name] = (loader, tuple(options))
    _PURPOSE[name] = purpose


def dataset_names(purpose: str | None = None) -> list[str]:
    """The registered names (of one purpose, if given), sorted."""
    return sorted(n for n in _REGISTRY if purpose is None or _PURPOSE[n] == purpose)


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

