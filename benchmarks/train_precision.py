"""The sandbox's training step in fp32 and under bfloat16 autocast, and across architectures, side by side.

    python benchmarks/train_precision.py                     # 2.8M ViT, 3.2M hybrid, 2.8M U-Net probe; 20 steps
    python benchmarks/train_precision.py --models hybrid --steps 40 --threads 2
    python benchmarks/train_precision.py --models hybrid16 hybrid16s2 --precisions bf16   # stem stride 1 against 2

Each model trains by the recipe's own ``tokenadapt_lab.sandbox_train.fit`` (batch 16, 64 x 64 renders, the loss in
fp32) for ``--steps`` steps per try, every model and precision in turn, ``--repeats`` times; the table gives the
fastest try of each as seconds per step, the fp32 / bf16 ratio, each model's time against the first one's (same
precision), and the FLOPs of one forward and backward pass (``torch.utils.flop_counter``, bf16 counted like fp32). Run it on an otherwise idle machine. On a CPU without AVX512-BF16
(``lscpu | grep bf16``) bf16 is emulated and slower.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

import torch

MODELS = ("vit", "hybrid", "unet", "hybrid16", "hybrid16s2")
PRECISIONS = ("fp32", "bf16")


def build(name: str) -> torch.nn.Module:
    """The session-8 models: the 2.8M ViT sandbox (width 128, 8 blocks), its hybrid-stem twin, the U-Net probe;
    session 10's stride-16 hybrid with the U-Net decoder (2.89M), and session 11's twin without its
    full-resolution stage (``stem_stride=2``, 2.86M)."""
    from tokenadapt.synthetic.sandbox import SandboxConfig, SandboxDepthModel
    from tokenadapt_lab.probes import ConvUNetProbe

    if name == "unet":
        return ConvUNetProbe()
    vit = {"embed_dim": 128, "depth": 8, "num_heads": 2, "taps": (1, 3, 5, 7)}
    if name == "hybrid16":
        return SandboxDepthModel(SandboxConfig(**vit, stem="hybrid", decoder="unet", patch_size=16,
                                               stem_widths=(24, 48, 96, 96)))
    if name == "hybrid16s2":
        return SandboxDepthModel(SandboxConfig(**vit, stem="hybrid", decoder="unet", patch_size=16,
                                               stem_widths=(48, 96, 96), stem_stride=2))
    return SandboxDepthModel(SandboxConfig(**vit, stem="hybrid" if name == "hybrid" else "patch"))


def step_flops(name: str, batch_size: int, size: int) -> float:
    """FLOPs of one forward and backward pass of ``name`` on a ``batch_size x 3 x size x size`` batch."""
    from torch.utils.flop_counter import FlopCounterMode

    model = build(name).train()
    with FlopCounterMode(display=False) as counter:
        model(torch.rand(batch_size, 3, size, size)).mean().backward()
    return float(counter.get_total_flops())


def time_fit(name: str, precision: str, train: dict, val: dict, cfg, steps: int) -> float:
    """Seconds per step of ``fit`` for ``steps`` steps (one validation pass at the end, on ``val``)."""
    from tokenadapt_lab.sandbox_train import fit

    torch.manual_seed(0)
    model = build(name)
    run = dataclasses.replace(cfg, steps=steps, precision=precision, log_every=10 ** 9)
    t0 = time.perf_counter()
    fit(model, train, val, run, log=lambda _: None)
    return (time.perf_counter() - t0) / steps


def main(argv: list[str] | None = None) -> int:
    from tokenadapt_lab.sandbox_train import SandboxTrainConfig, training_set

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--models", nargs="+", choices=MODELS, default=list(MODELS[:3]))
    parser.add_argument("--precisions", nargs="+", choices=PRECISIONS, default=list(PRECISIONS))
    parser.add_argument("--steps", type=int, default=20, help="steps per timed try (default %(default)s)")
    parser.add_argument("--repeats", type=int, default=2, help="tries per model and precision; the fastest counts")
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    for name in ("steps", "repeats", "batch_size", "threads"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} {getattr(args, name)}; expected a positive integer")
    torch.set_num_threads(args.threads)
    cfg = dataclasses.replace(SandboxTrainConfig(), train_images=64, val_images=8, batch_size=args.batch_size,
                              warmup=1, families=("room", "clutter"))
    train, val = training_set(cfg).stack(), training_set(cfg, "val").stack()
    print(f"fit, batch {args.batch_size}, {cfg.image_size} px, {args.steps} steps per try, best of {args.repeats}, "
          f"{args.threads} thread(s), load average {os.getloadavg()[0]:.2f}\n")
    best = {(name, p): float("inf") for name in args.models for p in args.precisions}
    for _ in range(args.repeats):  # every model and precision once per round, so drifting load hits all alike
        for name, precision in best:
            best[name, precision] = min(best[name, precision], time_fit(name, precision, train, val, cfg, args.steps))
    first = args.models[0]
    cols = [f"{p} s/step" for p in args.precisions] + [f"{p} / {first}'s" for p in args.precisions]
    both = len(args.precisions) == 2
    print("| model | GFLOP/step | " + " | ".join(cols) + (" | fp32 / bf16 |" if both else " |"))
    print("|---|---|" + "---|" * (len(cols) + both))
    for name in args.models:
        cells = [f"{best[name, p]:.3f}" for p in args.precisions]
        cells += [f"{best[name, p] / best[first, p]:.2f}" for p in args.precisions]
        if both:
            cells.append(f"{best[name, 'fp32'] / best[name, 'bf16']:.2f}")
        gflop = step_flops(name, args.batch_size, cfg.image_size) / 1e9
        print(f"| {name} | {gflop:.1f} | " + " | ".join(cells) + " |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
