"""Leave-one-family-out: train a sandbox without each scene family, score it on the family it never saw.

    python benchmarks/lofo.py --out runs/lofo --jobs 2 -- --augment --fov-range 40 100 --steps 2000 \\
        --train-images 6000 --embed-dim 128 --depth 8 --heads 2
    python benchmarks/lofo.py --out runs/lofo --families terrain clutter --reference runs/all.safetensors -- ...

For each family F it trains ``scripts/train_sandbox.py --hold-out F --out OUT/lofo_F.safetensors``
plus the arguments after ``--`` (skipped when that file exists: the runs are cached, and a run
interrupted half-way leaves no file, because the trainer writes atomically; with
``--snapshot-every N --resume`` among them, such a run goes on from its last snapshot), ``--jobs`` of them
at a time with ``--threads`` threads each (default: the cores this process may use, shared out among the
jobs; the zero-shot recipe stepped in 0.45-0.50 s as one job on both threads of a 2-core AVX2 EPYC, session 15). Then it scores each model on renders of the family it never saw,
exactly as ``benchmarks/zero_shot.py`` does (ray-distance AbsRel / delta1 after alignment on
inverse ray distance, against the two image-independent priors fitted on the truth), and with
``--reference`` also a model that *did* train on F (the in-distribution reference: how much of
the prior's margin holding F out costs). A family passes the bar when the model is at or below
0.8x both priors; each ratio comes with its 95% bootstrap interval over the test images (resampled in pairs), to
show how clearly. The table goes to stdout and ``OUT/lofo.md``, every number to ``OUT/lofo.json``.

Hold-outs trained in different runs (one a session, on a 2-core box) make one table with

    python benchmarks/lofo.py --table-only benchmarks/RESULTS_lofo_s13.json benchmarks/RESULTS_lofo_s15.json ...

which trains and scores nothing: it reads the runs' ``lofo.json`` files, refuses two that score the same
family differently or by different test protocols (``--n``, ``--fov``, ``--fisheye``, ``--seed``,
``--max-depth``), and says how many families pass and which are not held out yet.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import IO

import torch
from result_files import read_run, same_numbers
from zero_shot import CREDIBLE, MAX_DEPTH, TEST_FOV, TEST_SEED, credible, ratio_interval, score_family

from tokenadapt.recipe.files import save_text
from tokenadapt.synthetic import DEFAULT_FAMILIES

REPO = Path(__file__).resolve().parents[1]
TRAINER = REPO / "scripts" / "train_sandbox.py"


def weights_for(out: Path, family: str) -> Path:
    return out / f"lofo_{family}.safetensors"


def usable_cores() -> int:
    """The cores this process may run on (its affinity where the OS says, else the machine's count)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def train_missing(families: list[str], out: Path, train_args: list[str], jobs: int, threads: int) -> dict[str, float]:
    """Train the hold-out models that ``out`` lacks, ``jobs`` at a time on ``threads`` threads each; wall seconds per
    family trained."""
    todo = [f for f in families if not weights_for(out, f).exists()]
    env = {**os.environ, "OMP_NUM_THREADS": str(threads),
           "PYTHONPATH": os.pathsep.join([str(REPO), str(REPO / "lab"), os.environ.get("PYTHONPATH", "")])}
    running: dict[str, tuple[subprocess.Popen, float, IO[str]]] = {}  # family -> (process, start, its log)
    seconds: dict[str, float] = {}
    while todo or running:
        while todo and len(running) < jobs:
            family = todo.pop(0)
            # appended: a run resumed with --resume keeps the log of the steps before it
            log = open(out / f"lofo_{family}.log", "a")  # noqa: SIM115 - closed when the process ends
            cmd = [sys.executable, str(TRAINER), "--hold-out", family, "--out", str(weights_for(out, family)),
                   "--threads", str(threads), *train_args]
            print(f"training without {family}: {' '.join(cmd[1:])}", flush=True)
            running[family] = (subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env), time.time(), log)
        time.sleep(1)
        for family, (proc, start, log) in list(running.items()):
            if proc.poll() is None:
                continue
            log.close()
            del running[family]
            if proc.returncode != 0:
                for other, _, _ in running.values():
                    other.terminate()
                tail = (out / f"lofo_{family}.log").read_text().splitlines()[-5:]
                raise SystemExit(f"training without {family} failed (exit {proc.returncode}); its log ends:\n"
                                 + "\n".join(tail))
            seconds[family] = time.time() - start
            print(f"trained without {family} in {seconds[family]:.0f} s", flush=True)
    return seconds


