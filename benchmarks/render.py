"""Renderer throughput: renders per second at 128 x 128 for each scene family and camera model.

    python benchmarks/render.py                  # 100 scenes per row, one thread
    python benchmarks/render.py --size 64 --n 50 --threads 2
    python benchmarks/render.py --workers 2      # also: a DataLoader with 2 processes, both cores

Scene sampling is timed separately from ray casting and shading; ``total/s`` counts both, and
``per CPU-s`` divides by the process's CPU time instead of wall time (what one free core does).
With ``--workers`` it also times a ``DataLoader`` over ``SyntheticDepthDataset`` with that many
worker processes of one thread each (wall clock, scene sampling included). The CPU load average is
printed, because on a shared machine other jobs move the wall-clock numbers.
"""

from __future__ import annotations

import argparse
import os
import time

import torch

from tokenadapt.fisheye import KannalaBrandt, Pinhole, UnifiedCamera
from torch.utils.data import DataLoader

from tokenadapt.synthetic import SyntheticDepthDataset, camera_rays, render, sample_scene, texture_bank


def _one_thread(_: int) -> None:
    torch.set_num_threads(1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", type=int, default=128, help="image side in pixels (default %(default)s)")
    parser.add_argument("--n", type=int, default=100, help="scenes per family and camera (default %(default)s)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default %(default)s)")
    parser.add_argument("--workers", type=int, default=0, help="also time a DataLoader with this many processes")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    texture_bank()  # built once per process; not part of a render

    s = args.size
    cameras = {
        "pinhole 65°": Pinhole.from_fov(65.0, s, s),
        "KB equidistant 200°": KannalaBrandt.equidistant(200.0, s, s),
        "unified xi=1 180°": UnifiedCamera.from_fov(180.0, s, s, xi=1.0),
    }
    print(f"{s}x{s}, {args.n} scenes per row, {args.threads} thread(s), load average {os.getloadavg()[0]:.2f}\n")
    print("| family | camera | render/s | total/s (with scene sampling) | render per CPU-s |")
    print("|---|---|---|---|---|")
    for family in ("room", "street"):
        t = time.perf_counter()
        scenes = [sample_scene(family, seed) for seed in range(args.n)]
        t_sample = time.perf_counter() - t
        for name, camera in cameras.items():
            rays, valid = camera_rays(camera)
            render(scenes[0], rays, valid)  # warm-up
            t, c = time.perf_counter(), time.process_time()
            for scene in scenes:
                render(scene, rays, valid)
            t_render, c_render = time.perf_counter() - t, time.process_time() - c
            print(f"| {family} | {name} | {args.n / t_render:.0f} | {args.n / (t_render + t_sample):.0f} "
                  f"| {args.n / c_render:.0f} |", flush=True)
    if args.workers:
        print(f"\nDataLoader, {args.workers} worker processes x 1 thread, wall clock, {args.n} renders each:\n")
        print("| family | camera | renders/s |")
        print("|---|---|---|")
        for family in ("room", "street"):
            for name, camera in cameras.items():
                data = SyntheticDepthDataset(family, camera, args.n, seed=0)
                loader = DataLoader(data, batch_size=10, num_workers=args.workers,
                                    worker_init_fn=_one_thread, persistent_workers=False)
                it = iter(loader)
                next(it)  # start-up (process spawn, texture bank) is not part of the rate
                t = time.perf_counter()
                count = sum(batch["image"].shape[0] for batch in it)  # the n - 10 after the first batch
                print(f"| {family} | {name} | {count / (time.perf_counter() - t):.0f} |", flush=True)
    print(f"\nload average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
