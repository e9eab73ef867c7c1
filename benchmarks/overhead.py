"""Inference cost of calibration tokens on real depth-model architectures (random weights).

For each model and resolution, with m tokens on every block, one process times the forward pass
with tokens on, tokens off (`tokens.disabled()`), and tokens removed (`tokens.remove()`, which is
the untouched model), interleaved round by round in a rotating order, and reports the median of
the paired per-round ratios beside the FLOP ratio the longer sequence implies. FLOPs are counted,
not estimated: `torch.utils.flop_counter.FlopCounterMode` over one real forward of the whole model
(every matmul, convolution and attention call of backbone, neck and head). It also checks that
every variant runs the fused scaled-dot-product attention kernel and that tokens-off dispatches the
exact aten op sequence of the untouched model, and measures parameter bytes and the peak of
tensor memory allocated during the forward (torch.profiler memory events: exact allocator bytes,
unaffected by what else the process holds).

    python benchmarks/overhead.py                 # DA-V2-S and -B at 518x518 (~5 min on 2 CPU cores)
    python benchmarks/overhead.py --all           # every model x (518x518, 462x616, 700x700); hours on CPU
    python benchmarks/overhead.py --models da2-l --sizes 518x518 --rounds 4
"""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
import statistics
import time
from typing import Any

import torch
from torch.utils.flop_counter import FlopCounterMode, sdpa_backward_flop, sdpa_flop

import tokenadapt as ta
from tokenadapt.models import adapter_for

aten = torch.ops.aten
SDPA_CPU = aten._scaled_dot_product_flash_attention_for_cpu
# FlopCounterMode knows the CUDA attention kernels only; the CPU flash kernel has the same FLOPs.
FLOP_MAPPING = {SDPA_CPU: sdpa_flop.__wrapped__,
                aten._scaled_dot_product_flash_attention_for_cpu_backward: sdpa_backward_flop.__wrapped__}
FUSED_SDPA = {"_scaled_dot_product_flash_attention_for_cpu", "_scaled_dot_product_flash_attention",
              "_scaled_dot_product_efficient_attention", "_scaled_dot_product_cudnn_attention"}

# Public Hugging Face configs of the checkpoints (Depth-Anything-V2-{Small,Base,Large}-hf, Intel/dpt-large).
MODELS: dict[str, dict[str, Any]] = {
    "da2-s": dict(family="da", hidden=384, depth=12, heads=6, out=[3, 6, 9, 12], neck=[48, 96, 192, 384], fusion=64),
    "da2-b": dict(family="da", hidden=768, depth=12, heads=12, out=[3, 6, 9, 12], neck=[96, 192, 384, 768], fusion=128),
    "da2-l": dict(family="da", hidden=1024, depth=24, heads=16, out=[5, 12, 18, 24], neck=[256, 512, 1024, 1024],
                  fusion=256),
    "dpt-l": dict(family="dpt", hidden=1024, depth=24, heads=16, out=[5, 11, 17, 23], neck=[256, 512, 1024, 1024],
                  fusion=256),
}
PAPER_SIZES = [(518, 518), (462, 616), (700, 700)]
VARIANTS = ("base", "off", "on")  # base = tokens removed = the untouched model


def build(spec: dict[str, Any] | str, image_size: int | None = None):
    """A depth adapter around a randomly initialised model built from `spec` (a MODELS key or dict)."""
    from transformers import (DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config, DPTConfig,
                              DPTForDepthEstimation)

    s = MODELS[spec] if isinstance(spec, str) else spec
    torch.manual_seed(0)
    if s["family"] == "da":
        backbone = Dinov2Config(hidden_size=s["hidden"], num_hidden_layers=s["depth"], num_attention_heads=s["heads"],
                                intermediate_size=4 * s["hidden"], patch_size=14, image_size=image_size or 518,
                                out_indices=s["out"], apply_layernorm=True, reshape_hidden_states=False,
                                layerscale_value=1.0, attn_implementation="sdpa")
        config = DepthAnythingConfig(backbone_config=backbone, reassemble_hidden_size=s["hidden"],
                                     neck_hidden_sizes=s["neck"], fusion_hidden_size=s["fusion"], patch_size=14)
        model = DepthAnythingForDepthEstimation(config)
    else:
        config = DPTConfig(hidden_size=s["hidden"], num_hidden_layers=s["depth"], num_attention_heads=s["heads"],
                           intermediate_size=4 * s["hidden"], image_size=image_size or 384, patch_size=16,
                           backbone_out_indices=s["out"], neck_hidden_sizes=s["neck"], fusion_hidden_size=s["fusion"],
                           use_auxiliary_head=False, attn_implementation="sdpa")
        model = DPTForDepthEstimation(config)
    return adapter_for(model.eval())


