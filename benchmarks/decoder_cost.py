"""Inference and training cost of the decoder adapters (issue #17) on real architectures, random weights.

Inference, per model, for three sets (m tokens on every block; `tokens`: nothing else, `affine`:
+ per-stage scale and shift, `lora`: + PEFT LoRA of rank r on the decoder's convolutions):
trainable parameters (tokens, decoder adapter, and the model's actual ``requires_grad`` count), the
token file's size, FLOPs of one forward (FlopCounterMode: matmuls, convolutions, attention; the
affine adapter's elementwise scale and shift is not a FLOP there) with the set removed (base), off
(`tokens.disabled()`) and on, whether off is bit-exact to base, and, for the `--timed` models, the
median of paired per-round time ratios on/base and off/base over interleaved rounds (all of this is
`overhead.measure`, one call per set). The decoder adapter's values are drawn away from their
identity init, so "on" really changes the decoder's output; that does not change what it costs.

Training, per model: one `TrainingRun.train_step` of tokens, tokens + affine, tokens + LoRA and full
fine-tuning (`train_cost.make_run`): step FLOPs (forward + backward), peak memory of a steady-state
step in a fresh subprocess (`train_cost.memory`: tensors alive at the step's start + the profiler's
peak during it; on a GPU `max_memory_allocated`), and for the `--timed` models the median of paired
per-step time ratios to the token step (interleaved steps, `train_cost.timing`).

    python benchmarks/decoder_cost.py                                   # da2-s and da2-l at 518x518
    python benchmarks/decoder_cost.py --models da2-s --train-models     # da2-s inference only
    python benchmarks/decoder_cost.py --device cuda --timed da2-s da2-l --rounds 30 --train-rounds 10

On a GPU the inference timings come from `overhead.measure_device` (two copies of the model, CUDA
events) and the training timings from CUDA events; FLOPs and bit-exactness are counted as on the CPU.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import torch
import train_cost
from devices import check_device, default_device, gpu_name, size_arg
from overhead import MODELS, build, machine, measure, measure_device, pct

import tokenadapt as ta

KINDS = ("tokens", "affine", "lora")  # what the measured set holds besides its tokens
TRAIN_VARIANTS = ["tokens", "tokens+affine", "tokens+lora", "finetune"]  # train_cost.make_run variants


def attacher(adapter, kind: str, m: int = 8, rank: int = 4):
    """A callable that adds one set to `adapter` (m tokens per block, plus a `kind` decoder adapter)
    and returns its `CalibrationTokens`; the same values every call."""

    def attach():
        decoder = {} if kind == "tokens" else dict(decoder=adapter.decoder_stages(), decoder_kind=kind, decoder_rank=rank)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(0)  # PEFT draws LoRA's A from the global generator
            tokens = ta.add_calibration_tokens(adapter.model, m=m, generator=torch.Generator().manual_seed(0), **decoder)
            with torch.no_grad():  # away from the identity init (scale 1, shift 0; LoRA's B = 0)
                for p in tokens.decoder.parameters_of("default") if tokens.decoder is not None else []:
                    p.add_(0.05 * torch.randn(p.shape).to(p))
        return tokens

    return attach


def set_sizes(adapter, attach) -> dict[str, int]:
    """Parameter counts of the set `attach` adds, and its token file's size; the model is left as it was."""
    tokens = attach()
    try:
        cfg = tokens.decoder_config("default")
        with tempfile.TemporaryDirectory() as tmp:
            file_bytes = tokens.save(Path(tmp) / "set.safetensors")
        return {"token_params": tokens["default"].numel(), "decoder_params": cfg.num_parameters if cfg else 0,
                "set_params": sum(p.numel() for p in tokens.parameters_of("default")),
                "requires_grad": sum(p.numel() for p in adapter.model.parameters() if p.requires_grad),
                "file_bytes": file_bytes}
    finally:
        tokens.remove()


