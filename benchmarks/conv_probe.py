"""The convolutional probe beside the sandbox: the same renders, recipe, steps and parameters, no transformer.

    python benchmarks/conv_probe.py --hold-out terrain --fov-range 40 100 --steps 2000 --train-images 6000 \\
        --json runs/conv_probe.json

It trains ``tokenadapt_lab.probes.ConvUNetProbe`` (a U-Net of about 2.8 M parameters) with the sandbox's own
optimisation (``tokenadapt_lab.sandbox_train.fit``) on exactly the renders ``scripts/train_sandbox.py`` renders
for the same flags, then scores it as ``benchmarks/zero_shot.py`` does: on ``--n`` pinhole renders of every
family (the held-out one never seen) and on its own training renders (``zero_shot.py --training-set``), as
ratios to the two image-independent priors fitted on the truth. Side by side with a sandbox trained by the same
flags, it separates what the ViT costs from what the world and the step budget allow.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import torch
from zero_shot import CREDIBLE, MAX_DEPTH, TEST_FOV, TEST_SEED, score_family, training_renders


def main(argv: list[str] | None = None) -> int:
    from tokenadapt.synthetic import families_except
    from tokenadapt.synthetic.scenes import FAMILIES
    from tokenadapt_lab.probes import ConvUNetProbe
    from tokenadapt_lab.sandbox_train import PRECISIONS, SandboxTrainConfig

    defaults = SandboxTrainConfig()
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--hold-out", nargs="+", required=True, metavar="FAMILY", help="families not trained on")
    parser.add_argument("--fov-range", type=float, nargs=2, default=defaults.pinhole_fov_range, metavar=("LOW", "HIGH"))
    parser.add_argument("--steps", type=int, default=defaults.steps)
    parser.add_argument("--train-images", type=int, default=defaults.train_images)
    parser.add_argument("--seed", type=int, default=defaults.seed)
    parser.add_argument("--widths", type=int, nargs="+", default=[24, 48, 96, 192, 192],
                        help="U-Net channels per level, finest first (default %(default)s: 2.76 M parameters)")
    parser.add_argument("--n", type=int, default=128, help="test and training renders scored per family (default %(default)s)")
    parser.add_argument("--precision", choices=PRECISIONS, default=defaults.precision,
                        help="bf16: the forward pass under bfloat16 autocast (default %(default)s)")
    parser.add_argument("--snapshot-every", type=int, default=0, metavar="STEPS",
                        help="also score the probe every STEPS steps, mid-schedule (default: only at the end)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", default=None, help="also write every number to this JSON file")
    args = parser.parse_args(argv)
    unknown = [f for f in args.hold_out if f not in FAMILIES]
    if unknown:
        parser.error(f"--hold-out {unknown} are not scene families; use names from {sorted(FAMILIES)}")
    for name in ("steps", "train_images", "n"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} {getattr(args, name)}; expected a positive integer")
    if args.snapshot_every < 0:
        parser.error(f"--snapshot-every {args.snapshot_every}; expected a positive number of steps (or 0: only at the end)")
    try:
        ConvUNetProbe(tuple(args.widths))  # its own check of the widths, before anything is rendered
    except ValueError as err:
        parser.error(f"--widths {args.widths}: {err}")
    torch.set_num_threads(args.threads)
    print(run(args, defaults, families_except(args.hold_out)))
    return 0


def run(args: argparse.Namespace, defaults, families: tuple[str, ...]) -> str:
    from tokenadapt.fisheye import Pinhole
    from tokenadapt.synthetic.scenes import FAMILIES
    from tokenadapt_lab.probes import ConvUNetProbe
    from tokenadapt_lab.sandbox_train import fit, training_set

    cfg = dataclasses.replace(defaults, steps=args.steps, train_images=args.train_images, seed=args.seed,
                              families=families, pinhole_fov_range=tuple(args.fov_range), precision=args.precision)
    t0 = time.time()
    torch.manual_seed(cfg.seed)  # as train_sandbox: rendering leaves the global generator alone
    train_set = training_set(cfg)
    train, val = train_set.stack(), training_set(cfg, "val").stack()
    camera = Pinhole.from_fov(TEST_FOV, cfg.image_size, cfg.image_size)

    def score(model: torch.nn.Module) -> dict[str, dict]:
        rows: dict[str, dict] = {}
        for family in FAMILIES:
            rows[family] = {"held_out": family not in families,
                            "zero_shot": score_family(model, family, camera, args.n, TEST_SEED, MAX_DEPTH)}
            if family in families:
                rows[family]["training set"] = score_family(model, family, None, args.n, TEST_SEED, MAX_DEPTH,
                                                            renders=training_renders(train_set, family, args.n))
        return rows

    snapshots: dict[int, dict] = {}

    def snapshot(step: int, model: torch.nn.Module) -> None:
        snapshots[step] = score(model)
        print(table(snapshots[step], time.time() - t0, step), flush=True)

    model = ConvUNetProbe(tuple(args.widths))
    fit(model, train, val, cfg, log=lambda msg: print(msg, flush=True), snapshot_every=args.snapshot_every,
        snapshot=snapshot)
    model.eval()
    seconds = time.time() - t0
    rows = score(model)
    if args.json:
        from tokenadapt.recipe.files import save_text

        save_text(args.json, json.dumps({"argv": sys.argv[1:], "train_seconds": seconds,
                                         "load_average": os.getloadavg()[0], "recipe": cfg.to_dict(),
                                         "widths": args.widths, "results": rows,
                                         "snapshots": {str(k): v for k, v in snapshots.items()}}, indent=1))
    return table(rows, seconds)


def table(rows: dict[str, dict], seconds: float, step: int | None = None) -> str:
    """Markdown: per family, model / prior (a) and / prior (b) on unseen renders and on its training renders."""
    def ratios(r: dict | None) -> str:
        if r is None:
            return "-"
        m = r["model"]["abs_rel"]
        return f"{m:.3f}: {m / r['ramp']['abs_rel']:.2f} / {m / r['mean map']['abs_rel']:.2f}"

    when = f"after {step} steps (mid-schedule), {seconds:.0f} s" if step is not None else f"trained in {seconds:.0f} s"
    lines = [f"conv probe, {when}; AbsRel: model / (a), model / (b) (credible <= {CREDIBLE})", "",
             f"| family | held out | pinhole {TEST_FOV:g}°, unseen scenes | its own training renders |", "|---|---|---|---|"]
    for family, r in rows.items():
        lines.append(f"| {family} | {'yes' if r['held_out'] else 'no'} | {ratios(r['zero_shot'])} | "
                     f"{ratios(r.get('training set'))} |")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