def profile_forward(fn) -> tuple[int, list[str]]:
    """Run `fn()` under the profiler: (peak tensor bytes allocated during it, aten op names in order).

    The peak is the allocator's running total at each allocation event, counted from the start of
    the window, so weights and anything else allocated before do not enter it.
    """
    from torch._C._profiler import _EventType
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        fn()
    stack, allocs, ops = list(prof.profiler.kineto_results.experimental_event_tree()), [], []
    while stack:
        event = stack.pop()
        stack.extend(event.children)
        if event.tag == _EventType.Allocation:
            allocs.append((event.start_time_ns, event.extra_fields.alloc_size))
        elif event.tag == _EventType.TorchOp:
            ops.append((event.start_time_ns, event.name))
    live = peak = 0
    for _, size in sorted(allocs):
        live += size
        peak = max(peak, live)
    return peak, [name for _, name in sorted(ops)]


class Variants:
    """One model that switches between the three variants in place."""

    def __init__(self, adapter, m: int) -> None:
        self.adapter, self.m, self.tokens = adapter, m, None

    def set(self, variant: str) -> None:
        if variant == "base":
            if self.tokens is not None:
                self.tokens.remove()
                self.tokens = None
            return
        if self.tokens is None:
            self.tokens = ta.add_calibration_tokens(self.adapter.model, m=self.m, blocks=self.adapter.blocks,
                                                    generator=torch.Generator().manual_seed(0))

    def context(self, variant: str):
        """`tokens.disabled()` for the off variant, nothing otherwise."""
        return self.tokens.disabled() if variant == "off" else contextlib.nullcontext()

    def param_bytes(self) -> int:
        return sum(p.numel() * p.element_size() for p in self.adapter.model.parameters())


def measure(adapter, size: tuple[int, int], m: int = 8, rounds: int = 8, batch: int = 1) -> dict[str, Any]:
    """FLOPs, op sequences, parameter and peak memory, and interleaved timings of the three variants."""
    x = torch.rand(batch, 3, *size)
    v = Variants(adapter, m)
    out: dict[str, Any] = {"blocks": len(adapter.blocks)}
    flops, ops, mem, params = {}, {}, {}, {}
    with torch.inference_mode():
        for name in VARIANTS:  # one counted forward each; doubles as the warm-up
            v.set(name)
            counter = FlopCounterMode(display=False, custom_mapping=FLOP_MAPPING)
            with counter, v.context(name):
                adapter(x)
            flops[name], params[name] = counter.get_total_flops(), v.param_bytes()
            with v.context(name):
                mem[name], ops[name] = profile_forward(lambda: adapter(x))
        times: dict[str, list[float]] = {k: [] for k in VARIANTS}
        cpu: dict[str, list[float]] = {k: [] for k in VARIANTS}  # process CPU time: less hit by other jobs
        for r in range(rounds):
            order = VARIANTS[r % 3:] + VARIANTS[:r % 3]  # rotate, so no variant always runs first
            for name in order:
                v.set(name)
                with v.context(name):
                    t, c = time.perf_counter(), time.process_time()
                    adapter(x)
                    times[name].append(time.perf_counter() - t)
                    cpu[name].append(time.process_time() - c)
    v.set("base")
    out["flops"], out["params"], out["peak"], out["times"], out["cpu"] = flops, params, mem, times, cpu
    out["sdpa_calls"] = {k: sum(op.removeprefix("aten::") in FUSED_SDPA for op in ops[k]) for k in VARIANTS}
    out["softmax_calls"] = {k: sum(op in ("aten::_softmax", "aten::softmax") for op in ops[k]) for k in VARIANTS}
    out["off_same_ops_as_base"] = ops["off"] == ops["base"]
    for clock, series in (("", times), ("cpu_", cpu)):
        for k in ("on", "off"):
            ratios = [a / b for a, b in zip(series[k], series["base"])]
            q = statistics.quantiles(ratios, n=4) if len(ratios) > 1 else [ratios[0]] * 3
            out[f"{clock}{k}_ratio"] = (statistics.median(ratios), q[0], q[2])
            out[f"{clock}{k}_ci"] = median_ci(ratios)
            # Noise only ever adds time, so the fastest of many runs is a steadier estimate than the median.
            out[f"{clock}{k}_min_ratio"] = min(series[k]) / min(series["base"])
    return out