def inference(name: Any, kind: str, size: tuple[int, int], rounds: int, device: str = "cpu", m: int = 8,
              rank: int = 4, adapter=None) -> dict[str, Any]:
    """Sizes, FLOPs, bit-exactness and (rounds > 0) time ratios of one set on model `name` (a MODELS key or spec).

    `adapter`: measure this one (built from `name` when None). On CUDA the timings run on a second copy.
    """
    adapter = adapter or build(name, device=None if device == "cpu" else device)
    size = adapter.valid_size(*size)
    attach = attacher(adapter, kind, m, rank)
    cpu = device == "cpu"
    r = measure(adapter, size, m, rounds if cpu else 0, attach=attach, profile=cpu and rounds > 0)
    r.update(set_sizes(adapter, attach))
    if rounds and not cpu:
        tok = build(name, device=device)
        timed = measure_device(adapter, tok, attacher(tok, kind, m, rank)(), size, rounds)
        r.update({k: v for k, v in timed.items() if k.endswith(("_ratio", "_ci"))})
        del tok
    return r


def training(variants: list[str], size: tuple[int, int], batch: int, parts: list[str], rounds: int,
             device: str = "cpu", release: bool = False) -> dict[str, dict[str, Any]]:
    """Per variant: trainable parameters and step GFLOP ("flops"), peak bytes ("memory"), seconds per step
    ("time", `rounds` interleaved steps). The model is `train_cost.SPEC`. Each part prints its
    results as a JSON comment line when it is done, so a run stopped later keeps them."""
    out: dict[str, dict[str, Any]] = {v: {} for v in variants}
    where = None if device == "cpu" else device
    if "flops" in parts:
        x = train_cost.images(batch, size).to(device)
        for v in variants:
            run = train_cost.make_run(v, size, batch, device=where)
            out[v]["trainable"] = sum(p.numel() for p in run.params)
            out[v]["flops"] = sum(train_cost.step_flops(run, x))
            del run
        print(f"# step flops: {json.dumps(out)}", flush=True)
    if "memory" in parts:
        for r in train_cost.memory(variants, size, batch, release, device):
            out[r["variant"]].update(peak=r["peak"], held=r["held"])
        print(f"# memory: {json.dumps(out)}", flush=True)
    if "time" in parts and rounds:
        for v, ts in train_cost.timing(variants, size, batch, rounds, device).items():
            out[v]["times"] = ts
    return out


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device", choices=["cpu", "cuda"], default=default_device(), help="default: cuda when available")
    p.add_argument("--models", nargs="*", default=["da2-s", "da2-l"], choices=list(MODELS), help="inference rows")
    p.add_argument("--train-models", nargs="*", default=["da2-s", "da2-l"], choices=list(MODELS),
                   help="training-step rows (none: skip the training part)")
    p.add_argument("--timed", nargs="*", default=["da2-s"], choices=list(MODELS),
                   help="models that also get time ratios (default da2-s: a da2-l forward takes ~35 s on one CPU core)")
    p.add_argument("--train-parts", nargs="+", default=["flops", "memory", "time"], choices=["flops", "memory", "time"])
    p.add_argument("--size", type=size_arg, default=(518, 518))
    p.add_argument("--m", type=int, default=8, help="tokens per block")
    p.add_argument("--rank", type=int, default=4, help="LoRA rank (training: train_cost's rank 4)")
    p.add_argument("--rounds", type=int, default=8, help="interleaved inference rounds of the timed models")
    p.add_argument("--batch", type=int, default=1, help="training batch")
    p.add_argument("--train-rounds", type=int, default=3, help="interleaved timed steps per variant")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--release-memory", action="store_true", help="glibc's default malloc (no keep_freed_memory)")
    args = p.parse_args(argv)
    check_device(p, args)
    if min(args.m, args.rank, args.batch) < 1 or min(args.rounds, args.train_rounds) < 0:
        p.error(f"--m {args.m}, --rank {args.rank}, --batch {args.batch} must be >= 1 and --rounds {args.rounds}, "
                f"--train-rounds {args.train_rounds} >= 0")
    if args.rank != 4 and args.train_models:
        p.error(f"--rank {args.rank}: the training rows use train_cost's rank 4; pass --train-models (none) with it")
    return args


