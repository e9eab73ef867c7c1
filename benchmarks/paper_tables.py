"""The paper's tables in miniature, on the synthetic world, with several seeds (mean ± std).

Every variant trains on perspective renders only and is tested on held-out ray-cast renders:

- Table 1: base vs +tokens on rooms (indoor) and streets (outdoor), one token set for both;
- Table 2: full fine-tuning vs tokens, on fisheye and on perspective renders;
- Table 4: single token + L1 -> + log-L1 -> + layer-wise;
- supplement: loss in the fisheye frame, the same token added at every layer, supervised with
  ground truth;
- generalization: tokens trained on Kannala-Brandt warps tested on unified (Mei) renders and on
  equidistant lenses wider than anything in training.

Writes a Markdown report (default ``benchmarks/RESULTS_paper.md``) and the raw numbers as JSON.

Metrics follow the library's protocol (`tokenadapt.recipe.score_batch`): fisheye sets compare ray
distance, aligned by scale and shift in inverse ray distance, and are also binned by angle from the
axis; perspective sets compare z-depth. The old whole-frame z-disparity protocol (unsound past
~120°, issue 10) stays as a labelled "legacy" column of Table 1 only.

Run: python benchmarks/paper_tables.py [--seeds 0 1 2] [--steps 300] [--weights W] [--out benchmarks/RESULTS_paper.md]
(results are written after every variant; re-running with the same --out skips variants already there).
A seed's variants split over several processes, each with its own --out, combine with
``--merge a.json b.json --report-only --out benchmarks/RESULTS_paper.md``.
"""

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

import torch
from result_files import (
    SANDBOX_KEY,
    check_sandbox,
    one_sandbox,
    read_run,
    recorded_sandbox,
    same_numbers,
    sandbox_sha256,
)

from tokenadapt.recipe.files import save_text
from tokenadapt.synthetic.sandbox import load_sandbox_model
from tokenadapt_lab import experiment as ex

# name -> (run_variant variant, TrainConfig overrides)
VARIANTS = {
    "base": ("base", {}),
    "tokens": ("tokens", {}),  # layer-wise + log-L1: the paper's method
    "finetune": ("finetune", {}),
    "rectify": ("rectify", {}),
    "single+l1": ("tokens", {"mode": "single", "loss": "l1"}),
    "single+logl1": ("tokens", {"mode": "single"}),
    "fisheye-frame": ("tokens", {"loss_frame": "fisheye"}),
    "shared": ("tokens", {"mode": "shared"}),
    "supervised": ("tokens", {"supervised": True}),
    # Knobs the paper does not study (when do tokens earn their keep?):
    "tokens-fov-sampler": ("tokens", {"camera_kind": "fov", "fov_range": (100.0, 140.0)}),
    "tokens-lr1e-2": ("tokens", {"lr": 1e-2}),
    "tokens-m32": ("tokens", {"m": 32}),
    # The decoder adapter of issue 17, trained by the same self-supervised recipe:
    "decoder-lora": ("tokens", {"adapt": "decoder", "decoder_kind": "lora"}),
    "tokens+decoder-lora": ("tokens", {"adapt": "tokens+decoder", "decoder_kind": "lora"}),
}
# the variants every report needs (the knobs' section is printed when a run has them)
REPORTED = ["base", "tokens", "finetune", "rectify", "single+l1", "single+logl1", "fisheye-frame", "shared", "supervised"]
KNOBS = ["tokens-fov-sampler", "tokens-lr1e-2", "tokens-m32", "decoder-lora", "tokens+decoder-lora"]
FISHEYE = ["kb-paper", "kb-120", "kb-160", "unified-150"]


def fmt(values: list[float]) -> str:
    if not all(math.isfinite(v) for v in values):
        return "n/a"  # e.g. no fisheye gap to close (base on fisheye no worse than on perspective)
    mean = statistics.fmean(values)
    std = statistics.stdev(values) if len(values) > 1 else 0.0
    return f"{mean:.3f} ± {std:.3f}"


def cell(raw: dict, variant: str, test: str, metric: str) -> str:
    return fmt([seed_result[variant][test][metric] for seed_result in raw.values()])


def binned(raw: dict, variant: str, test: str) -> str:
    """Mean AbsRel over seeds per angle bin, "a / b / c / d"."""
    out = []
    for b in ("0-30", "30-60", "60-90", ">90"):
        values = [r[variant][test].get("bins", {}).get(b, {}).get("abs_rel", float("nan")) for r in raw.values()]
        values = [v for v in values if math.isfinite(v)]
        out.append(f"{statistics.fmean(values):.3f}" if values else "-")
    return " / ".join(out)


