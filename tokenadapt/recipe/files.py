"""The recipe's output files (text, JSON, ``.npy``, PNG), each written atomically with the core's
`tokenadapt._atomic.atomic_write`, creating the target's folder first."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from tokenadapt._atomic import atomic_write

__all__ = ["atomic_write", "save_json", "save_npy", "save_png", "save_text"]


def save_text(path: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` as UTF-8."""
    return atomic_write(path, lambda f: f.write(text.encode()), mkdir=True)


def save_json(path: str | os.PathLike[str], data: Any) -> Path:
    """Write ``data`` as indented JSON (NaN written as ``null``)."""
    return save_text(path, json.dumps(_no_nan(data), indent=2, sort_keys=False) + "\n")


def save_npy(path: str | os.PathLike[str], array: np.ndarray) -> Path:
    """Write one array as ``.npy``."""
    return atomic_write(path, lambda f: np.save(f, array), mkdir=True)


def save_png(path: str | os.PathLike[str], array: np.ndarray) -> Path:
    """Write a ``(H, W)`` or ``(H, W, 3)`` ``uint8`` / ``(H, W)`` ``uint16`` array as PNG."""
    from PIL import Image

    image = Image.fromarray(array)
    return atomic_write(path, lambda f: image.save(f, format="PNG"), mkdir=True)


def _no_nan(value: Any) -> Any:
    if isinstance(value, float) and value != value:
        return None
    if isinstance(value, dict):
        return {k: _no_nan(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_no_nan(v) for v in value]
    return value
