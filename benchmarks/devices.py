"""What the cost benchmarks share about devices: the few calls that need a GPU, the --device and
size arguments, and the Markdown table they print.

`overhead.py`, `train_cost.py` and `device_check.py` time and measure a GPU through `cuda_time_ms`
and `cuda_peak_bytes` only, so the tests run everything else on the CPU with these two replaced.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import Any

import torch


def size_arg(text: str) -> tuple[int, int]:
    """argparse type for HxW sizes: "518x518" -> (518, 518)."""
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size {text!r}: expected HxW with two positive integers, e.g. 518x518") from None
    if h < 1 or w < 1:
        raise argparse.ArgumentTypeError(f"size {text!r}: height and width must be >= 1, e.g. 518x518")
    return h, w


def default_device() -> str:
    return "cuda" if torch.cuda.is_available() else "cpu"


def check_device(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Refuse --device cuda without a visible GPU (argparse exits with code 2 and the message)."""
    if args.device == "cuda" and not torch.cuda.is_available():
        p.error(f"--device cuda: no CUDA device visible (torch {torch.__version__}, built for CUDA "
                f"{torch.version.cuda}); run on a GPU machine or pass --device cpu")


def cuda_time_ms(fn: Callable[[], Any]) -> float:
    """GPU milliseconds of `fn()`: CUDA events recorded on the current stream before and after it."""
    start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
    start.record()
    fn()
    end.record()
    end.synchronize()  # elapsed_time needs both events completed
    return start.elapsed_time(end)


def cuda_peak_bytes(fn: Callable[[], Any]) -> tuple[int, int]:
    """(bytes allocated before `fn()`, peak bytes allocated while it ran): the caching allocator's counts."""
    torch.cuda.synchronize()
    torch.cuda.reset_peak_memory_stats()
    before = torch.cuda.memory_allocated()
    fn()
    torch.cuda.synchronize()
    return before, torch.cuda.max_memory_allocated()


def cuda_memory() -> tuple[int, int]:
    """(bytes of tensors alive, bytes the caching allocator reserves) on the current CUDA device now."""
    return torch.cuda.memory_allocated(), torch.cuda.memory_reserved()


def compiled_graphs() -> int:
    """Graphs Dynamo has compiled in this process so far. A call that compiles k graphs has k - 1
    graph breaks, as `torch._dynamo.explain` counts them (graph_count - 1)."""
    from torch._dynamo.utils import counters

    return counters["stats"]["unique_graphs"]


def markdown_table(rows: list[dict[str, Any]]) -> str:
    """A Markdown table of dict rows: columns in first-seen order, floats to 4 significant digits."""
    if not rows:
        return ""
    cols = list(dict.fromkeys(k for row in rows for k in row))

    def cell(v: Any) -> str:
        return f"{v:.4g}" if isinstance(v, float) else "" if v is None else str(v).replace("|", "\\|")

    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(cell(row.get(c)) for c in cols) + " |" for row in rows]
    return "\n".join(lines)


def gpu_name() -> str:
    props = torch.cuda.get_device_properties(torch.cuda.current_device())
    return f"{props.name}, {props.total_memory / 2**30:.0f} GiB, torch {torch.__version__}, CUDA {torch.version.cuda}"
