"""The recipe's one error for a file that exists but cannot be read as what it should be.

A truncated checkpoint, a ``config.json`` that is not JSON, a pickle that names code to run:
each surfaces deep inside torch, safetensors or transformers with a message that names neither
the file nor the fix. `unreadable` wraps such an error, raised by one narrow load call, into an
`UnreadableFileError` that does (the CLI exits with code 3 for it, see `tokenadapt.cli`).
"""

from __future__ import annotations

import os
import pickle
import re

__all__ = ["UnreadableFileError", "read_reason", "unreadable"]


class UnreadableFileError(ValueError):
    """A file or folder exists but does not read as what it should be (truncated, corrupt, wrong
    format, or a pickle refused because loading it would run code)."""


def read_reason(err: BaseException) -> str:
    """One line saying why a load failed, without advice to switch safety checks off.

    >>> read_reason(EOFError())
    'the file ends early (empty or truncated)'
    """
    text = " ".join(str(err).split())
    if isinstance(err, pickle.UnpicklingError):
        # torch's message suggests weights_only=False: that would run the file's code, so it is not passed on.
        called = re.search(r"GLOBAL (\S+)", text)  # torch names the callable the pickle asks for
        if called:
            return f"it is a pickle that asks to call {called.group(1)}; refused, loading never executes code"
        return "it is not a tensor-only PyTorch file (corrupt, truncated, or a pickle of other objects); refused"
    if isinstance(err, EOFError):
        return "the file ends early (empty or truncated)"
    if "PytorchStreamReader" in text or "zip archive" in text:
        return "not a complete PyTorch zip file (truncated or corrupt)"
    if isinstance(err, OSError) and not err.strerror:  # a library's own message (transformers: "not a valid JSON file")
        return text
    if isinstance(err, PermissionError):
        return "permission denied"
    if isinstance(err, OSError) and err.strerror:  # an errno from a read that ran past the data
        return f"{err.strerror} (truncated or corrupt?)"
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


def unreadable(path: str | os.PathLike[str], what: str, err: BaseException, fix: str) -> UnreadableFileError:
    """An `UnreadableFileError` naming ``what`` at ``path``, why it failed and ``fix``; raise it ``from err``.

    >>> str(unreadable("run/checkpoint.pt", "checkpoint", EOFError(), "delete it to start over"))
    "checkpoint 'run/checkpoint.pt' cannot be read: the file ends early (empty or truncated); delete it to start over"
    """
    return UnreadableFileError(f"{what} {str(path)!r} cannot be read: {read_reason(err)}; {fix}")
