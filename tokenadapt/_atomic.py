"""Atomic file writes: a temporary file beside the target, flushed, then ``os.replace``-d onto it.

A crash or an error mid-write leaves any previous file intact and no partial file behind. The
new file gets the mode an ordinary ``open()`` would give it (``0o666`` less the umask), or the
mode of the file it replaces: the temporary file's private ``0o600`` never leaks.

A process killed mid-write (``kill -9``, power loss) cannot clean up: its temporary file
``.<name>.<host>.<pid>.<random>.tmp`` stays (``<host>``: the host name, characters other than letters,
digits and ``-`` written as ``-``, at most 32). The next write to the same target removes such
siblings whose writer is gone (same host, no live process with that pid), and any sibling older
than a day (from another host, or an older version's ``.<name>.<random>.tmp``). A live writer's
file, even another process's, is never touched.
"""

from __future__ import annotations

import os
import re
import socket
import stat
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO

__all__ = ["atomic_write", "sweep_stale"]

_HOST = re.sub(r"[^A-Za-z0-9-]", "-", socket.gethostname())[:32] or "host"
_STALE_AFTER_S = 86400.0  # a temp file this old is left over, whoever wrote it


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
    sweep_stale(target)
    try:
        fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.{_HOST}.{os.getpid()}.", suffix=".tmp")
    except OSError as err:  # name the file the caller asked for, not our temporary one
        raise type(err)(err.errno, f"{err.strerror} (the folder {str(target.parent)!r} must be writable: the "
                        "file is written there first, then renamed)", str(target)) from None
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


def sweep_stale(path: str | os.PathLike[str]) -> list[Path]:
    """Remove the temporary files that killed writers of ``path`` left beside it; returns them.

    >>> import tempfile, pathlib
    >>> target = pathlib.Path(tempfile.mkdtemp()) / "a.txt"
    >>> left = target.parent / f".a.txt.{_HOST}.999999999.x1y2.tmp"  # a pid no live process has
    >>> _ = left.write_bytes(b"partial")
    >>> [p.name for p in sweep_stale(target)] == [left.name], left.exists()
    (True, False)
    """
    target = Path(path)
    prefix = f".{target.name}."
    removed: list[Path] = []
    try:
        siblings = [p for p in target.parent.iterdir() if p.name.startswith(prefix) and p.name.endswith(".tmp")]
    except OSError:  # no folder (yet), or unreadable: nothing to sweep
        return removed
    for sibling in siblings:
        if _is_stale(sibling.name[len(prefix) : -len(".tmp")], sibling):
            try:
                sibling.unlink()
                removed.append(sibling)
            except OSError:  # gone already (another sweeper), or not ours to remove
                pass
    return removed


def _is_stale(middle: str, sibling: Path) -> bool:
    parts = middle.split(".")
    if len(parts) == 3 and parts[0] == _HOST and parts[1].isdigit():
        return not _alive(int(parts[1]))
    try:
        return time.time() - sibling.lstat().st_mtime > _STALE_AFTER_S
    except OSError:
        return False


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):  # another user's live process / not a pid: leave it
        return True
    return True