def gap_closed(raw: dict, variant: str, family: str, kind: str) -> str:
    """Share of the fisheye gap (AbsRel fisheye - AbsRel perspective) that a variant closes."""
    shares = []
    for r in raw.values():
        persp = r["base"][f"{family}/perspective"]["abs_rel"]
        base = r["base"][f"{family}/{kind}"]["abs_rel"]
        var = r[variant][f"{family}/{kind}"]["abs_rel"]
        shares.append(100 * (base - var) / (base - persp) if base > persp else float("nan"))
    text = fmt(shares)
    return text if text == "n/a" else text + " %"


def merge_runs(paths) -> dict[str, dict]:
    """The rows of several runs' JSON files as one ``{seed: {variant: row}}``; later files add what earlier lack.

    A seed and variant found in two files must hold the same numbers: two different rows under one name
    mean two different runs, and keeping either silently would report a table no single command made; so do rows
    of two different sandboxes (each row records its weights' SHA-256), whatever their names.
    """
    merged: dict[str, dict] = {}
    origin: dict[tuple[str, str], str] = {}
    hint = "pass the JSON an earlier run wrote beside its --out report"
    for path in map(Path, paths):
        raw = read_run(path, "paper_tables:", hint)
        if not isinstance(raw, dict) or not all(isinstance(rows, dict) for rows in raw.values()):
            raise SystemExit(f"paper_tables: {path} is not a paper_tables result (expected "
                             f"{{seed: {{variant: row}}}}); {hint}")
        for seed, rows in raw.items():
            done = merged.setdefault(seed, {})
            for variant, row in rows.items():
                if variant not in done:
                    done[variant], origin[seed, variant] = row, str(path)
                elif not same_numbers(done[variant], row):
                    raise SystemExit(f"paper_tables: seed {seed} variant {variant!r} differs between "
                                     f"{origin[seed, variant]} and {path}; merge runs of different variants, "
                                     "or drop one of the two files")
    one_sandbox([(origin[seed, v], row) for seed, rows in merged.items() for v, row in rows.items()], "paper_tables:")
    return merged


def sandbox_name(model) -> str:
    """What the tables ran on, e.g. ``2.89M sandbox (hybrid ViT, patch 16, U-Net decoder)``."""
    c = model.config
    stem = {"patch": "ViT", "conv": "ViT with a convolutional stem", "hybrid": "hybrid ViT"}[c.stem]
    decoder = {"dpt": "DPT decoder", "unet": "U-Net decoder"}[c.decoder]
    return f"{sum(p.numel() for p in model.parameters()) / 1e6:.2f}M sandbox ({stem}, patch {c.patch_size}, {decoder})"


