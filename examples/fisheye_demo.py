"""The fisheye recipe end to end on the project's synthetic world (the README's first command).

1. renders perspective training images (rooms and streets) and loads the sandbox depth model
   (a 2.89M stride-16 hybrid ViT with a U-Net decoder, trained on 40-100 degree pinhole renders of every
   scene family only: ``RECIPES["zero-shot-9"]``; trained on first use if its weights are missing),
2. trains calibration tokens self-supervised on the perspective renders only (paper Eq. 3),
3. trains the full fine-tuning baseline with the same loss and data,
4. evaluates base / +tokens / rectify / fine-tune on held-out *ray-cast* fisheye renders of both
   families (never warps of perspective images) and on perspective renders, by the library's
   protocol: fisheye depth compared as ray distance, aligned by scale and shift in inverse ray
   distance, errors also by angle from the optical axis,
5. prints the tables, checks that tokens off equals the base model bit for bit, and writes a
   figure (input | ground truth | base | +tokens | error, and AbsRel by angle from the axis).

Run: python examples/fisheye_demo.py [--quick] [--out demo_out] [--weights SANDBOX.safetensors]

``--weights`` runs it on another sandbox (any file ``scripts/train_sandbox.py`` writes, e.g. one of
``--recipe first``, the 4.8M ViT + DPT shipped until session 14) instead of the shipped one.
"""

import argparse
import copy
import shutil
import time
from pathlib import Path

import torch

import tokenadapt as ta
from tokenadapt.synthetic.sandbox import default_weights_path, load_sandbox_model
from tokenadapt_lab import experiment as ex

VARIANTS = ("base", "tokens", "rectify", "finetune")


