"""What `tokenadapt.keep_freed_memory()` buys: fresh processes with and without it, alternating.

The setting only changes how malloc grows and returns its heap, so it cannot be switched back and
forth inside one process (a heap grown under one setting serves the other's requests). Each round
therefore starts two child processes, one per setting, in alternating order (A B, B A, ...), and each
child times, after a warm-up: DA-V2-Small token training steps (518x518, batch 2, the trainer's
`TrainingRun.train_step`) and fisheye synthesis + undo of a batch of 16 at 518x518 beside a `cv2.remap`
loop over the same maps (OpenCV is the in-process yardstick: it does not allocate large blocks).

    python benchmarks/malloc.py              # 3 rounds, ~3 min on 2 CPU cores
    python benchmarks/malloc.py --rounds 5
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys

SETTINGS = ("keep", "default")


def child(setting: str, steps: int) -> dict[str, float]:
    import cv2
    import numpy as np
    import torch

    from tokenadapt import keep_freed_memory

    if setting == "keep":
        keep_freed_memory()
    import train_cost
    from geometry import timed  # warm-up, then the median of n runs

    from tokenadapt.fisheye import Pinhole, WarpGrid, sample_fisheye_cameras

    cv2.setNumThreads(torch.get_num_threads())
    src = Pinhole(419.9, 419.9, 258.5, 258.5, 518, 518)
    cams = sample_fisheye_cameras(16, src, torch.Generator().manual_seed(0))
    forward, backward = WarpGrid(src, cams), WarpGrid(cams, src)
    images, depth = torch.rand(16, 3, 518, 518), 1 + torch.rand(16, 1, 518, 518)
    maps = [tuple(np.ascontiguousarray(m[..., i].numpy()) for i in (0, 1)) for m in forward.pixels]
    back = [tuple(np.ascontiguousarray(m[..., i].numpy()) for i in (0, 1)) for m in backward.pixels]
    ims = [np.ascontiguousarray(im.permute(1, 2, 0).numpy()) for im in images]
    ds = [d[0].numpy() for d in depth]

    def warp():
        _fish, valid = forward.apply(images)
        backward.apply(depth, "masked_bilinear", valid=valid)

    def remap():
        for i in range(16):
            cv2.remap(ims[i], *maps[i], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            cv2.remap(ds[i], *back[i], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    out = {"warp": timed(warp, 15), "remap": timed(remap, 15)}
    run = train_cost.make_run("tokens", (518, 518), 2)
    x = train_cost.images(2, (518, 518))
    out["step"] = timed(lambda: train_cost.step(run, x), steps)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--steps", type=int, default=3, help="timed training steps per child")
    p.add_argument("--child", choices=SETTINGS, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        print(json.dumps(child(args.child, args.steps)))
        return
    load = os.getloadavg()[0]
    res: dict[str, list[dict[str, float]]] = {s: [] for s in SETTINGS}
    for r in range(args.rounds):
        for s in (SETTINGS if r % 2 == 0 else SETTINGS[::-1]):
            cmd = [sys.executable, __file__, "--child", s, "--steps", str(args.steps)]
            res[s].append(json.loads(subprocess.run(cmd, capture_output=True, text=True, check=True)
                                     .stdout.strip().splitlines()[-1]))
    print(f"# {args.rounds} rounds of two fresh processes; load {load:.2f} at start, {os.getloadavg()[0]:.2f} at end")
    print("| measure | glibc default | keep_freed_memory | default / keep (median over rounds) |\n|---|---|---|---|")
    rows = {"token step, s": lambda d: d["step"], "synthesis + undo, ms": lambda d: 1e3 * d["warp"],
            "cv2.remap loop, ms": lambda d: 1e3 * d["remap"],
            "synthesis + undo / cv2.remap": lambda d: d["warp"] / d["remap"]}
    for name, get in rows.items():
        d, k = [get(x) for x in res["default"]], [get(x) for x in res["keep"]]
        ratio = statistics.median(a / b for a, b in zip(d, k))
        print(f"| {name} | {statistics.median(d):.3f} | {statistics.median(k):.3f} | {ratio:.2f} |")


if __name__ == "__main__":
    main()
