"""Atomic file writes: write to a temporary file beside the target, then ``os.replace`` it."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import IO, Any, Callable

import numpy as np

__all__ = ["atomic_write", "save_json", "save_npy", "save_png"]


def atomic_write(path: str | os.PathLike[str], write: Callable[[IO[bytes]], None]) -> Path:
    """Call ``write(file)`` on a temporary file in ``path``'s folder, then move it onto ``path``.

    A crash mid-write leaves any previous file intact and no partial file behind.

    >>> import tempfile, pathlib
    >>> target = pathlib.Path(tempfile.mkdtemp()) / "a.txt"
    >>> atomic_write(target, lambda f: f.write(b"ok")).read_bytes()
    b'ok'
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as file:
            write(file)
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return target


def save_json(path: str | os.PathLike[str], data: Any) -> Path:
    """Write ``data`` as indented JSON (NaN written as ``null``)."""
    text = json.dumps(_no_nan(data), indent=2, sort_keys=False) + "\n"
    return atomic_write(path, lambda f: f.write(text.encode()))


def save_npy(path: str | os.PathLike[str], array: np.ndarray) -> Path:
    """Write one array as ``.npy``."""
    return atomic_write(path, lambda f: np.save(f, array))


def save_png(path: str | os.PathLike[str], array: np.ndarray) -> Path:
    """Write a ``(H, W)`` or ``(H, W, 3)`` ``uint8`` / ``(H, W)`` ``uint16`` array as PNG."""
    from PIL import Image

    image = Image.fromarray(array)
    return atomic_write(path, lambda f: image.save(f, format="PNG"))


def _no_nan(value: Any) -> Any:
    if isinstance(value, float) and value != value:
        return None
    if isinstance(value, dict):
        return {k: _no_nan(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_no_nan(v) for v in value]
    return value
