"""Renderer throughput: renders per second for each scene family and camera model.

    python benchmarks/render.py                  # 128 x 128, 100 scenes per row, one thread
    python benchmarks/render.py --size 64 --n 50 --threads 2
    python benchmarks/render.py --workers 2      # also: a DataLoader with 2 processes, both cores
    python benchmarks/render.py --baseline /tmp/old   # before / after, side by side

Scene sampling is timed separately from ray casting and shading; ``total/s`` counts both, and
``per CPU-s`` divides by the process's CPU time instead of wall time (what one free core does).
With ``--workers`` it also times a ``DataLoader`` over ``SyntheticDepthDataset`` with that many
worker processes of one thread each (wall clock, scene sampling included). The CPU load average is
printed, because on a shared machine other jobs move the wall-clock numbers.

``--baseline DIR`` compares against another source tree of the library (e.g. ``git archive REV
tokenadapt | tar -x -C DIR``): each round starts one child process per tree, in alternating order
(A B, B A, ...), both running this script with ``--json``; the table shows the best of the rounds
for each tree and after / before ratios. Families the baseline does not have are left blank there.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent


def _one_thread(_: int) -> None:
    torch.set_num_threads(1)


def _cameras(s: int) -> dict:
    from tokenadapt.fisheye import KannalaBrandt, Pinhole, UnifiedCamera

    return {
        "pinhole 65°": Pinhole.from_fov(65.0, s, s),
        "KB equidistant 200°": KannalaBrandt.equidistant(200.0, s, s),
        "unified xi=1 180°": UnifiedCamera.from_fov(180.0, s, s, xi=1.0),
    }


def measure(families: list[str], size: int, n: int) -> list[dict]:
    """One row per (family, camera): renders/s, with sampling, per CPU-second; unknown families skipped."""
    from tokenadapt.synthetic import camera_rays, render, sample_scene, texture_bank

    texture_bank()  # built once per process; not part of a render
    rows = []
    for family in families:
        try:
            t = time.perf_counter()
            scenes = [sample_scene(family, seed) for seed in range(n)]
            t_sample = time.perf_counter() - t
        except ValueError:
            continue
        for name, camera in _cameras(size).items():
            rays, valid = camera_rays(camera)
            render(scenes[0], rays, valid)  # warm-up
            t, c = time.perf_counter(), time.process_time()
            for scene in scenes:
                render(scene, rays, valid)
            t_render, c_render = time.perf_counter() - t, time.process_time() - c
            rows.append({"family": family, "camera": name, "render": n / t_render,
                         "total": n / (t_render + t_sample), "cpu": n / c_render})
    return rows


def _child(tree: Path, args: argparse.Namespace) -> list[dict]:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--json", "--size", str(args.size), "--n", str(args.n),
           "--threads", str(args.threads), "--families", *args.families]
    env = dict(os.environ, PYTHONPATH=str(tree), OMP_NUM_THREADS=str(args.threads))
    out = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def compare(args: argparse.Namespace) -> None:
    trees = {"before": Path(args.baseline).resolve(), "after": ROOT}
    if not (trees["before"] / "tokenadapt" / "synthetic").is_dir():
        raise FileNotFoundError(f"--baseline {trees['before']} has no tokenadapt/synthetic; pass a source tree of the library")
    best: dict[str, dict] = {"before": {}, "after": {}}
    for r in range(args.rounds):
        for name in (("before", "after") if r % 2 == 0 else ("after", "before")):
            for row in _child(trees[name], args):
                key = (row["family"], row["camera"])
                if key not in best[name]:
                    best[name][key] = dict(row)
                else:  # best of the rounds, each rate on its own: the least disturbed run
                    best[name][key] = {k: max(v, row[k]) if isinstance(v, float) else v for k, v in best[name][key].items()}
    print(f"{args.size}x{args.size}, {args.n} scenes per row, {args.threads} thread(s), best of {args.rounds} "
          f"alternating rounds, load average {os.getloadavg()[0]:.2f}\n")
    print("| family | camera | render/s before | after | after/before | render per CPU-s before | after | "
          "after/before | after total/s (with sampling) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for key, row in best["after"].items():
        old = best["before"].get(key)
        cells = []
        for rate in ("render", "cpu"):
            cells += [f"{old[rate]:.0f}", f"{row[rate]:.0f}", f"{row[rate] / old[rate]:.2f}"] if old else ["", f"{row[rate]:.0f}", ""]
        print(f"| {key[0]} | {key[1]} | {' | '.join(cells)} | {row['total']:.0f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", type=int, default=128, help="image side in pixels (default %(default)s)")
    parser.add_argument("--n", type=int, default=100, help="scenes per family and camera (default %(default)s)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default %(default)s)")
    parser.add_argument("--families", nargs="+", default=None, help="scene families (default: all registered)")
    parser.add_argument("--workers", type=int, default=0, help="also time a DataLoader with this many processes")
    parser.add_argument("--baseline", default=None, help="source tree to compare against, side by side")
    parser.add_argument("--rounds", type=int, default=2, help="alternating rounds with --baseline (default %(default)s)")
    parser.add_argument("--json", action="store_true", help=argparse.SUPPRESS)  # child mode of --baseline
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.families is None:
        from tokenadapt.synthetic.scenes import FAMILIES

        args.families = list(FAMILIES)
    if args.json:
        print(json.dumps(measure(args.families, args.size, args.n)))
        return
    if args.baseline:
        compare(args)
        return
    print(f"{args.size}x{args.size}, {args.n} scenes per row, {args.threads} thread(s), load average {os.getloadavg()[0]:.2f}\n")
    print("| family | camera | render/s | total/s (with scene sampling) | render per CPU-s |")
    print("|---|---|---|---|---|")
    for row in measure(args.families, args.size, args.n):
        print(f"| {row['family']} | {row['camera']} | {row['render']:.0f} | {row['total']:.0f} | {row['cpu']:.0f} |", flush=True)
    if args.workers:
        _loader(args)
    print(f"\nload average after: {os.getloadavg()[0]:.2f}")


def _loader(args: argparse.Namespace) -> None:
    from torch.utils.data import DataLoader

    from tokenadapt.synthetic import SyntheticDepthDataset

    print(f"\nDataLoader, {args.workers} worker processes x 1 thread, wall clock, {args.n} renders each:\n")
    print("| family | camera | renders/s |")
    print("|---|---|---|")
    for family in args.families:
        for name, camera in _cameras(args.size).items():
            data = SyntheticDepthDataset(family, camera, args.n, seed=0)
            loader = DataLoader(data, batch_size=10, num_workers=args.workers, worker_init_fn=_one_thread,
                                persistent_workers=False)
            it = iter(loader)
            next(it)  # start-up (process spawn, texture bank) is not part of the rate
            t = time.perf_counter()
            count = sum(batch["image"].shape[0] for batch in it)  # the n - 10 after the first batch
            print(f"| {family} | {name} | {count / (time.perf_counter() - t):.0f} |", flush=True)


if __name__ == "__main__":
    main()
