"""Process-level settings that make CPU training and warping faster; nothing here runs at import.

``keep_freed_memory`` is the one that matters. PyTorch's CPU allocator caches nothing: a tensor
comes from ``malloc`` and goes back with ``free``. glibc serves blocks over its mmap threshold
(at most 32 MiB) with a fresh ``mmap`` and returns them with ``munmap``, so every such tensor
(a batch of 16 RGB images at 518 x 518 is 52 MB; many activations of a 518 x 518 training step
are larger) costs the kernel a page fault and a zeroed page per 4 KiB on first touch. Told to keep
freed memory in its heap, malloc hands the same pages back the next step. This is what PyTorch's
CPU performance guides get by preloading jemalloc or tcmalloc; ``mallopt`` gets it without a
preload. ``benchmarks/malloc.py`` measures what it buys (results in ``benchmarks/RESULTS.md``).

The cost: the process keeps its peak heap size until it exits, instead of returning memory between
steps. For a training or evaluation process, which reaches that peak every step anyway, that is
nothing; for a long-lived process whose peaks are rare, leave it off.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

__all__ = ["keep_freed_memory"]

_M_TRIM_THRESHOLD = -1  # glibc's malloc.h
_M_MMAP_MAX = -4
_applied = False


def keep_freed_memory() -> bool:
    """Make glibc's malloc keep freed memory for reuse: no ``mmap`` per large block, no trimming.

    Affects the whole process (and processes forked from it, e.g. DataLoader workers) from this
    call on; blocks allocated before keep their old fate. Idempotent.

    Returns:
        True if the setting is in force; False where malloc is not glibc's (macOS, Windows, musl),
        in which case nothing was changed.

    >>> keep_freed_memory() in (True, False)
    True
    """
    global _applied
    if _applied:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        _ = libc.gnu_get_libc_version  # only glibc has it (AttributeError elsewhere); musl's mallopt is a no-op
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    # mallopt returns 1 on success. Trim threshold at INT_MAX: the heap top is returned only past 2 GiB free.
    _applied = bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, 2**31 - 1))
    return _applied
