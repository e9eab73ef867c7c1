"""Stage 1 of `device_check.py`: the library's CUDA code paths, each checked on a tiny random model.

Every check takes the device, so the tests run the same code on the CPU (fp16 autocast aside, which
the trainer allows on CUDA only). Each returns one row with ``ok`` and what it measured.
"""

from __future__ import annotations

import contextlib
import tempfile
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import devices
import overhead
import torch
import train_cost
from train_cost import images, make_run, step

import tokenadapt as ta

TINY = dict(family="da", hidden=32, depth=2, heads=2, out=[1, 2], neck=[16, 32], fusion=16)
TINY_SIZE = (28, 28)
Row = dict[str, Any]


def tiny_adapter(device: str = "cpu"):
    """The tiny random Depth Anything, its last convolution scaled so the depth is O(1).

    HF's 0.02-normal init leaves a tiny random model's depth at ~1e-7, which fp16 flushes to zero,
    and its gradients with it; the head ends in ReLU(conv), so scaling that conv scales the output.
    """
    adapter = overhead.build(TINY, image_size=TINY_SIZE[0])
    last = [m for m in adapter.model.modules() if isinstance(m, torch.nn.Conv2d)][-1]
    with torch.no_grad():
        scale = 1.0 / adapter(images(2, TINY_SIZE)).abs().mean().clamp_min(1e-30)
        last.weight.mul_(scale)
        if last.bias is not None:
            last.bias.mul_(scale)
    adapter.model.to(device)
    return adapter


@contextlib.contextmanager
def no_tf32() -> Iterator[None]:
    """fp32 comparisons in full fp32: TF32 convolutions would differ by ~1e-3 between two algorithms."""
    old = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    try:
        yield
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = old


def check_autocast(device: str, amp: str) -> Row:
    """Two trainer steps under autocast: its linears run in `amp`, the loss is finite, the fp32 tokens move."""
    want = {"bf16": torch.bfloat16, "fp16": torch.float16}[amp]
    x = images(2, TINY_SIZE).to(device)
    losses, dtypes = {}, set()
    for mode in ("none", amp):
        run = make_run("tokens", TINY_SIZE, 2, amp=mode, adapter=tiny_adapter(device))
        linear = next(m for m in run.model.modules() if isinstance(m, torch.nn.Linear))
        hook = linear.register_forward_hook(lambda m, i, o, mode=mode: dtypes.add(o.dtype) if mode == amp else None)
        before = run.params[0].detach().clone()
        losses[mode] = [step(run, x), step(run, x)]
        hook.remove()
        moved = not torch.equal(before, run.params[0].detach())
    finite = all(torch.isfinite(torch.tensor(losses[amp])).tolist())
    ok = finite and moved and dtypes == {want} and run.params[0].dtype == torch.float32
    return {"ok": ok, "loss": losses[amp][0], "fp32 loss": losses["none"][0],
            "rel. diff": abs(losses[amp][0] - losses["none"][0]) / abs(losses["none"][0]),
            "linear output dtypes": sorted(str(d) for d in dtypes), "tokens moved": moved}


def check_lean_convs(device: str, amp: str = "none") -> Row:
    """Lean frozen convolutions against autograd's: same token gradients, fewer bytes saved for backward."""
    x = images(2, TINY_SIZE).to(device)
    grads, saved, patched = {}, {}, 0
    with no_tf32():
        for variant in ("tokens-full-save", "tokens"):
            run = make_run(variant, TINY_SIZE, 2, amp=amp, adapter=tiny_adapter(device))
            saved[variant] = train_cost.saved_bytes(run, x)["total"]
            run.optimizer.zero_grad(set_to_none=True)
            run.loss(x).backward()
            grads[variant] = run.params[0].grad.detach().float()
            patched = max(patched, len(run.lean))
    scale = grads["tokens-full-save"].abs().max().item()
    err = (grads["tokens"] - grads["tokens-full-save"]).abs().max().item() / scale
    # bf16 activations: two kernels round differently (~2% of the largest gradient on the dev box's CPU); a
    # wrong stride or padding is off by O(1).
    tol = 1e-3 if amp == "none" else 0.1
    return {"ok": patched > 0 and err <= tol and saved["tokens"] < saved["tokens-full-save"], "amp": amp,
            "lean convs": patched, "max grad diff / max grad": err, "tolerance": tol,
            "saved KiB lean / autograd": f"{saved['tokens'] / 1024:.0f} / {saved['tokens-full-save'] / 1024:.0f}"}