def median_ci(xs: list[float]) -> tuple[float, float]:
    """A distribution-free 95% confidence interval of the median: order statistics n/2 -+ 0.98 sqrt(n).

    Needs ~10 rounds to mean anything; with fewer it spans the whole sample.
    """
    xs, n = sorted(xs), len(xs)
    half = 0.98 * n ** 0.5
    lo, hi = max(0, int(n / 2 - half)), min(n - 1, int(-(-(n / 2 + half) // 1)))
    return xs[lo], xs[hi]


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return f"{cpu}, {os.cpu_count()} cores, torch {torch.__version__}, {torch.get_num_threads()} threads"


def pct(x: float) -> str:
    return f"{100 * (x - 1):+.2f}%"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--models", nargs="+", default=["da2-s", "da2-b"], choices=list(MODELS))
    p.add_argument("--sizes", nargs="+", default=["518x518"], help="HxW; DPT rounds to multiples of 16")
    p.add_argument("--all", action="store_true", help="every model at 518x518, 462x616 and 700x700")
    p.add_argument("--m", type=int, default=8)
    p.add_argument("--rounds", type=int, default=8, help="interleaved rounds (one forward per variant each)")
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--release-memory", action="store_true", help="glibc's default malloc (no keep_freed_memory)")
    args = p.parse_args()
    kept = False if args.release_memory else ta.keep_freed_memory()  # as the CLI: fewer page faults, less noise
    if args.threads:
        torch.set_num_threads(args.threads)
    models = list(MODELS) if args.all else args.models
    sizes = PAPER_SIZES if args.all else [tuple(int(v) for v in s.split("x")) for s in args.sizes]
    print(f"# machine: {machine()}; load average at start {os.getloadavg()}; keep_freed_memory: {kept}")
    print("| model | size (tokens N) | FLOP ratio on/base | wall on/base (IQR) | wall off/base (IQR) | "
          "CPU-time on/base (IQR) | CPU-time off/base (IQR) | 95% CI of the median, wall on/base; off/base | "
          "fastest on/base; off/base | "
          "median s base/off/on | token bytes (= L·M·F·4) | params +% | peak fwd memory +bytes (+%) | "
          "fused SDPA calls base/off/on | off ops == base ops |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name in models:
        for size in sizes:
            adapter = build(name)
            size = adapter.valid_size(*size)
            r = measure(adapter, size, args.m, args.rounds, args.batch)
            p_ = adapter.patch_size
            n = (size[0] // p_) * (size[1] // p_) + 1
            dim = MODELS[name]["hidden"]
            expect = r["blocks"] * args.m * dim * 4
            tok = r["params"]["on"] - r["params"]["base"]
            med = "/".join(f"{statistics.median(r['times'][k]):.2f}" for k in VARIANTS)
            dpeak = r["peak"]["on"] - r["peak"]["base"]
            total_base = r["peak"]["base"] + r["params"]["base"]
            iqr = " | ".join(f"{pct(q[0])} ({pct(q[1])}..{pct(q[2])})" for q in
                             (r["on_ratio"], r["off_ratio"], r["cpu_on_ratio"], r["cpu_off_ratio"]))
            ci = "; ".join(f"{pct(r[k][0])}..{pct(r[k][1])}" for k in ("on_ci", "off_ci"))
            ci += f" | {pct(r['on_min_ratio'])}; {pct(r['off_min_ratio'])}"
            print(f"| {name} | {size[0]}x{size[1]} ({n}) | {pct(r['flops']['on'] / r['flops']['base'])} | {iqr} | {ci} "
                  f"| {med} | {tok} ({'=' if tok == expect else '!='} {expect}) "
                  f"| {100 * tok / r['params']['base']:.3f}% "
                  f"| {dpeak + tok:+d} ({100 * (dpeak + tok) / total_base:.3f}% of params+activations) "
                  f"| {r['sdpa_calls']['base']}/{r['sdpa_calls']['off']}/{r['sdpa_calls']['on']} "
                  f"| {r['off_same_ops_as_base']} |", flush=True)
            del adapter
    print(f"# load average at end {os.getloadavg()}")


if __name__ == "__main__":
    main()