def report(raw: dict, args, cfg, seconds: float, model, digest: str | None) -> str:
    seeds = list(raw)
    share = ex.parameter_share(model, cfg)
    duration = "" if math.isnan(seconds) else f"{seconds / 60:.0f} min. "
    cmd = (f"python benchmarks/paper_tables.py --seeds {' '.join(seeds)} --steps {cfg.steps} --test-images {cfg.test_images}"
           f" --train-images {cfg.train_images}" + (f" --weights {args.weights}" if args.weights else ""))
    if args.merge and args.report_only:  # runs made separately (e.g. one seed's variants in two processes)
        cmd = (f"python benchmarks/paper_tables.py --merge {' '.join(args.merge)} --report-only --out {args.out}` "
               f"combining runs of `{cmd}")
    elif args.merge:  # two invocations: the paper's variants, then the knobs merged into the same JSON
        cmd += f" --variants {' '.join(args.variants)} --merge {' '.join(args.merge)}` after the run without `--variants"
    lines = [
        "# Paper tables in miniature (synthetic world, sandbox model)",
        "",
        f"Command: `{cmd}` — {len(seeds)} seed{'s' if len(seeds) > 1 else ''}, mean ± std. Machine: 2-core CPU dev box (shared with other jobs), "
        f"{duration}{sandbox_name(model)}, weights `{args.weights or 'shipped'}` "
        f"({f'SHA-256 {digest[:12]}...' if digest else 'SHA-256 not recorded by this older run'}; {share * 100:.3f}% of its parameters are "
        f"tokens at m={cfg.m}); "
        f"{cfg.size}x{cfg.size} renders; {cfg.train_images} perspective training renders (source FOV "
        f"{cfg.source_fov}°); {cfg.test_images} held-out renders per family and camera; {cfg.steps} steps at batch "
        f"{cfg.batch_size}; tokens Adam lr {cfg.lr}, fine-tuning lr {cfg.finetune_lr}. Metrics: AbsRel / δ1 after "
        "per-image scale-and-shift alignment by the library's protocol (fisheye: ray distance, aligned in inverse "
        "ray distance; perspective: z-depth, aligned in disparity), cap "
        f"{cfg.depth_cap} m; `legacy` = the old whole-frame z-disparity protocol, kept for comparison only. Test cameras: `kb-paper` = Kannala-Brandt drawn like the training warps; "
        "`kb-120`/`kb-160` = equidistant 120°/160°; `unified-150` = Mei model, 150°. All test images are ray-cast.",
        "",
        "## Table 1: base vs +tokens (one token set for rooms and streets)",
        "",
        "| test set | base AbsRel | +tokens AbsRel | base RMSE | +tokens RMSE | base δ1 | +tokens δ1 | gap closed | "
        "legacy base AbsRel | legacy +tokens AbsRel |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for family in ("room", "street"):
        for kind in ["perspective"] + FISHEYE:
            t = f"{family}/{kind}"
            closed = gap_closed(raw, "tokens", family, kind) if kind != "perspective" else "(tokens off)"
            lines.append(f"| {t} | {cell(raw, 'base', t, 'abs_rel')} | {cell(raw, 'tokens', t, 'abs_rel')} | "
                         f"{cell(raw, 'base', t, 'rmse')} | {cell(raw, 'tokens', t, 'rmse')} | "
                         f"{cell(raw, 'base', t, 'delta1')} | {cell(raw, 'tokens', t, 'delta1')} | {closed} | "
                         f"{cell(raw, 'base', t, 'legacy_abs_rel')} | {cell(raw, 'tokens', t, 'legacy_abs_rel')} |")
    lines += ["", "By angle from the axis (AbsRel, 0-30° / 30-60° / 60-90° / >90°; \"-\" where a lens has no pixel there):", "",
              "| test set | base | +tokens | finetune |", "|---|---|---|---|"]
    for family in ("room", "street"):
        for kind in ("kb-160", "unified-150"):
            t = f"{family}/{kind}"
            lines.append(f"| {t} | " + " | ".join(binned(raw, v, t) for v in ("base", "tokens", "finetune")) + " |")
    lines += ["", "## Table 2: full fine-tuning vs tokens (and rectify)", "",
              "| test set | tokens AbsRel | finetune AbsRel | rectify AbsRel (px covered) | tokens gap closed | finetune gap closed |",
              "|---|---|---|---|---|---|"]
    for family in ("room", "street"):
        for kind in ["perspective", "kb-paper", "kb-160"]:
            t = f"{family}/{kind}"
            cover = fmt([r["rectify"][t]["covered"] for r in raw.values()])
            closed = [gap_closed(raw, v, family, kind) if kind != "perspective" else "—" for v in ("tokens", "finetune")]
            lines.append(f"| {t} | {cell(raw, 'tokens', t, 'abs_rel')} | {cell(raw, 'finetune', t, 'abs_rel')} | "
                         f"{cell(raw, 'rectify', t, 'abs_rel')} ({cover}) | {closed[0]} | {closed[1]} |")
    lines += ["", "## Table 4 and supplement: ablations (AbsRel; kb-paper is drawn like the training warps, kb-160 is wider)", "",
              "| variant | room/kb-paper | street/kb-paper | room/kb-160 | street/kb-160 |", "|---|---|---|---|---|"]
    for v in ["base", "single+l1", "single+logl1", "tokens", "fisheye-frame", "shared", "supervised"]:
        label = {"tokens": "layer-wise + log-L1 (paper)"}.get(v, v)
        lines.append(f"| {label} | " + " | ".join(cell(raw, v, f"{f}/{k}", "abs_rel") for k in ("kb-paper", "kb-160")
                                                   for f in ("room", "street")) + " |")
    lines += ["", "## Generalization: trained on Kannala-Brandt warps, tested on other lenses (AbsRel)", "",
              "| test set | base | +tokens | gap closed |", "|---|---|---|---|"]
    for family in ("room", "street"):
        for kind in ("kb-120", "kb-160", "unified-150"):
            t = f"{family}/{kind}"
            lines.append(f"| {t} | {cell(raw, 'base', t, 'abs_rel')} | {cell(raw, 'tokens', t, 'abs_rel')} | "
                         f"{gap_closed(raw, 'tokens', family, kind)} |")
    knobs = [k for k in KNOBS if all(k in r for r in raw.values())]
    if knobs:
        lines += ["", "## Knobs beyond the paper: share of the fisheye gap closed (AbsRel)", "",
                  "`tokens-fov-sampler`: training warps from the FOV sampler (equidistant-ish 100–140°) instead of the "
                  "paper's coefficients; `tokens-lr1e-2`: 10× the learning rate; `tokens-m32`: 32 tokens per block; "
                  "`decoder-lora`: a switchable LoRA r = 4 on the decoder instead of tokens (`--adapt decoder "
                  "--decoder-kind lora`); `tokens+decoder-lora`: both (`--adapt tokens+decoder`).", "",
                  "| test set | " + " | ".join(["tokens (paper)"] + knobs) + " |", "|---|" + "---|" * (len(knobs) + 1)]
        for family in ("room", "street"):
            for kind in FISHEYE:
                lines.append(f"| {family}/{kind} | " + " | ".join(gap_closed(raw, v, family, kind) for v in ["tokens"] + knobs) + " |")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--test-images", type=int, default=24)
    parser.add_argument("--train-images", type=int, default=512)
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--merge", nargs="+", default=None, metavar="JSON",
                        help="JSON files of earlier runs to combine and add these variants to (a seed's variants "
                             "may come from different files)")
    parser.add_argument("--out", default="benchmarks/RESULTS_paper.md")
    parser.add_argument("--weights", default=None, help="sandbox weights (default: the shipped model)")
    parser.add_argument("--report-only", action="store_true",
                        help="rewrite the report from the --out JSON and the --merge files, run nothing")
    args = parser.parse_args()
    json_path = Path(args.out).with_suffix(".json")
    merge = args.merge or []
    own = [json_path] if json_path.is_file() and json_path not in map(Path, merge) else []
    raw = merge_runs([*own, *merge])  # every file checked before anything runs; --out's own rows are kept
    if args.report_only:
        if not own and not merge:
            raise SystemExit(f"paper_tables: --report-only: no results at {json_path}; pass the --out of an "
                             "earlier run, or its JSON files with --merge")
        if merge:  # the combined rows become the report's JSON, as one run would have left them
            json_path.parent.mkdir(parents=True, exist_ok=True)
            save_text(json_path, json.dumps(raw, indent=1))
        incomplete = [seed for seed, rows in raw.items() if any(v not in rows for v in args.variants)]
        if incomplete:  # an interrupted run: report the seeds that have every variant
            print(f"paper_tables: seeds {incomplete} lack some of --variants; reporting the others", file=sys.stderr)
            raw = {seed: rows for seed, rows in raw.items() if seed not in incomplete}
        recorded = recorded_sandbox(raw)
        check_sandbox(recorded, args.weights, "paper_tables:", unrecorded_ok=True)
        cfg = ex.ExperimentConfig(steps=args.steps, test_images=args.test_images, train_images=args.train_images)
        save_text(args.out, report(raw, args, cfg, float("nan"), load_sandbox_model(args.weights), recorded))
        return

    # before hours of variants: new rows join only rows of the same weights
    digest = (check_sandbox(recorded_sandbox(raw), args.weights, "paper_tables:", unrecorded_ok=False) if raw
              else sandbox_sha256(args.weights))
    started = time.perf_counter()
    model = load_sandbox_model(args.weights)
    json_path.parent.mkdir(parents=True, exist_ok=True)
    for seed in args.seeds:
        if all(v in raw.get(str(seed), {}) for v in args.variants):
            continue  # resumed: this seed is complete (its renders are not made again)
        cfg = ex.ExperimentConfig(seed=seed, steps=args.steps, test_images=args.test_images, train_images=args.train_images)
        torch.manual_seed(seed)
        train_set = ex.make_train_set(cfg)
        tests = ex.make_test_sets(cfg, kinds=["perspective"] + FISHEYE)
        done = raw.setdefault(str(seed), {})
        for name in [v for v in args.variants if v not in done]:
            variant, overrides = VARIANTS[name]
            t0 = time.perf_counter()
            done[name] = {**ex.run_variant(variant, model, train_set, tests, cfg, **overrides), SANDBOX_KEY: digest}
            print(f"seed {seed} {name}: {time.perf_counter() - t0:.0f} s", flush=True)
            # json.dumps, not save_json: NaN stays NaN (save_json writes null). Atomic: an interruption mid-write
            # leaves the last whole file, so partial results survive it
            save_text(json_path, json.dumps(raw, indent=1))
    lacking = [v for v in REPORTED if any(v not in rows for rows in raw.values())]
    if lacking:  # one part of a run split over processes: its rows are saved, the report comes from --merge
        print(f"paper_tables: rows saved to {json_path}; no report, since it needs variants {lacking} as well: run them "
              f"into another --out and combine with --merge {json_path} OTHER.json --report-only --out REPORT.md",
              file=sys.stderr)
        return
    cfg = ex.ExperimentConfig(seed=0, steps=args.steps, test_images=args.test_images, train_images=args.train_images)
    text = report(raw, args, cfg, time.perf_counter() - started, model, digest)
    save_text(args.out, text)
    print(text)


if __name__ == "__main__":
    main()
