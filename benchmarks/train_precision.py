"""The sandbox's training step in fp32 and under bfloat16 autocast, side by side (``SandboxTrainConfig.precision``).

    python benchmarks/train_precision.py                     # 2.8M ViT, 3.2M hybrid, 2.8M U-Net probe; 20 steps
    python benchmarks/train_precision.py --models hybrid --steps 40 --threads 2

Each model trains by the recipe's own ``tokenadapt_lab.sandbox_train.fit`` (batch 16, 64 x 64 renders, the loss in
fp32) for ``--steps`` steps per try, fp32 and bf16 alternating, ``--repeats`` times; the table gives the fastest
try of each as seconds per step and the ratio. Run it on an otherwise idle machine. On a CPU without AVX512-BF16
(``lscpu | grep bf16``) bf16 is emulated and slower.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

import torch

MODELS = ("vit", "hybrid", "unet")


def build(name: str) -> torch.nn.Module:
    """The session-8 models: the 2.8M ViT sandbox (width 128, 8 blocks), its hybrid-stem twin, the U-Net probe."""
    from tokenadapt.synthetic.sandbox import SandboxConfig, SandboxDepthModel
    from tokenadapt_lab.probes import ConvUNetProbe

    if name == "unet":
        return ConvUNetProbe()
    return SandboxDepthModel(SandboxConfig(embed_dim=128, depth=8, num_heads=2, taps=(1, 3, 5, 7),
                                           stem="hybrid" if name == "hybrid" else "patch"))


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
    parser.add_argument("--models", nargs="+", choices=MODELS, default=list(MODELS))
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
    print("| model | fp32 s/step | bf16 s/step | fp32 / bf16 |")
    print("|---|---|---|---|")
    for name in args.models:
        best = {"fp32": float("inf"), "bf16": float("inf")}
        for _ in range(args.repeats):
            for precision in best:
                best[precision] = min(best[precision], time_fit(name, precision, train, val, cfg, args.steps))
        print(f"| {name} | {best['fp32']:.3f} | {best['bf16']:.3f} | {best['fp32'] / best['bf16']:.2f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
