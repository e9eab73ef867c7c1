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
    python benchmarks/overhead.py --models dpt-beit-l depth-pro --rounds 2   # at 512x512 and 1536x1536

Depth Pro runs at one input size (1536x1536: tiles of 384 at three scales); other sizes are refused,
as its adapter would resize them to it. Its sequence column reads "N in each of T tiles + image + FOV":
the patch encoder runs the T tiles as one batch, the image and FOV encoders the whole image at 384.
The fused-SDPA column counts the fused attention kernels per forward; a model whose attention runs
outside them (eager) shows 0 there and its softmax calls beside it, and its FLOPs still count the
attention matmuls.

On a CUDA device (`--device cuda`, the default when one is visible) the same three variants run
on two copies of the model (one untouched, one with tokens, so switching never recompiles), after
warm-up, each forward timed with CUDA events, in fp32 and bf16, eager and `torch.compile`d; the
peak memory of a forward is `torch.cuda.max_memory_allocated` after `reset_peak_memory_stats`, and
the compiled runs report the graph breaks of each variant (`torch._dynamo.explain`) and any
recompile while timed.

    python benchmarks/overhead.py --device cuda --models da2-s da2-l dpt-l --batch 1 8 --rounds 30
"""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
import statistics
import time
from typing import Any

import devices  # devices.cuda_time_ms / cuda_peak_bytes: the GPU calls, one place to replace in tests
import torch
from devices import check_device, compiled_graphs, default_device, gpu_name, markdown_table, size_arg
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

# Public Hugging Face configs of the checkpoints (Depth-Anything-V2-{Small,Base,Large}-hf, Intel/dpt-large), and
# the two below as transformers' conversion scripts build them.
MODELS: dict[str, dict[str, Any]] = {
    "da2-s": dict(family="da", hidden=384, depth=12, heads=6, out=[3, 6, 9, 12], neck=[48, 96, 192, 384], fusion=64),
    "da2-b": dict(family="da", hidden=768, depth=12, heads=12, out=[3, 6, 9, 12], neck=[96, 192, 384, 768], fusion=128),
    "da2-l": dict(family="da", hidden=1024, depth=24, heads=16, out=[5, 12, 18, 24], neck=[256, 512, 1024, 1024],
                  fusion=256),
    "dpt-l": dict(family="dpt", hidden=1024, depth=24, heads=16, out=[5, 11, 17, 23], neck=[256, 512, 1024, 1024],
                  fusion=256),
    # Intel/dpt-beit-large-512 (MiDaS v3.1 BEiT-L 512; convert_dpt_beit_to_hf.py): BEiT-L/16 at 512 with
    # relative-position bias, out_indices [6, 12, 18, 24], DPTConfig defaults otherwise. Default size 512x512.
    "dpt-beit-l": dict(family="dpt-beit", hidden=1024, depth=24, heads=16, out=[6, 12, 18, 24],
                       neck=[256, 512, 1024, 1024], fusion=256, patch=16, image=512),
    # apple/DepthPro-hf (convert_depth_pro_weights_to_hf.py): one DINOv2-L/16 at 384 for each of the patch,
    # image and FOV encoders, use_fov_model=True, DepthProConfig defaults otherwise (tiles of 384 at scales
    # 0.25, 0.5, 1: one input size, 1536x1536). `config`: extra DepthProConfig arguments (the tests' tiny layout).
    "depth-pro": dict(family="depth-pro", hidden=1024, depth=24, heads=16, patch=16, image=384, fov=True),
}
PAPER_SIZES = [(518, 518), (462, 616), (700, 700)]
VARIANTS = ("base", "off", "on")  # base = tokens removed = the untouched model


def build(spec: dict[str, Any] | str, image_size: int | None = None, device: str | torch.device | None = None):
    """A depth adapter around a randomly initialised model built from `spec` (a MODELS key or dict).

    `image_size`: the ViT's configured image size (position embeddings; default: the checkpoint's); for
    Depth Pro, which runs at one input size, it may only name that size (anything else is refused).
    `device`: build the model there (weights initialised on it: no CPU copy of a large model).
    """
    s = MODELS[spec] if isinstance(spec, str) else spec
    if image_size is not None and s["family"] == "depth-pro":
        check_size(s, (image_size, image_size))
        image_size = None
    torch.manual_seed(0)
    with torch.device(device) if device is not None else contextlib.nullcontext():
        model = _model(s, image_size)
    return adapter_for(model.eval())


def _model(s: dict[str, Any], image_size: int | None):
    from transformers import (
        BeitConfig,
        DepthAnythingConfig,
        DepthAnythingForDepthEstimation,
        DepthProForDepthEstimation,
        Dinov2Config,
        DPTConfig,
        DPTForDepthEstimation,
    )

    if s["family"] == "da":
        backbone = Dinov2Config(hidden_size=s["hidden"], num_hidden_layers=s["depth"], num_attention_heads=s["heads"],
                                intermediate_size=4 * s["hidden"], patch_size=14, image_size=image_size or 518,
                                out_indices=s["out"], apply_layernorm=True, reshape_hidden_states=False,
                                layerscale_value=1.0, attn_implementation="sdpa")
        config = DepthAnythingConfig(backbone_config=backbone, reassemble_hidden_size=s["hidden"],
                                     neck_hidden_sizes=s["neck"], fusion_hidden_size=s["fusion"], patch_size=14)
        return DepthAnythingForDepthEstimation(config)
    if s["family"] == "dpt-beit":
        # SDPA as transformers' default (the bias is its float mask); `attn="eager"` to measure eager attention.
        backbone = BeitConfig(hidden_size=s["hidden"], num_hidden_layers=s["depth"], num_attention_heads=s["heads"],
                              intermediate_size=4 * s["hidden"], patch_size=s["patch"], image_size=image_size or s["image"],
                              use_relative_position_bias=True, reshape_hidden_states=False, out_indices=s["out"],
                              attn_implementation=s.get("attn", "sdpa"))
        return DPTForDepthEstimation(DPTConfig(backbone_config=backbone, neck_hidden_sizes=s["neck"],  # DPT's choice
                                               fusion_hidden_size=s["fusion"],  # wins over its backbone's
                                               attn_implementation=s.get("attn", "sdpa")))
    if s["family"] == "depth-pro":
        return DepthProForDepthEstimation(_depth_pro_config(s))
    config = DPTConfig(hidden_size=s["hidden"], num_hidden_layers=s["depth"], num_attention_heads=s["heads"],
                       intermediate_size=4 * s["hidden"], image_size=image_size or 384, patch_size=16,
                       backbone_out_indices=s["out"], neck_hidden_sizes=s["neck"], fusion_hidden_size=s["fusion"],
                       use_auxiliary_head=False, attn_implementation="sdpa")
    return DPTForDepthEstimation(config)


def _depth_pro_config(s: dict[str, Any]):
    from transformers import DepthProConfig

    encoder = {"model_type": "dinov2", "hidden_size": s["hidden"], "num_hidden_layers": s["depth"],
               "num_attention_heads": s["heads"], "patch_size": s["patch"], "image_size": s["image"],
               "use_mask_token": False, "attn_implementation": "sdpa"}
    # One dict each: the config keeps (and edits) the dict it is given.
    return DepthProConfig(patch_size=s["image"], patch_model_config=dict(encoder), image_model_config=dict(encoder),
                          fov_model_config=dict(encoder), use_fov_model=s["fov"], **s.get("config", {}))


def native_size(spec: dict[str, Any] | str) -> tuple[int, int] | None:
    """The one input size a model runs at (Depth Pro: its tile over the smallest scale), None if any size runs."""
    s = MODELS[spec] if isinstance(spec, str) else spec
    if s["family"] != "depth-pro":
        return None
    from tokenadapt.models.depth_pro import native_size as side

    n = side(_depth_pro_config(s))
    return n, n


def check_size(spec: dict[str, Any] | str, size: tuple[int, int]) -> None:
    """Refuse a size other than a fixed-size model's own: its adapter would resize to it and measure that."""
    native = native_size(spec)
    if native is not None and tuple(size) != native:
        n = native[0]
        raise ValueError(f"size {size[0]}x{size[1]}: Depth Pro runs at one input size, {n}x{n} (its tile size over "
                         f"the smallest of scaled_images_ratios), and its adapter resizes every image to it, so "
                         f"another size would measure the {n}x{n} forward; use {n}x{n} or leave the size out")