def print_inference(name: str, kind: str, r: dict[str, Any]) -> None:
    f = r["flops"]
    ratios = " | ".join(f"{pct(r[k][0])} ({pct(r[k][1])}..{pct(r[k][2])})" if k in r else "not timed"
                        for k in ("on_ratio", "off_ratio", "cpu_on_ratio", "cpu_off_ratio"))
    ops = {True: "yes", False: "NO"}.get(r.get("off_same_ops_as_base"), "not profiled")
    print(f"| {name} | {kind} | {r['token_params']:,} + {r['decoder_params']:,} "
          f"| {r['requires_grad']:,} ({'=' if r['requires_grad'] == r['set_params'] else '!='} set) "
          f"| {r['file_bytes']:,} | {f['base'] / 1e9:.2f} | {f['on'] / 1e9:.2f} ({pct(f['on'] / f['base'])}) "
          f"| {f['off'] / 1e9:.2f} | {'yes' if r['off_equals_base'] else 'NO'} | {'no' if r['on_equals_base'] else 'yes'} "
          f"| {ops} | {ratios} |", flush=True)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    kept = False if args.release_memory else ta.keep_freed_memory()
    if args.threads:
        torch.set_num_threads(args.threads)
    start = time.perf_counter()
    where = gpu_name() if args.device == "cuda" else machine()
    print(f"# machine: {where}; load average at start {os.getloadavg()}; keep_freed_memory: {kept}")
    print(f"# {args.size[0]}x{args.size[1]}, m={args.m} tokens on every block, LoRA rank {args.rank}, fp32, "
          f"{args.rounds} inference rounds / {args.train_rounds} training steps per variant for {args.timed}")
    if args.models:
        print("\n| model | set | trainable: tokens + decoder | requires_grad in model | token file bytes | GFLOP base "
              "| GFLOP on | GFLOP off | off == base (bit-exact) | on changes output | off ops == base ops "
              "| time on/base (IQR) | time off/base (IQR) | CPU time on/base (IQR) | CPU time off/base (IQR) |\n|"
              + "---|" * 15)
    for name in args.models:
        adapter = build(name, device=None if args.device == "cpu" else args.device)
        for kind in KINDS:
            rounds = args.rounds if name in args.timed else 0
            print_inference(name, kind, inference(name, kind, args.size, rounds, args.device, args.m, args.rank, adapter))
        del adapter
    if args.models:
        print(f"# load average {os.getloadavg()}, {time.perf_counter() - start:.0f} s so far", flush=True)
    for name in args.train_models:
        train_cost.SPEC = name
        parts = [p for p in args.train_parts if p != "time" or name in args.timed]
        res = training(TRAIN_VARIANTS, args.size, args.batch, parts, args.train_rounds, args.device, args.release_memory)
        print(f"\n# {name} training step, batch {args.batch}; time: median of paired per-step ratios to the token step")
        print("| model | step | trainable params | step GFLOP (fwd + bwd) | GFLOP / tokens | peak memory MiB "
              "| peak / tokens | held between steps MiB | median s | time / tokens |\n|---|---|---|---|---|---|---|---|---|---|")
        ref = res["tokens"]
        for v, r in res.items():
            cells = [f"{r['trainable']:,}" if "trainable" in r else "-"]
            cells += [f"{r['flops'] / 1e9:.1f}", f"{r['flops'] / ref['flops']:.3f}"] if "flops" in r else ["-", "-"]
            cells += ([f"{r['peak'] / 2**20:.0f}", f"{r['peak'] / ref['peak']:.3f}", f"{r['held'] / 2**20:.0f}"]
                      if "peak" in r else ["-"] * 3)
            cells += ([f"{statistics.median(r['times']):.2f}",
                       f"{statistics.median(a / b for a, b in zip(r['times'], ref['times'])):.3f}"]
                      if "times" in r else ["-", "not timed"])
            print(f"| {name} | {v} | " + " | ".join(cells) + " |", flush=True)
        print(f"# load average {os.getloadavg()}, {time.perf_counter() - start:.0f} s so far", flush=True)
    print(f"# wall time {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