def ensure_sandbox(weights: Path | None = None):
    """The sandbox model at ``weights``, or the shipped one (trained by its recipe when it is missing: hours on a
    CPU core, resumable: a run stopped half-way goes on from its last snapshot when the demo runs again)."""
    if weights is not None:
        return load_sandbox_model(weights)
    if not default_weights_path().is_file():
        from tokenadapt_lab.sandbox_train import RECIPES, SHIPPED_RECIPE, train_sandbox

        recipe = RECIPES[SHIPPED_RECIPE]
        print(f"no sandbox weights found: training them once ({recipe.steps} steps of recipe {SHIPPED_RECIPE!r}, the "
              "slow part; stopped, it resumes from its last snapshot)")
        train_sandbox(recipe, snapshot_every=max(1, recipe.steps // 8), resume=True)
    return load_sandbox_model()


def table(results: dict, names: list[str]) -> str:
    lines = ["| test set | " + " | ".join(f"{v} AbsRel / δ1" for v in VARIANTS) + " |",
             "|---|" + "---|" * len(VARIANTS)]
    for name in names:
        cells = []
        for v in VARIANTS:
            m = results[v][name]
            cover = "" if m["covered"] > 0.999 else f" ({100 * m['covered']:.0f}% px)"
            cells.append(f"{m['abs_rel']:.3f} / {m['delta1']:.3f}{cover}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


BINS = ("0-30", "30-60", "60-90", ">90")


def angle_table(results: dict, names: list[str]) -> str:
    """AbsRel by angle from the optical axis (degrees) on the fisheye test sets."""
    lines = ["| test set | variant | " + " | ".join(BINS) + " |", "|---|---|" + "---|" * len(BINS)]
    for name in names:
        for v in VARIANTS:
            bins = results[v][name].get("bins", {})
            cells = [f"{bins[b]['abs_rel']:.3f}" if b in bins and bins[b].get("valid_pixels") else "-" for b in BINS]
            lines.append(f"| {name} | {v} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def figure(model, tests, out: Path, tokens_model, results: dict) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tokenadapt.recipe import compare

    names = [n for n in tests if tests[n].fisheye][:3]
    fig, axes = plt.subplots(len(names) + 1, 5, figsize=(10, 2.1 * (len(names) + 1)))
    for row, name in enumerate(names):
        test = tests[name]
        image = test.images[:1]
        with torch.no_grad():
            preds = [ex.sandbox_adapter(m)(image) for m in (model, tokens_model)]
        # Aligned like the metrics (scale and shift in inverse ray distance), shown as 1/r on the
        # ground truth's colour scale.
        runs = [compare(p, test.raydist[:1], test.valid[:1], output_kind="disparity", gt_kind="raydist",
                        camera=test.cameras[0], depth_cap=80.0) for p in preds]
        valid, gt = runs[0].valid[0], runs[0].gt[0]
        inv = [torch.where(valid, 1 / d.clamp_min(1e-3), torch.zeros_like(d)) for d in (gt, runs[0].depth[0], runs[1].depth[0])]
        err = torch.where(valid, (runs[1].depth[0] - gt).abs() / gt.clamp_min(1e-3), torch.zeros_like(gt))
        panels = [("input", image[0].permute(1, 2, 0), None), ("ground truth 1/r", inv[0], None),
                  ("base 1/r (aligned)", inv[1], None), ("+tokens 1/r (aligned)", inv[2], None),
                  ("+tokens AbsRel", err, (0.0, 0.5))]
        vmax = float(inv[0].max())
        for col, (title, img, limits) in enumerate(panels):
            ax = axes[row, col]
            if col == 0:
                ax.imshow(img.numpy())
            else:
                lo, hi = limits if limits else (0.0, vmax)
                ax.imshow(img.numpy(), cmap="magma", vmin=lo, vmax=hi)
            ax.set_axis_off()
            ax.set_title(f"{name}\n{title}" if col == 0 else title, fontsize=7)
    # Bottom row: AbsRel by angle from the axis, per fisheye test set and variant.
    for col, ax in enumerate(axes[-1]):
        if col >= len(names):
            ax.set_axis_off()
            continue
        for v in VARIANTS:
            bins = results[v][names[col]].get("bins", {})
            xs = [b for b in BINS if b in bins and bins[b].get("valid_pixels")]
            ax.plot(xs, [bins[b]["abs_rel"] for b in xs], marker="o", label=v)
        ax.set_title(f"{names[col]}: AbsRel by angle (deg)", fontsize=7)
        ax.tick_params(labelsize=6)
        if col == 0:
            ax.legend(fontsize=6)
    fig.tight_layout()
    path = out / "fisheye_demo.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="fewer images and steps (under 3 minutes)")
    parser.add_argument("--out", default="demo_out", help="folder for the figure and the token file")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--weights", type=Path, default=None,
                        help="sandbox weights to run on (a scripts/train_sandbox.py file; default: the shipped model)")
    args = parser.parse_args(argv)
    model = None
    if args.weights is not None:  # loaded (so validated) before anything is written or rendered
        try:
            model = ensure_sandbox(args.weights)
        except (OSError, ValueError) as err:
            parser.error(f"--weights {args.weights}: {err}")
    ta.keep_freed_memory()  # as the tokenadapt CLI does: CPU steps reuse freed memory (tokenadapt.runtime)
    started = time.perf_counter()
    torch.manual_seed(args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for previous in ("tokens", "finetune"):  # this demo's own runs from an earlier call: start afresh
        if (out / previous / "checkpoint.pt").is_file():
            shutil.rmtree(out / previous)

    cfg = ex.ExperimentConfig(seed=args.seed)
    if args.quick:
        cfg = ex.ExperimentConfig(seed=args.seed, train_images=128, test_images=12, steps=60, batch_size=16)
    if model is None:
        model = ensure_sandbox()
    print(f"sandbox model: {sum(p.numel() for p in model.parameters()):,} parameters; tokens: "
          f"{len(model.blocks)} blocks x {cfg.m} x {model.embed_dim} = {len(model.blocks) * cfg.m * model.embed_dim:,} "
          f"({100 * ex.parameter_share(model, cfg):.3f}% of the model)")
    print(f"rendering {cfg.train_images} perspective training images and the test sets ...")
    train_set = ex.make_train_set(cfg)
    tests = ex.make_test_sets(cfg, kinds=["perspective", "kb-paper", "kb-120", "unified-150"])

    results = {}
    for variant in VARIANTS:
        print(f"variant {variant} ...")
        results[variant] = ex.run_variant(variant, model, train_set, tests, cfg, out_dir=out, progress=variant in ("tokens", "finetune"))
    print()
    print("AbsRel / δ1: fisheye sets compare ray distance (scale and shift fitted in inverse ray distance),")
    print("perspective sets z-depth; rectify scores the pixels its pinhole view covers")
    print(table(results, list(tests)))
    print()
    print("AbsRel by angle from the optical axis (degrees):")
    print(angle_table(results, [n for n in tests if tests[n].fisheye]))

    # Backward compatibility: with the tokens off, the patched model is the base model bit for bit.
    patched = ex.sandbox_adapter(copy.deepcopy(model))
    tokens = ta.load_calibration_tokens(patched.model, out / "tokens" / "tokens.safetensors")
    images = tests["room/perspective"].images
    with torch.no_grad():
        base_out = ex.sandbox_adapter(model)(images)
        with tokens.disabled():
            off_out = patched(images)
    print(f"\nperspective check: tokens off equals the base model bit for bit: {torch.equal(base_out, off_out)}")
    path = figure(model, tests, out, patched.model, results)
    print(f"figure: {path}; token file: {out / 'tokens' / 'tokens.safetensors'}")
    print(f"done in {time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()