def sizes_for(spec: dict[str, Any] | str, sizes: list[tuple[int, int]] | None = None,
              all_sizes: bool = False) -> list[tuple[int, int]]:
    """The sizes to measure `spec` at: its one size for Depth Pro (others refused), else `sizes`, the paper's
    three (`all_sizes`) or its default (518x518; the checkpoint's for DPT-BEiT-L: 512x512)."""
    native = native_size(spec)
    if native is not None:
        for size in sizes or []:
            check_size(spec, size)
        return [native]
    s = MODELS[spec] if isinstance(spec, str) else spec
    return PAPER_SIZES if all_sizes else sizes or [(s.get("image", 518),) * 2]


def sequence(adapter, spec: dict[str, Any] | str, size: tuple[int, int]) -> str:
    """Each ViT call's sequence length N at `size`, as the table's size column shows it."""
    s = MODELS[spec] if isinstance(spec, str) else spec
    if s["family"] != "depth-pro":
        p = adapter.patch_size
        return str((size[0] // p) * (size[1] // p) + 1)
    config, side = adapter.model.config, size[0]
    n = (s["image"] // s["patch"]) ** 2 + 1
    tiles = 0  # as transformers' split_to_patches: one tile at the tile size, else unfolded with overlap
    for ratio, overlap in zip(config.scaled_images_ratios, config.scaled_images_overlap_ratios):
        scaled, tile = int(side * ratio), config.patch_size
        tiles += 1 if scaled == tile else ((scaled - tile) // int(tile * (1 - overlap)) + 1) ** 2
    return f"{n} in each of {tiles} tiles + image" + (" + FOV" if s["fov"] else "")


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

    def __init__(self, adapter, m: int, attach=None) -> None:
        self.adapter, self.m, self.tokens = adapter, m, None
        self.attach = attach or (lambda: ta.add_calibration_tokens(
            adapter.model, m=m, generator=torch.Generator().manual_seed(0)))

    def set(self, variant: str) -> None:
        if variant == "base":
            if self.tokens is not None:
                self.tokens.remove()
                self.tokens = None
            return
        if self.tokens is None:
            self.tokens = self.attach()

    def context(self, variant: str):
        """`tokens.disabled()` for the off variant, nothing otherwise."""
        return self.tokens.disabled() if variant == "off" else contextlib.nullcontext()

    def param_bytes(self) -> int:
        return sum(p.numel() * p.element_size() for p in self.adapter.model.parameters())


def measure(adapter, size: tuple[int, int], m: int = 8, rounds: int = 8, batch: int = 1, attach=None,
            profile: bool = True) -> dict[str, Any]:
    """FLOPs, op sequences, parameter and peak memory, and interleaved timings of the three variants.

    `attach`: a callable that adds the "on" set to `adapter` and returns its tokens (default: m tokens
    on every block); `profile=False` skips the profiled forwards (peak memory, op sequences);
    `rounds=0` skips the timings. `off_equals_base` / `on_equals_base`: bit-exact output comparisons.
    """
    x = torch.rand(batch, 3, *size)
    v = Variants(adapter, m, attach)
    out: dict[str, Any] = {"blocks": len(adapter.blocks)}
    flops, ops, mem, params, y = {}, {}, {}, {}, {}
    with torch.inference_mode():
        for name in VARIANTS:  # one counted forward each; doubles as the warm-up
            v.set(name)
            counter = FlopCounterMode(display=False, custom_mapping=FLOP_MAPPING)
            with counter, v.context(name):
                y[name] = adapter(x)
            flops[name], params[name] = counter.get_total_flops(), v.param_bytes()
            if profile:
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
    out["off_equals_base"], out["on_equals_base"] = (torch.equal(y[k], y["base"]) for k in ("off", "on"))
    if profile:
        out["sdpa_calls"] = {k: sum(op.removeprefix("aten::") in FUSED_SDPA for op in ops[k]) for k in VARIANTS}
        # aten::softmax dispatches aten::_softmax, and the profiler records both: count the kernel, once a call.
        out["softmax_calls"] = {k: ops[k].count("aten::_softmax") for k in VARIANTS}
        out["off_same_ops_as_base"] = ops["off"] == ops["base"]
    for clock, series in (("", times), ("cpu_", cpu)) if rounds else ():
        out.update(ratio_stats(series, clock))
    return out


def ratio_stats(series: dict[str, list[float]], prefix: str = "") -> dict[str, tuple[float, ...] | float]:
    """Paired per-round ratios of on and off to base: median with IQR, 95% CI of the median, fastest/fastest."""
    out: dict[str, Any] = {}
    for k in ("on", "off"):
        ratios = [a / b for a, b in zip(series[k], series["base"])]
        q = statistics.quantiles(ratios, n=4) if len(ratios) > 1 else [ratios[0]] * 3
        out[f"{prefix}{k}_ratio"] = (statistics.median(ratios), q[0], q[2])
        out[f"{prefix}{k}_ci"] = median_ci(ratios)
        # Noise only ever adds time, so the fastest of many runs is a steadier estimate than the median.
        out[f"{prefix}{k}_min_ratio"] = min(series[k]) / min(series["base"])
    return out


def median_ci(xs: list[float]) -> tuple[float, float]:
    """A distribution-free 95% confidence interval of the median: order statistics n/2 -+ 0.98 sqrt(n).

    Needs ~10 rounds to mean anything; with fewer it spans the whole sample.
    """
    xs, n = sorted(xs), len(xs)
    half = 0.98 * n ** 0.5
    lo, hi = max(0, int(n / 2 - half)), min(n - 1, int(-(-(n / 2 + half) // 1)))
    return xs[lo], xs[hi]


def device_pair(spec: dict[str, Any] | str, device: str | torch.device, m: int = 8):
    """Two copies of the model on `device`: (untouched adapter, adapter with m tokens per block, its tokens).

    Two copies, not one switched by `tokens.remove()`: a compiled model would recompile on every switch.
    """
    base, tok = build(spec, device=device), build(spec, device=device)
    tokens = ta.add_calibration_tokens(tok.model, m=m, generator=torch.Generator().manual_seed(0))
    return base, tok, tokens


def measure_device(base, tok, tokens, size: tuple[int, int], rounds: int = 30, batch: int = 1,
                   compile_backend: str | None = None, warmup: int = 3) -> dict[str, Any]:
    """Interleaved GPU timings, forward peak memory and (compiled) graph breaks of base / off / on.

    `base`, `tok`, `tokens` as `device_pair` returns them, already in the dtype to measure.
    `compile_backend`: None for eager, else a `torch.compile` backend ("inductor").
    Times are milliseconds (CUDA events); peaks are bytes above what was allocated before the forward;
    compiled runs add `graph_breaks` per variant and count graphs compiled while timed (recompiles).
    """
    x = torch.rand(batch, 3, *size, device=base.device)  # (B, 3, H, W); the adapter casts to its dtype
    f_base, f_tok = base.__call__, tok.__call__
    breaks = None
    if compile_backend is not None:
        breaks = graph_breaks(base, tok, tokens, x)  # before compiling: explain resets Dynamo's cache
        f_base = torch.compile(f_base, backend=compile_backend, dynamic=False)
        f_tok = torch.compile(f_tok, backend=compile_backend, dynamic=False)

    def forward(variant: str) -> torch.Tensor:
        if variant == "base":
            return f_base(x)
        with tokens.disabled() if variant == "off" else contextlib.nullcontext():
            return f_tok(x)

    mode = "eager" if compile_backend is None else "compile" if compile_backend == "inductor" else f"compile:{compile_backend}"
    out: dict[str, Any] = {"mode": mode, "dtype": str(base.dtype).removeprefix("torch."),
                           "batch": batch, "blocks": len(tok.blocks), "warmup_s": {}, "peak": {}}
    out["params"] = {"base": _param_bytes(base.model), "on": _param_bytes(tok.model)}
    with torch.inference_mode():
        for v in VARIANTS:  # the first call compiles
            t = time.perf_counter()
            for _ in range(warmup):
                devices.cuda_time_ms(lambda v=v: forward(v))
            out["warmup_s"][v] = time.perf_counter() - t
        for v in VARIANTS:
            before, peak = devices.cuda_peak_bytes(lambda v=v: forward(v))
            out["peak"][v] = peak - before
        times: dict[str, list[float]] = {k: [] for k in VARIANTS}
        graphs = compiled_graphs()
        for r in range(rounds):
            for v in VARIANTS[r % 3:] + VARIANTS[:r % 3]:  # rotate, so no variant always runs first
                times[v].append(devices.cuda_time_ms(lambda v=v: forward(v)))
        out["recompiles_while_timed"] = compiled_graphs() - graphs  # > 0: the timings mix compiled and new code
    out["times_ms"] = times
    out["median_ms"] = {k: statistics.median(t) for k, t in times.items()}
    out["on_minus_base_ms"] = statistics.median(a - b for a, b in zip(times["on"], times["base"]))
    if breaks is not None:
        out["graph_breaks"], out["extra_graph_breaks"] = breaks, max(breaks["on"], breaks["off"]) - breaks["base"]
    return {**out, **ratio_stats(times)}


def graph_breaks(base, tok, tokens, x: torch.Tensor) -> dict[str, int]:
    """Graph breaks of each variant's forward on `x`, as `torch._dynamo.explain` counts them (graphs - 1).

    Counted per variant in a fresh Dynamo state (explain resets it), so frames the variants share
    count for each of them.
    """
    out = {}
    with torch.inference_mode():
        for v in VARIANTS:
            with tokens.disabled() if v == "off" else contextlib.nullcontext():
                out[v] = torch._dynamo.explain(base.__call__ if v == "base" else tok.__call__)(x).graph_break_count
    return out


def _param_bytes(model: torch.nn.Module) -> int:
    return sum(p.numel() * p.element_size() for p in model.parameters())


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


DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device", choices=["cpu", "cuda"], default=default_device(), help="default: cuda when available")
    p.add_argument("--models", nargs="+", default=["da2-s", "da2-b"], choices=list(MODELS))
    p.add_argument("--sizes", nargs="+", type=size_arg, default=None,
                   help="HxW; DPT rounds to multiples of 16 (default: 518x518; dpt-beit-l 512x512; depth-pro runs "
                        "at 1536x1536 only)")
    p.add_argument("--all", action="store_true", help="every model at 518x518, 462x616 and 700x700 (depth-pro: 1536x1536)")
    p.add_argument("--m", type=int, default=8)
    p.add_argument("--rounds", type=int, default=None,
                   help="interleaved rounds (one forward per variant each); default 8 on cpu, 30 on cuda")
    p.add_argument("--batch", type=int, nargs="+", default=None, help="default: 1 on cpu, 1 and 8 on cuda")
    p.add_argument("--dtypes", nargs="+", choices=list(DTYPES), default=None, help="cuda only (default: both)")
    p.add_argument("--modes", nargs="+", choices=["eager", "compile"], default=None,
                   help="cuda only (default: both); compile = torch.compile with inductor")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--release-memory", action="store_true", help="glibc's default malloc (no keep_freed_memory)")
    args = p.parse_args(argv)
    check_device(p, args)
    cuda = args.device == "cuda"
    if not cuda and (args.dtypes or args.modes):
        p.error("--dtypes and --modes apply to --device cuda; the CPU measurement is fp32, eager")
    args.rounds = (30 if cuda else 8) if args.rounds is None else args.rounds
    args.batch = ([1, 8] if cuda else [1]) if args.batch is None else args.batch
    args.dtypes, args.modes = args.dtypes or list(DTYPES), args.modes or ["eager", "compile"]
    if not cuda and len(args.batch) > 1:
        p.error(f"--batch {args.batch}: one batch size per CPU run")
    if min(args.batch) < 1 or args.rounds < 1 or args.m < 1:
        p.error(f"--batch {args.batch}, --rounds {args.rounds}, --m {args.m}: each must be >= 1")
    for name in list(MODELS) if args.all else args.models:
        try:
            sizes_for(name, None if args.all else args.sizes, args.all)
        except ValueError as e:
            p.error(f"--models {name} --sizes: {e}")
    return args


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    if args.device == "cuda":
        main_cuda(args)
        return
    kept = False if args.release_memory else ta.keep_freed_memory()  # as the CLI: fewer page faults, less noise
    if args.threads:
        torch.set_num_threads(args.threads)
    models = list(MODELS) if args.all else args.models
    print(f"# machine: {machine()}; load average at start {os.getloadavg()}; keep_freed_memory: {kept}")
    print("| model | size (tokens N) | FLOP ratio on/base | wall on/base (IQR) | wall off/base (IQR) | "
          "CPU-time on/base (IQR) | CPU-time off/base (IQR) | 95% CI of the median, wall on/base; off/base | "
          "fastest on/base; off/base | "
          "median s base/off/on | token bytes (= L·M·F·4) | params +% | peak fwd memory +bytes (+%) | "
          "fused SDPA calls base/off/on | off ops == base ops |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name in models:
        for size in sizes_for(name, None if args.all else args.sizes, args.all):
            adapter = build(name)
            size = adapter.valid_size(*size)
            r = measure(adapter, size, args.m, args.rounds, args.batch[0])
            n = sequence(adapter, name, size)
            dim = MODELS[name]["hidden"]
            expect = r["blocks"] * args.m * dim * 4
            tok = r["params"]["on"] - r["params"]["base"]
            med = "/".join(f"{statistics.median(r['times'][k]):.2f}" for k in VARIANTS)
            dpeak = r["peak"]["on"] - r["peak"]["base"]
            sdpa = "/".join(str(r["sdpa_calls"][k]) for k in VARIANTS)
            if any(r["softmax_calls"].values()):  # attention outside the fused kernel (eager): say so, do not hide it
                sdpa += " (softmax " + "/".join(str(r["softmax_calls"][k]) for k in VARIANTS) + ")"
            total_base = r["peak"]["base"] + r["params"]["base"]
            iqr = " | ".join(f"{pct(q[0])} ({pct(q[1])}..{pct(q[2])})" for q in
                             (r["on_ratio"], r["off_ratio"], r["cpu_on_ratio"], r["cpu_off_ratio"]))
            ci = "; ".join(f"{pct(r[k][0])}..{pct(r[k][1])}" for k in ("on_ci", "off_ci"))
            ci += f" | {pct(r['on_min_ratio'])}; {pct(r['off_min_ratio'])}"
            print(f"| {name} | {size[0]}x{size[1]} ({n}) | {pct(r['flops']['on'] / r['flops']['base'])} | {iqr} | {ci} "
                  f"| {med} | {tok} ({'=' if tok == expect else '!='} {expect}) "
                  f"| {100 * tok / r['params']['base']:.3f}% "
                  f"| {dpeak + tok:+d} ({100 * (dpeak + tok) / total_base:.3f}% of params+activations) "
                  f"| {sdpa} "
                  f"| {r['off_same_ops_as_base']} |", flush=True)
            del adapter
    print(f"# load average at end {os.getloadavg()}")



def device_summary(name: str, size: tuple[int, int], r: dict[str, Any]) -> dict[str, Any]:
    """One flat row of a `measure_device` result, as the table and the JSON report show it."""
    tok = r["params"]["on"] - r["params"]["base"]
    extra = r["peak"]["on"] - r["peak"]["base"] + tok
    iqr = {k: f"{100 * (r[f'{k}_ratio'][1] - 1):+.2f}..{100 * (r[f'{k}_ratio'][2] - 1):+.2f}" for k in ("on", "off")}
    row = {"model": name, "size": f"{size[0]}x{size[1]}", "dtype": r["dtype"], "mode": r["mode"], "batch": r["batch"],
           "base ms": r["median_ms"]["base"], "off ms": r["median_ms"]["off"], "on ms": r["median_ms"]["on"],
           "on-base ms": r["on_minus_base_ms"],
           "on/base %": 100 * (r["on_ratio"][0] - 1), "on/base IQR %": iqr["on"],
           "off/base %": 100 * (r["off_ratio"][0] - 1), "off/base IQR %": iqr["off"],
           "fastest on/base %": 100 * (r["on_min_ratio"] - 1),
           "token bytes": tok, "peak +bytes": extra,
           "peak +%": 100 * extra / (r["peak"]["base"] + r["params"]["base"])}
    compiled = "graph_breaks" in r  # eager rows leave these cells empty
    row["graph breaks base/off/on"] = "/".join(str(r["graph_breaks"][k]) for k in VARIANTS) if compiled else None
    row["recompiles while timed"] = r["recompiles_while_timed"] if compiled else None
    return row


def main_cuda(args: argparse.Namespace) -> None:
    print(f"# device: {gpu_name()}; m={args.m}, {args.rounds} interleaved rounds, CUDA-event times")
    rows = []
    for name in list(MODELS) if args.all else args.models:
        base, tok, tokens = device_pair(name, args.device, args.m)
        for dtype in sorted(args.dtypes, key=list(DTYPES).index):  # fp32 first: the cast to bf16 is one-way
            base.model.to(DTYPES[dtype])
            tok.model.to(DTYPES[dtype])
            for size in sizes_for(name, None if args.all else args.sizes, args.all):
                size = base.valid_size(*size)
                for mode in args.modes:
                    for batch in args.batch:
                        r = measure_device(base, tok, tokens, size, args.rounds, batch,
                                           "inductor" if mode == "compile" else None)
                        rows.append(device_summary(name, size, r))
                        table = markdown_table(rows).splitlines()
                        print("\n".join(table if len(rows) == 1 else table[-1:]), flush=True)
        del base, tok, tokens
        torch.cuda.empty_cache()


if __name__ == "__main__":
    main()