def score(families: list[str], out: Path, reference: Path | None, n: int, fov: float, fisheye: list[float],
          seed: int, max_depth: float) -> dict[str, dict]:
    """Per family and lens: the hold-out model, the priors and (optionally) the reference model."""
    from tokenadapt.fisheye import KannalaBrandt, Pinhole
    from tokenadapt.synthetic import load_sandbox_model

    lenses = {f"pinhole {fov:g}": Pinhole.from_fov(fov, 64, 64)}
    lenses.update({f"KB {f:g}": KannalaBrandt.equidistant(f, 64, 64) for f in fisheye})
    ref = load_sandbox_model(reference) if reference is not None else None
    results: dict[str, dict] = {}
    for family in families:
        model = load_sandbox_model(weights_for(out, family))
        results[family] = {}
        for lens, camera in lenses.items():
            row = score_family(model, family, camera, n, seed, max_depth)
            if ref is not None:
                row["reference"] = score_family(ref, family, camera, n, seed, max_depth)["model"]
            results[family][lens] = row
    return results


def _ratio(model: dict, prior: dict) -> str:
    """``model / prior`` to two decimals, with its bootstrap interval where both record per-image AbsRel."""
    text = f"{model['abs_rel'] / prior['abs_rel']:.2f}"
    if model.get("per_image") and prior.get("per_image"):
        lo, hi = ratio_interval(model["per_image"], prior["per_image"])
        text += f" ({lo:.2f}-{hi:.2f})"
    return text


def table(results: dict[str, dict]) -> str:
    """Markdown: per family and lens, AbsRel / delta1 and the ratios to the priors (with 95% bootstrap intervals
    over the test images)."""
    has_ref = any("reference" in r for lenses in results.values() for r in lenses.values())
    head = "| held-out family | lens | model | (a) ramp + bowl | (b) mean map | model / (a) (95% interval) | model / (b) (95% interval) | credible |"
    rule = "|---|---|---|---|---|---|---|---|"
    if has_ref:
        head, rule = head + " reference (trained on it) / (a), / (b) |", rule + "---|"
    lines = [head, rule]
    for family, lenses in results.items():
        for lens, r in lenses.items():
            m, a, b = r["model"], r["ramp"], r["mean map"]
            cells = [family, lens, f"{m['abs_rel']:.3f} / {m['delta1']:.3f}", f"{a['abs_rel']:.3f} / {a['delta1']:.3f}",
                     f"{b['abs_rel']:.3f} / {b['delta1']:.3f}", _ratio(m, a), _ratio(m, b),
                     "yes" if credible(r) else "no"]
            if has_ref:
                ref = r.get("reference")
                cells.append("" if ref is None else
                             f"{ref['abs_rel'] / a['abs_rel']:.2f}, {ref['abs_rel'] / b['abs_rel']:.2f}")
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


PROTOCOL = ("n", "fov", "fisheye", "seed", "max_depth")  # what makes two runs' scores comparable


UNRECORDED_RECIPE = "zero-shot"
"""The recipe of a committed ``lofo.json`` that names none: files written before ``lofo.py`` recorded ``recipe``
held out ``zero-shot`` families, whatever the trainer's default was then or is now."""


def recipe_of(train_args: list[str], default: str | None = None) -> str:
    """The ``--recipe`` among a run's training arguments (those after ``--``); without one, ``default``, or the
    trainer's (``SHIPPED_RECIPE``) when that is ``None``."""
    from tokenadapt_lab.sandbox_train import SHIPPED_RECIPE

    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--recipe", default=SHIPPED_RECIPE if default is None else default)
    return parser.parse_known_args([str(a) for a in train_args])[0].recipe


