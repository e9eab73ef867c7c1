"""Train the sandbox depth model on pinhole renders and write its safetensors weights.

    python scripts/train_sandbox.py --threads 2   # the shipped recipe, zero-shot-9 (2.6 h on this 2-core CPU)
    python scripts/train_sandbox.py --recipe zero-shot --out zs.safetensors --snapshot-every 2000 --resume
    python scripts/train_sandbox.py --steps 50 --train-images 200 --out /tmp/s.safetensors
    python scripts/train_sandbox.py ... --snapshot-every 2000 --resume   # go on from the last snapshot, exactly

``--recipe`` picks a named recipe (``tokenadapt_lab.sandbox_train.RECIPES``) and every other flag replaces
one of its options; the default is the shipped weights' recipe, so with no flags but ``--threads 2`` this
reproduces ``tokenadapt/synthetic/weights/sandbox.safetensors`` (same library versions and CPU kind).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import torch

from tokenadapt.synthetic import DEFAULT_FAMILIES, families_except, family_names
from tokenadapt.synthetic.sandbox import SandboxDepthModel, default_weights_path
from tokenadapt_lab.augment import AugmentConfig
from tokenadapt_lab.sandbox_train import PRECISIONS, RECIPES, SHIPPED_RECIPE, TARGETS, ResumeError, train_sandbox


def hold_out(families: tuple[str, ...], held_out: list[str], parser: argparse.ArgumentParser) -> tuple[str, ...]:
    """``families`` without ``held_out``: the training side of a leave-one-family-out split of the recipe's world.

    Every held-out name must be one of ``families`` (holding out a family the recipe never trains on would change
    nothing), and at least one family must be left to train on.
    """
    try:
        families_except(held_out)  # unknown names: the registry's message, naming them
    except ValueError as err:
        parser.error(f"--hold-out: {err}")
    absent = [f for f in held_out if f not in families]
    if absent:
        parser.error(f"--hold-out {' '.join(absent)}: not among the families this run trains on ({' '.join(families)}); "
                     "hold out one of those, or name the families with --families")
    left = tuple(f for f in families if f not in held_out)
    if not left:
        parser.error(f"--hold-out {' '.join(held_out)} leaves no family to train on; hold out fewer")
    return left


def main(argv: list[str] | None = None) -> int:
    recipe = argparse.ArgumentParser(add_help=False)
    recipe.add_argument("--recipe", choices=tuple(RECIPES), default=SHIPPED_RECIPE,
                        help="the named recipe the other flags change (default %(default)s: the shipped weights')")
    defaults = RECIPES[recipe.parse_known_args(argv)[0].recipe]  # the other flags' defaults are this recipe's
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                                     parents=[recipe])
    parser.add_argument("--steps", type=int, default=defaults.steps, help="optimizer steps (default %(default)s)")
    parser.add_argument("--train-images", type=int, default=defaults.train_images, help="renders in the fixed training set")
    parser.add_argument("--batch-size", type=int, default=defaults.batch_size)
    parser.add_argument("--lr", type=float, default=defaults.lr, help="AdamW peak learning rate (default %(default)s)")
    parser.add_argument("--warmup", type=int, default=defaults.warmup,
                        help="linear warm-up steps before the cosine decay (default %(default)s)")
    parser.add_argument("--seed", type=int, default=defaults.seed)
    parser.add_argument("--families", nargs="+", default=None,
                        help="scene families to train on (default: the recipe's; 'first': room street); 'all' for every "
                             "registered family")
    parser.add_argument("--hold-out", nargs="+", default=None, metavar="FAMILY",
                        help="train on the recipe's families (or --families) but these (leave-one-family-out)")
    parser.add_argument("--fov-range", type=float, nargs=2, default=defaults.pinhole_fov_range, metavar=("LOW", "HIGH"),
                        help="pinhole horizontal FOV range in degrees (default %(default)s)")
    parser.add_argument("--embed-dim", type=int, default=None, help="ViT width (default: the recipe's)")
    parser.add_argument("--depth", type=int, default=None, help="ViT blocks (default: the recipe's)")
    parser.add_argument("--heads", type=int, default=None, help="attention heads")
    parser.add_argument("--patch-size", type=int, default=None,
                        help="ViT patch side in pixels (default: the recipe's; 'first': 8, an 8x8 token grid at 64 px)")
    parser.add_argument("--features", type=int, default=None, help="DPT decoder width (default: the recipe's)")
    parser.add_argument("--stem", choices=("patch", "conv", "hybrid"), default=None,
                        help="patch projection (ViT, the 'first' recipe's), a convolutional stem that also feeds the "
                             "decoder's finest stage, or 'hybrid': a convolutional encoder at strides 1, 2, 4 whose maps "
                             "feed the decoder stages of those strides (DPT-Hybrid with U-Net skips; patch size 8)")
    parser.add_argument("--stem-widths", type=int, nargs="+", default=None, metavar="W",
                        help="--stem hybrid: channels of its stages at strides 1, 2, 4 (default: 24 48 96), and 8 with "
                             "--patch-size 16")
    parser.add_argument("--stem-stride", type=int, choices=(1, 2), default=None,
                        help="--stem hybrid --decoder unet: stride of the encoder's first stage; 2 has no full-resolution "
                             "stage (--stem-widths then name the stride-2, 4 ... stages; with --patch-size 16, three) and "
                             "upsamples the stride-2 prediction, as DPT's head does (patch 16: 1.45x fewer FLOPs per step, "
                             "benchmarks/train_precision.py)")
    parser.add_argument("--decoder", choices=("dpt", "unet"), default=None,
                        help="DPT's fusion decoder (the 'first' recipe's), or 'unet': with --stem hybrid, a U-Net up path "
                             "over the encoder's stride-4, -2, -1 maps (TransUNet's layout)")
    parser.add_argument("--no-pos-embed", action="store_true",
                        help="no learned position embedding (--stem conv or hybrid: position comes from the stem's padding)")
    parser.add_argument("--augment", action="store_true",
                        help="photometric jitter (exposure, contrast, gamma, white balance, channel order, gray, blur, "
                             "noise) and zoom crops, tokenadapt_lab.augment.AugmentConfig()")
    parser.add_argument("--precision", choices=PRECISIONS, default=defaults.precision,
                        help="bf16: the forward pass under bfloat16 autocast, about 1.5x faster on a CPU with "
                             "AVX512-BF16 and on GPUs (default %(default)s)")
    parser.add_argument("--target", choices=tuple(TARGETS), default=defaults.target,
                        help="what the predicted disparity inverts: z-depth (the foundation models' output, default) or "
                             "raydist (what zero_shot.py compares; a lab model the recipe's z-depth teachers do not take)")
    parser.add_argument("--snapshot-every", type=int, default=0, metavar="STEPS",
                        help="also write the model every STEPS steps, beside --out as NAME.stepN.safetensors (default: never)")
    parser.add_argument("--resume", action="store_true",
                        help="go on from OUT's checkpoint (NAME.resume.safetensors, written at every snapshot) exactly as "
                             "if the run had never stopped; without one, start at step 0")
    parser.add_argument("--device", default="cpu", help="train there, e.g. cuda (default %(default)s)")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch CPU threads (default 1: a second thread is slower when the machine is shared)")
    parser.add_argument("--out", type=Path, default=default_weights_path(), help="weights file (default %(default)s)")
    args = parser.parse_args(argv)
    if args.patch_size is not None and (args.patch_size < 1 or defaults.model.img_size % args.patch_size):
        parser.error(f"--patch-size {args.patch_size}; expected a divisor of the {defaults.model.img_size}-pixel "
                     "training images (e.g. 4 or 8)")
    if args.stem == "hybrid" and (args.patch_size or defaults.model.patch_size) not in (
            (8, 16) if (args.decoder or defaults.model.decoder) == "unet" else (8,)):
        parser.error(f"--stem hybrid with --patch-size {args.patch_size}; its encoder has stages at strides 1, 2 and 4 "
                     "before stride-8 tokens, so use --patch-size 8 (the default), or 16 with --decoder unet")
    for name in ("steps", "train_images", "batch_size", "threads"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} {getattr(args, name)}; expected a positive integer")
    if not args.lr > 0 or args.lr >= 1:
        parser.error(f"--lr {args.lr}; expected a learning rate in (0, 1), e.g. {defaults.lr}")
    if args.warmup < 0:
        parser.error(f"--warmup {args.warmup}; expected 0 or more steps (runs shorter than it only ramp up)")
    if args.snapshot_every < 0:
        parser.error(f"--snapshot-every {args.snapshot_every}; expected a positive number of steps (or 0: no snapshots)")

    try:
        device = torch.device(args.device)
        torch.empty(0, device=device)
    except (RuntimeError, AssertionError) as err:
        parser.error(f"--device {args.device}: {str(err).splitlines()[0]}; use cpu, or a device this machine has")
    torch.set_num_threads(args.threads)
    families = defaults.families
    if args.families:
        families = family_names() if args.families == ["all"] else tuple(args.families)
        unknown = [f for f in families if f not in family_names()]
        if unknown:
            parser.error(f"--families {' '.join(unknown)}: not scene families; use names from "
                         f"{' '.join(family_names())}, or 'all'")
    if args.hold_out:
        families = hold_out(families or DEFAULT_FAMILIES, args.hold_out, parser)
    model = defaults.model
    if args.embed_dim or args.depth or args.heads:
        depth = args.depth or model.depth
        model = dataclasses.replace(model, embed_dim=args.embed_dim or model.embed_dim, depth=depth,
                                    num_heads=args.heads or model.num_heads,
                                    taps=tuple(max(0, (i + 1) * depth // 4 - 1) for i in range(4)))
    if args.patch_size or args.features:
        model = dataclasses.replace(model, patch_size=args.patch_size or model.patch_size,
                                    features=args.features or model.features)
    if args.stem:
        model = dataclasses.replace(model, stem=args.stem)
    if args.decoder:
        if args.decoder == "unet" and model.stem != "hybrid":
            parser.error(f"--decoder unet with --stem {model.stem}; its up path concatenates the hybrid encoder's "
                         "maps, so add --stem hybrid")
        model = dataclasses.replace(model, decoder=args.decoder)
    if args.no_pos_embed:
        model = dataclasses.replace(model, pos_embed=False)
    if args.stem_widths:
        if model.stem != "hybrid":
            parser.error(f"--stem-widths {' '.join(map(str, args.stem_widths))} with --stem {model.stem}; the widths "
                         "are the hybrid encoder's, so add --stem hybrid")
        model = dataclasses.replace(model, stem_widths=tuple(args.stem_widths))
    if args.stem_stride:
        model = dataclasses.replace(model, stem_stride=args.stem_stride)
    try:
        SandboxDepthModel(model)  # the model's own check of the architecture, before anything is rendered
    except ValueError as err:
        flag = f"--stem-widths {' '.join(map(str, args.stem_widths))}: " if args.stem_widths else ""
        parser.error(f"{flag}{err}")
    cfg = dataclasses.replace(defaults, steps=args.steps, train_images=args.train_images,
                              batch_size=args.batch_size, lr=args.lr, warmup=args.warmup, seed=args.seed, families=families,
                              pinhole_fov_range=tuple(args.fov_range), model=model,
                              augment=AugmentConfig() if args.augment else defaults.augment, precision=args.precision, target=args.target)
    t0 = time.time()
    try:
        _, summary = train_sandbox(cfg, log=lambda msg: print(msg, flush=True), out=args.out, device=device,
                                     snapshot_every=args.snapshot_every, resume=args.resume)
    except ResumeError as err:  # raised before anything renders
        parser.error(f"--resume: {err}")
    except FileExistsError as err:  # the run's renders file is taken by another file: raised before rendering
        parser.error(f"--snapshot-every: {err}")
    print(f"done after {time.time() - t0:.0f} s; final loss {summary['final_loss']:.4f}, held-out AbsRel {summary['val_abs_rel']:.3f}, "
          f"delta1 {summary['val_delta1']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
