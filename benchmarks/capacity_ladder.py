"""The capacity ladder (issue 10, item 3) on the sandbox: oracle rows, recipe rows, rectify rows.

    python benchmarks/capacity_ladder.py --out runs/ladder.json                 # every row, seed 0
    python benchmarks/capacity_ladder.py --rows base "oracle: tokens m=8" --steps 100
    python benchmarks/capacity_ladder.py --weights runs/all8.safetensors --families room street --seeds 0 1 2

Rows are defined in ``tokenadapt_lab.ladder`` (same data, batches and step budget for all). Results
go to ``--out`` after every row (re-running skips rows already there, so a killed run resumes), and
the table is printed: AbsRel by the library's protocol (ray distance, scale-and-shift in inverse ray
distance), the share of the base model's fisheye gap each row closes, perspective AbsRel with the
adapter off, and AbsRel by angle from the axis on the widest lens.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
from dataclasses import replace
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
from tokenadapt.synthetic import load_sandbox_model
from tokenadapt_lab.ladder import ROWS, LadderConfig, gap_closed, make_sets, run_row


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    defaults = LadderConfig()
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rows", nargs="+", default=ROWS, help="rows to run (default: all)")
    p.add_argument("--weights", type=Path, default=None, help="sandbox weights (default: the shipped model)")
    p.add_argument("--families", nargs="+", default=list(defaults.families))
    p.add_argument("--lenses", type=float, nargs="+", default=list(defaults.lenses), help="equidistant test lenses")
    p.add_argument("--steps", type=int, default=defaults.steps)
    p.add_argument("--train-images", type=int, default=defaults.train_images)
    p.add_argument("--test-images", type=int, default=defaults.test_images)
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path, default=Path("runs/ladder.json"), help="results JSON (resumable)")
    p.add_argument("--merge", type=Path, nargs="*", default=[],
                   help="more results files (e.g. rows run in another process) to add to the printed table")
    p.add_argument("--table-only", action="store_true", help="print the table of --out and --merge; run nothing")
    return p.parse_args(argv)


def table(results: dict[str, dict], cfg: LadderConfig) -> str:
    """Markdown: mean ± std over seeds of AbsRel and gap closed per family and lens (the by-angle column: the mean);
    a row run on only some of the seeds says which."""
    seeds = sorted(results, key=int)
    lenses = [f"kb-{int(f)}" for f in cfg.lenses]
    cols = [f"{fam} {lens}" for fam in cfg.families for lens in lenses]
    head = ["row", "trained params", "off = base"] + [f"{c} AbsRel (gap closed)" for c in cols] + [
        f"{fam} persp. (off)" for fam in cfg.families] + [f"{cfg.families[0]} {lenses[-1]} by angle 0-30 / 30-60 / 60-90"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]

    def stat(values: list[float], pct: bool = False) -> str:
        values = [v for v in values if not math.isnan(v)]
        if not values:
            return "-"
        scale = 100 if pct else 1
        mean = statistics.fmean(values) * scale
        sd = statistics.stdev(values) * scale if len(values) > 1 else 0.0
        return f"{mean:.0f}%" + (f" ± {sd:.0f}" if len(values) > 1 else "") if pct else (
            f"{mean:.3f}" + (f" ± {sd:.3f}" if len(values) > 1 else ""))

    for row in dict.fromkeys(r for s in seeds for r in results[s]):  # every seed's rows, in the order run
        having = [s for s in seeds if row in results[s] and "base" in results[s]]
        runs = [results[s][row] for s in having]
        if not runs:
            continue
        name = row if len(having) == len(seeds) else f"{row}, seeds {' '.join(having)}"
        cells = [name, f"{runs[0]['trained_parameters']:,}", "yes" if runs[0]["switchable"] else "no"]
        for fam in cfg.families:
            for lens in lenses:
                ab = stat([r["tests"][f"{fam}/{lens}"]["abs_rel"] for r in runs])
                closed = stat([gap_closed(results[s], row, fam, lens) for s in having], pct=True)
                cells.append(f"{ab} ({closed})")
        cells += [stat([r["tests"][f"{fam}/perspective"]["abs_rel"] for r in runs]) for fam in cfg.families]
        widest = [r["tests"][f"{cfg.families[0]}/{lenses[-1]}"].get("bins", {}) for r in runs]
        cells.append(" / ".join(f"{statistics.fmean(b[band]['abs_rel'] for b in widest if band in b):.3f}"
                                if any(band in b for b in widest) else "-" for band in ("0-30", "30-60", "60-90")))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


HINT = "pass a results file capacity_ladder.py wrote (--out), or a committed benchmarks/RESULTS_ladder_*.json"


def read_results(path: Path, flag: str) -> tuple[dict[str, dict], bool]:
    """The seed -> row -> result map of a results file, and whether it is a committed one (its seeds under
    ``"seeds"``, beside what made them); a file of any other shape stops the script, naming it."""
    data = read_run(path, f"capacity_ladder: {flag}", HINT)
    committed = isinstance(data, dict) and "seeds" in data
    seeds = data["seeds"] if committed else data
    if not isinstance(seeds, dict) or not all(isinstance(rows, dict) and all(isinstance(r, dict) for r in rows.values())
                                              for rows in seeds.values()):
        raise SystemExit(f"capacity_ladder: {flag} {path} is not a map of seeds to rows; {HINT}")
    return seeds, committed


def merge(results: dict[str, dict], out: Path, extras: list[tuple[Path, dict[str, dict]]]) -> dict[str, dict]:
    """``results`` (the rows of ``out``) with the rows of ``extras`` they lack. A seed's row in two files must be the
    same result (timings aside); two different results under one name are refused, naming both files, and so are
    rows of two sandboxes (each row records its weights' SHA-256)."""
    merged = {seed: dict(rows) for seed, rows in results.items()}
    source = {(seed, row): out for seed, rows in results.items() for row in rows}
    for path, seeds in extras:
        for seed, rows in seeds.items():
            for row, result in rows.items():
                if row not in merged.setdefault(seed, {}):
                    merged[seed][row], source[seed, row] = result, path
                elif not same_numbers(_untimed(merged[seed][row]), _untimed(result)):
                    raise SystemExit(f"capacity_ladder: seed {seed} row {row!r} differs in {source[seed, row]} and "
                                     f"{path} (another sandbox, recipe or step budget?); merge files of one experiment")
    one_sandbox([(str(source[seed, row]), result) for seed, rows in merged.items() for row, result in rows.items()],
                "capacity_ladder:")
    return merged


def _untimed(result: dict) -> dict:
    return {k: v for k, v in result.items() if k != "seconds"}


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    unknown = [r for r in args.rows if r not in ROWS]
    if unknown:
        print(f"capacity_ladder: unknown rows {unknown}; known: {ROWS}", file=sys.stderr)
        return 2
    rows = ["base", *[r for r in args.rows if r != "base"]]  # gap closed needs the base row
    results, committed = read_results(args.out, "--out") if args.out.is_file() else ({}, False)
    if committed and not args.table_only:
        print(f"capacity_ladder: --out {args.out} is a committed results file; write new runs to another --out "
              "and add it with --merge", file=sys.stderr)
        return 2
    extras = [(path, read_results(path, "--merge")[0]) for path in args.merge]  # read before hours of rows
    merged = merge(results, args.out, extras)  # and refused now if they disagree with --out
    digest = base_model = None
    if not args.table_only:  # new rows join only rows of the same weights
        digest = (check_sandbox(recorded_sandbox(merged), args.weights, "capacity_ladder:", unrecorded_ok=False)
                  if any(merged.values()) else sandbox_sha256(args.weights))
        base_model = load_sandbox_model(args.weights)
        args.out.parent.mkdir(parents=True, exist_ok=True)
    for seed in [] if args.table_only else args.seeds:
        cfg = LadderConfig(families=tuple(args.families), lenses=tuple(args.lenses), steps=args.steps,
                           train_images=args.train_images, test_images=args.test_images, seed=seed)
        done = results.setdefault(str(seed), {})
        todo = [r for r in rows if r not in done]
        if not todo:
            continue
        sets = make_sets(cfg)
        for row in todo:
            torch.manual_seed(seed)
            done[row] = {**run_row(row, base_model, sets, cfg), SANDBOX_KEY: digest}
            save_text(args.out, json.dumps(results, indent=1, default=float))  # the resume file: never half-written
            print(f"seed {seed} {row}: {done[row]['seconds']:.0f} s", flush=True)
    cfg = replace(LadderConfig(), families=tuple(args.families), lenses=tuple(args.lenses))
    merged = merge(results, args.out, extras)
    recorded = recorded_sandbox(merged)
    print(f"sandbox: SHA-256 {recorded}" if recorded else "sandbox: not recorded (rows run before session 29)")
    print(table(merged, cfg))
    return 0


if __name__ == "__main__":
    sys.exit(main())