def recipe_families(recipe: str) -> list[str]:
    """The families ``recipe`` trains on, which its hold-outs leave out one at a time."""
    from tokenadapt_lab.sandbox_train import RECIPES

    if recipe not in RECIPES:
        raise SystemExit(f"lofo: --recipe {recipe!r} is not a training recipe; use one of {sorted(RECIPES)}")
    return list(RECIPES[recipe].families or DEFAULT_FAMILIES)


def combine(paths: list[Path]) -> tuple[dict[str, dict], dict[str, Path], str]:
    """The results of several runs' ``lofo.json`` files as one, the file each family's row came from, and the recipe.

    Every file must hold out families of the same training recipe and score by the same test protocol, and a family
    scored in two files must have the same numbers there (the same run copied twice); anything else is refused,
    naming both files.
    """
    results: dict[str, dict] = {}
    source: dict[str, Path] = {}
    protocol: tuple[Path, dict] | None = None
    recipe: tuple[Path, str] | None = None
    for path in paths:
        hint = "pass the lofo.json a run of benchmarks/lofo.py wrote (or its copy in benchmarks/RESULTS_lofo_*.json)"
        saved = read_run(path, "lofo: --table-only", hint)
        if not isinstance(saved, dict) or not isinstance(saved.get("results"), dict) or not isinstance(
                saved.get("argv"), list):
            raise SystemExit(f"lofo: --table-only {path} has no 'argv' and 'results'; {hint}")
        argv = saved["argv"]
        own, train_args = (argv[: argv.index("--")], argv[argv.index("--") + 1:]) if "--" in argv else (argv, [])
        recorded = saved.get("recipe")
        if recorded is not None and not isinstance(recorded, str):
            raise SystemExit(f"lofo: --table-only {path} has recipe {recorded!r}, not a recipe's name; {hint}")
        this_recipe = recorded or recipe_of(train_args, default=UNRECORDED_RECIPE)
        if recipe is None:
            recipe = (path, this_recipe)
        elif this_recipe != recipe[1]:
            raise SystemExit(f"lofo: {recipe[0]} holds out families of recipe {recipe[1]!r} and {path} of "
                             f"{this_recipe!r}; a table compares hold-outs of one recipe, so pass one recipe's files")
        settings = vars(build_parser().parse_known_args([str(a) for a in own])[0])
        this = {key: settings[key] for key in PROTOCOL}
        if protocol is None:
            protocol = (path, this)
        elif this != protocol[1]:
            diff = ", ".join(f"--{k.replace('_', '-')} {protocol[1][k]} vs {this[k]}" for k in PROTOCOL
                             if this[k] != protocol[1][k])
            raise SystemExit(f"lofo: {protocol[0]} and {path} score by different test protocols ({diff}); "
                             "a table compares runs scored alike, so re-score one with the other's settings")
        for family, lenses in saved["results"].items():
            if family in results and not same_numbers(results[family], lenses):
                raise SystemExit(f"lofo: family {family!r} is scored differently in {source[family]} and {path}; "
                                 "keep the file of the run you mean")
            results.setdefault(family, lenses)
            source.setdefault(family, path)
    return results, source, recipe[1] if recipe is not None else recipe_of([])