def check_teacher_cache(device: str) -> Row:
    """The trainer's teacher cache on device tensors: misses then hits, predictions back on the device."""
    run = make_run("tokens-cached", TINY_SIZE, 2, adapter=tiny_adapter(device))
    x = images(2, TINY_SIZE).to(device)
    step(run, x)
    step(run, x)
    cache, calls = run.teacher_cache, []

    def teacher(batch: torch.Tensor) -> torch.Tensor:  # (B, 3, H, W) -> (B, H, W)
        calls.append(len(batch))
        return batch.mean(1)

    fresh = images(2, TINY_SIZE, seed=1).to(device)
    a, b = cache.predict(fresh, teacher), cache.predict(fresh, teacher)
    on_cpu = all(t.device.type == "cpu" for t in cache._store.values())
    ok = (run.teacher_cache.hits, cache.misses) == (4, 4) and calls == [2] and torch.equal(a, b) \
        and a.device == fresh.device and on_cpu
    return {"ok": ok, "hits / misses": f"{cache.hits} / {cache.misses}", "teacher calls": len(calls),
            "prediction device": str(a.device), "stored on cpu": on_cpu}


def check_keep_freed_memory(device: str) -> Row:
    """`keep_freed_memory` tunes glibc's malloc (host memory) only: the CUDA allocator's counts stay as they were."""
    counts = devices.cuda_memory() if device != "cpu" else None
    first, second = ta.keep_freed_memory(), ta.keep_freed_memory()
    same = counts == (devices.cuda_memory() if device != "cpu" else None)
    return {"ok": isinstance(first, bool) and first == second and same, "applied (glibc malloc)": first,
            "CUDA allocated / reserved unchanged": same}


def check_token_file(device: str) -> Row:
    """A token file saved from a model on `device` loads into the same model on the CPU: same tokens, same output."""
    src, dst = tiny_adapter(device), tiny_adapter("cpu")
    tokens = ta.add_calibration_tokens(src.model, m=4, blocks=src.blocks, generator=torch.Generator().manual_seed(0))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "tokens.safetensors"
        tokens.save(path)
        loaded = ta.load_calibration_tokens(dst.model, path, blocks=dst.blocks)
    x = images(1, TINY_SIZE)
    with torch.no_grad(), no_tf32():
        ref = dst(x)
        err = ((src(x.to(device)).cpu() - ref).abs().max() / ref.abs().max()).item()
    same = loaded["default"].device.type == "cpu" and torch.equal(loaded["default"].detach(), tokens["default"].detach().cpu())
    # Two devices' kernels (attention, convolutions) sum in different orders: ~1e-6 apart in fp32.
    return {"ok": same and err < 1e-4, "tokens equal": same, "max output diff / max output": err}


def cuda_path_items(device: str) -> list[tuple[str, Callable[[], Iterable[Row]]]]:
    amps = ["bf16", "fp16"] if device != "cpu" else ["bf16"]  # fp16 autocast is CUDA-only in the trainer
    items = [(f"trainer autocast {a}", lambda a=a: [check_autocast(device, a)]) for a in amps]
    items += [(f"lean frozen convs, amp {a}", lambda a=a: [check_lean_convs(device, a)]) for a in ("none", "bf16")]
    items += [("teacher cache", lambda: [check_teacher_cache(device)]),
              ("keep_freed_memory", lambda: [check_keep_freed_memory(device)]),
              ("token file device -> cpu", lambda: [check_token_file(device)])]
    return items
