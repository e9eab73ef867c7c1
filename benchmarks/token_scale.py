"""Token power against model scale (issue 10, item 4): the share of the fisheye gap each row closes, per sandbox size.

    python benchmarks/token_scale.py \\
        --run runs/ladder_w192.json runs/w192.safetensors --run runs/ladder_w256.json runs/w256.safetensors \\
        --plot benchmarks/token_scale.png

Each ``--run`` is a capacity-ladder results file (``benchmarks/capacity_ladder.py --out``) and the
sandbox weights it was run on (for the parameter count). Prints one Markdown table (sizes as rows,
the ladder's rows as columns: share of the base model's gap closed on each family and lens, mean ±
std over the seeds in the file) and, with ``--plot``, draws the share against parameters.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
from pathlib import Path

from tokenadapt.synthetic import load_sandbox_model
from tokenadapt_lab.ladder import gap_closed

ROWS = ("oracle: tokens m=8", "recipe (paper)", "oracle: decoder LoRA r=4 (switchable)")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", nargs=2, action="append", default=[], metavar=("LADDER_JSON", "WEIGHTS"))
    p.add_argument("--recorded", nargs=2, action="append", default=[], metavar=("RESULTS_JSON", "SIZE"),
                   help="a size recorded in a results file (benchmarks/RESULTS_scale.json, or a session's "
                        "RESULTS_ladder_s7.json 'scale'; its key, e.g. 22.7M, is the parameter count)")
    p.add_argument("--rows", nargs="+", default=list(ROWS), help="ladder rows to compare (default %(default)s)")
    p.add_argument("--families", nargs="+", default=["room", "street"])
    p.add_argument("--lenses", nargs="+", default=["kb-120", "kb-160"])
    p.add_argument("--plot", type=Path, default=None, help="write the plot (PNG) here")
    return p.parse_args(argv)


def summarize(runs: list[tuple[str, str]], rows: list[str], families: list[str], lenses: list[str],
              recorded: list[tuple[str, str]] = ()) -> list[dict]:
    """One record per sandbox: its parameter count, base gaps and every row's share closed (per seed).

    `runs` are ``(ladder JSON, weights)``; `recorded` are ``(results JSON, size key)`` of earlier sessions.
    """
    found = [(path, weights, json.loads(Path(path).read_text()), None) for path, weights in runs]
    for path, key in recorded:
        entry = _sizes(path)[key]
        found.append((f"{path}[{key}]", entry["weights"], entry["ladder"], round(float(key.rstrip("M")) * 1e6)))
    records = []
    for ladder_path, weights, results, params in found:
        if params is None:
            params = sum(p.numel() for p in load_sandbox_model(weights).parameters())
        rec: dict = {"ladder": ladder_path, "weights": weights, "parameters": params, "seeds": sorted(results), "rows": {}}
        first = results[sorted(results)[0]]
        rec["base"] = {f"{f}/{lens}": first["base"]["tests"][f"{f}/{lens}"]["abs_rel"] for f in families for lens in lenses}
        rec["perspective"] = {f: first["base"]["tests"][f"{f}/perspective"]["abs_rel"] for f in families}
        for row in rows:
            rec["rows"][row] = {f"{f}/{lens}": [gap_closed(seed, row, f, lens) for seed in results.values()
                                                if row in seed and "base" in seed]
                                for f in families for lens in lenses}
        records.append(rec)
    return sorted(records, key=lambda r: r["parameters"])


def _sizes(path: str) -> dict:
    """The sizes a results file records: RESULTS_scale.json's top level, or a session file's ``"scale"``."""
    data = json.loads(Path(path).read_text())
    return data.get("scale", data)


def _stat(values: list[float]) -> str:
    values = [v for v in values if math.isfinite(v)]
    if not values:
        return "-"
    text = f"{100 * statistics.fmean(values):.0f}%"
    return text + (f" ± {100 * statistics.stdev(values):.0f}" if len(values) > 1 else "")


def table(records: list[dict], rows: list[str], families: list[str], lenses: list[str]) -> str:
    cols = [f"{f} {lens}" for f in families for lens in lenses]
    head = ["sandbox params", "seeds", *[f"base AbsRel {c} (persp.)" for c in cols],
            *[f"{row}: {c}" for row in rows for c in cols]]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for rec in records:
        cells = [f"{rec['parameters'] / 1e6:.1f}M", str(len(rec["seeds"]))]
        cells += [f"{rec['base'][f'{f}/{lens}']:.3f} ({rec['perspective'][f]:.3f})" for f in families for lens in lenses]
        cells += [_stat(rec["rows"][row][f"{f}/{lens}"]) for row in rows for f in families for lens in lenses]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot(records: list[dict], rows: list[str], families: list[str], lenses: list[str], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # one y axis per family: a family whose gap is tiny swings by hundreds of percent and would flatten the others
    fig, axes = plt.subplots(1, len(families), figsize=(5 * len(families), 3.8), squeeze=False)
    x = [rec["parameters"] / 1e6 for rec in records]
    for ax, family in zip(axes[0], families):
        for row in rows:
            for lens, style in zip(lenses, ("-o", "--s", ":^")):
                shares = [[s * 100 for s in rec["rows"][row][f"{family}/{lens}"] if math.isfinite(s)] for rec in records]
                ys = [statistics.fmean(v) if v else float("nan") for v in shares]
                err = [statistics.stdev(v) if len(v) > 1 else 0.0 for v in shares]  # over seeds
                ax.errorbar(x, ys, yerr=err, fmt=style, capsize=3, label=f"{row}, {lens}")
        ax.axhline(0, color="grey", lw=0.8)
        ax.axhline(50, color="grey", lw=0.8, ls=":")
        ax.set_xscale("log")
        ax.set_xlabel("sandbox parameters (M)")
        ax.set_title(f"{family}: share of the fisheye gap closed")
    axes[0][0].set_ylabel("% of the base model's gap closed")
    axes[0][-1].legend(fontsize=7, loc="best")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    missing = [p for run in args.run for p in run if not Path(p).is_file()]
    missing += [path for path, _ in args.recorded if not Path(path).is_file()]
    if missing:
        print(f"token_scale: no such file {missing[0]!r}; pass a ladder results JSON and the weights it ran on", file=sys.stderr)
        return 2
    if not args.run and not args.recorded:
        print("token_scale: give at least one --run LADDER_JSON WEIGHTS or --recorded RESULTS_JSON SIZE", file=sys.stderr)
        return 2
    for path, key in args.recorded:
        keys = list(_sizes(path))
        if key not in keys:
            print(f"token_scale: {path} records the sizes {keys}, not {key!r}", file=sys.stderr)
            return 2
    records = summarize(args.run, args.rows, args.families, args.lenses, args.recorded)
    print(table(records, args.rows, args.families, args.lenses))
    if args.plot:
        plot(records, args.rows, args.families, args.lenses, args.plot)
        print(f"\nwrote {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
