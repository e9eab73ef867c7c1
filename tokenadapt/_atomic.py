"""Atomic file writes: a temporary file beside the target, flushed, then ``os.replace``-d onto it.

A crash or an error mid-write leaves any previous file intact and no partial file behind. The
new file gets the mode an ordinary ``open()`` would give it (``0o666`` less the umask), or the
mode of the file it replaces: the temporary file's private ``0o600`` never leaks.
"""

from __future__ import annotations

import os
import stat
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO

__all__ = ["atomic_write"]


def atomic_write(path: str | os.PathLike[str], write: Callable[[IO[bytes]], object], *, mkdir: bool = False) -> Path:
    """Call ``write(file)`` on a temporary file in ``path``'s folder, then move it onto ``path``.

    Args:
        path: the target file.
        write: writes the content to the open binary file it is given.
        mkdir: create the target's folder first (else it must exist).

    >>> import tempfile, pathlib
    >>> target = pathlib.Path(tempfile.mkdtemp()) / "new" / "a.txt"
    >>> atomic_write(target, lambda f: f.write(b"ok"), mkdir=True).read_bytes()
    b'ok'
    """
    target = Path(path)
    if mkdir:
        target.parent.mkdir(parents=True, exist_ok=True)
    mode = _final_mode(target)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as file:
            write(file)
            file.flush()
            os.fchmod(file.fileno(), mode)
            os.fsync(file.fileno())
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return target


def _final_mode(target: Path) -> int:
    """The replaced file's permission bits, or what ``open(target, "w")`` would create."""
    try:
        return stat.S_IMODE(target.stat().st_mode)
    except FileNotFoundError:
        umask = os.umask(0)
        os.umask(umask)
        return 0o666 & ~umask