def summary(results: dict[str, dict], families: list[str]) -> str:
    """How many of ``families`` pass the bar on every lens scored, and which are not held out yet."""
    passed = [f for f in families if f in results and all(credible(r) for r in results[f].values())]
    failed = [f for f in families if f in results and f not in passed]
    missing = [f for f in families if f not in results]
    text = f"{len(passed)} of {len(families)} families pass the bar (model <= {CREDIBLE}x both priors on every lens)"
    if failed:
        text += f"; fail: {', '.join(failed)}"
    if missing:
        text += f"; not held out yet: {', '.join(missing)}"
    return text + "."


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=None,
                        help="folder of the hold-out models, logs and results (required unless --table-only)")
    parser.add_argument("--table-only", type=Path, nargs="+", default=None, metavar="JSON",
                        help="print one table of these runs' lofo.json files; train and score nothing")
    parser.add_argument("--families", nargs="+", default=None,
                        help="families to hold out (default: every family of the training recipe, --recipe after --)")
    parser.add_argument("--jobs", type=int, default=1, help="trainings at a time (default 1)")
    parser.add_argument("--threads", type=int, default=None,
                        help="threads of each training and of the scoring (default: the usable cores / --jobs, at least 1)")
    parser.add_argument("--reference", type=Path, default=None, help="a model trained on every family, scored too")
    parser.add_argument("--n", type=int, default=128, help="test renders per family and lens (default %(default)s)")
    parser.add_argument("--fov", type=float, default=TEST_FOV, help="pinhole horizontal FOV (default %(default)s)")
    parser.add_argument("--fisheye", type=float, nargs="*", default=[], help="also KB equidistant lenses of these FOVs")
    parser.add_argument("--seed", type=int, default=TEST_SEED, help="test-set seed (default %(default)s, as zero_shot.py)")
    parser.add_argument("--max-depth", type=float, default=MAX_DEPTH)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    train_args = argv[argv.index("--") + 1:] if "--" in argv else []
    own = argv[: argv.index("--")] if "--" in argv else argv
    parser = build_parser()
    args = parser.parse_args(own)

    from tokenadapt.synthetic.scenes import FAMILIES

    unknown = [f for f in args.families or () if f not in FAMILIES]
    if unknown:
        parser.error(f"--families {unknown} are not scene families; use names from {sorted(FAMILIES)}")
    if args.table_only is not None:
        results, source, recipe = combine(args.table_only)
        families = args.families or recipe_families(recipe)
        results = {f: results[f] for f in families if f in results}  # the families' order, not the files'
        print(table(results))
        print()
        print("Rows from: " + "; ".join(f"{f} {source[f]}" for f in results))
        print(f"Recipe {recipe}: {summary(results, families)}")
        return 0
    recipe = recipe_of(train_args)
    families = args.families or recipe_families(recipe)
    outside = [f for f in families if f not in recipe_families(recipe)]
    if outside:
        parser.error(f"--families {outside}: recipe {recipe!r} does not train on them, so holding them out changes "
                     f"nothing; hold out some of {recipe_families(recipe)}")
    if args.out is None:
        parser.error("--out is required (the folder of the hold-out models); or pass --table-only JSON files")
    if args.jobs < 1:
        parser.error(f"--jobs {args.jobs}; expected at least 1")
    if args.threads is not None and args.threads < 1:
        parser.error(f"--threads {args.threads}; expected at least 1")
    if args.reference is not None and not args.reference.is_file():
        parser.error(f"--reference {str(args.reference)!r} does not exist; pass a file written by train_sandbox.py")
    if any(a.startswith("--hold-out") or a.startswith("--out") or a == "--families" for a in train_args):
        parser.error("the arguments after -- go to every training; --hold-out, --out and --families are set per family")
    if any(a.startswith("--threads") for a in train_args):
        parser.error("--threads after -- would be overridden; pass it before -- (it sets each training's threads)")
    threads = args.threads or max(1, usable_cores() // args.jobs)
    args.out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(threads)
    seconds = train_missing(families, args.out, train_args, args.jobs, threads)
    results = score(families, args.out, args.reference, args.n, args.fov, args.fisheye, args.seed, args.max_depth)
    text = table(results)
    print(text)
    # atomic: an earlier run's results stay whole until replaced
    save_text(args.out / "lofo.md", f"`python benchmarks/lofo.py {' '.join(argv)}`\n\n{text}\n")
    save_text(args.out / "lofo.json",
              json.dumps({"argv": argv, "recipe": recipe, "threads": threads, "train_seconds": seconds,
                          "results": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
