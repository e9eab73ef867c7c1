"""Fisheye synthesis + undo (tokenadapt.fisheye) beside a cv2.remap loop and a Depth-Anything-V2-Small step.

One training step of the recipe warps a batch of perspective images to fisheye (T, bilinear) and the
predicted depth back (T^-1, masked bilinear). The recipe draws fresh cameras every step, so it times
both the grid build and the resampling with per-sample random cameras, beside the same work done with
OpenCV (maps from cv2.fisheye.initUndistortRectifyMap / cv2.fisheye.undistortPoints, resampling by
cv2.remap one image at a time, same thread count), and one forward+backward pass of a
Depth-Anything-V2-Small-sized model (random weights), and prints the ratios and the machine load.
torch and OpenCV runs alternate (A B A B ...); ratios are medians of the per-pair ratios. Like the
`tokenadapt` CLI, the script first calls `tokenadapt.keep_freed_memory()` (`--release-memory`: not).

    python benchmarks/geometry.py            # batch 16 at 518 x 518, ~1-2 minutes on 2 CPU cores
    python benchmarks/geometry.py --release-memory   # glibc's default malloc: +10 ms of page zeroing for torch
    python benchmarks/geometry.py --help
"""

import argparse
import os
import statistics
import time

import cv2
import numpy as np
import torch

from tokenadapt import keep_freed_memory
from tokenadapt.fisheye import Pinhole, WarpGrid, pixel_grid, pixel_rays, sample_fisheye_cameras


def timed(fn, repeats):
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def interleaved(fns, repeats):
    """Median seconds of each of ``fns`` (name -> callable) run in turn, and the per-round times."""
    for fn in fns.values():
        fn()  # warm-up
    rounds = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t = time.perf_counter()
            fn()
            rounds[name].append(time.perf_counter() - t)
    return {name: statistics.median(ts) for name, ts in rounds.items()}, rounds


def ratio(rounds, a, b):
    """Median over rounds of ``a``'s time over ``b``'s (pairs measured back to back)."""
    return statistics.median(x / y for x, y in zip(rounds[a], rounds[b]))


def cv2_maps(src, cams):
    """OpenCV's own maps for both directions, float32 (map_x, map_y) per camera.

    Undo (fisheye -> pinhole): initUndistortRectifyMap. Synthesis (pinhole -> fisheye): the pinhole
    pixel of every fisheye pixel, i.e. undistortPoints of the fisheye pixel grid with P = the pinhole K.
    """
    k_src = np.array([[src.fx.item(), 0, src.cx.item()], [0, src.fy.item(), src.cy.item()], [0, 0, 1]])
    w, h = cams.width, cams.height
    grid = np.stack(np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64)), -1)
    fwd, bwd = [], []
    for i in range(cams.batch_shape[0]):
        p = {n: t[i].item() for n, t in cams.params().items()}
        k = np.array([[p["fx"], 0, p["cx"]], [0, p["fy"], p["cy"]], [0, 0, 1]])
        d = np.array([p["k1"], p["k2"], p["k3"], p["k4"]])
        bwd.append(cv2.fisheye.initUndistortRectifyMap(k, d, np.eye(3), k_src, (src.width, src.height),
                                                      cv2.CV_32FC1))
        pts = cv2.fisheye.undistortPoints(grid.reshape(-1, 1, 2), k, d, P=k_src).reshape(h, w, 2)
        fwd.append((np.ascontiguousarray(pts[..., 0], np.float32), np.ascontiguousarray(pts[..., 1], np.float32)))
    return fwd, bwd


def model_step_seconds(batch, size):
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config

    backbone = Dinov2Config(hidden_size=384, num_hidden_layers=12, num_attention_heads=6, intermediate_size=1536,
                            patch_size=14, image_size=size, out_indices=[3, 6, 9, 12], apply_layernorm=True,
                            reshape_hidden_states=False)
    config = DepthAnythingConfig(backbone_config=backbone, neck_hidden_sizes=[48, 96, 192, 384],
                                 fusion_hidden_size=64, reassemble_hidden_size=384, patch_size=14)
    model = DepthAnythingForDepthEstimation(config)
    x = torch.rand(batch, 3, size, size)

    def step():
        model.zero_grad(set_to_none=True)
        model(pixel_values=x).predicted_depth.mean().backward()

    n_params = sum(p.numel() for p in model.parameters())
    return timed(step, 1), n_params


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch", type=int, default=16, help="images per step")
    parser.add_argument("--size", type=int, default=518, help="square image size in pixels")
    parser.add_argument("--repeats", type=int, default=21, help="alternating rounds (medians reported)")
    parser.add_argument("--model-batch", type=int, default=4,
                        help="batch for the model pass, scaled linearly to --batch (CPU time and memory)")
    parser.add_argument("--skip-model", action="store_true", help="do not time the model pass")
    parser.add_argument("--threads", type=int, default=None, help="torch and OpenCV threads (default: torch's)")
    parser.add_argument("--fit", choices=("fill", "fit"), default="fill",
                        help="camera focal rule: 'fill' (no empty border) or 'fit' (a border, so depth is masked)")
    parser.add_argument("--release-memory", action="store_true",
                        help="leave glibc's malloc as it is (each 52 MB batch tensor is then fresh, zeroed pages)")
    return parser.parse_args(argv)


def warp_steps(src, cams, images, depth):
    """The two implementations of one synthesis + undo step, on the same maps.

    Returns:
        ``(torch_grids, torch_step, cv2_step, all_valid)``.
    """
    def torch_grids():
        return WarpGrid(src, cams), WarpGrid(cams, src)

    forward, backward = torch_grids()

    def torch_step():
        _fish, valid = forward.apply(images, "bilinear")
        return backward.apply(depth, "masked_bilinear", valid=valid)

    # cv2.remap does the same per image: the image forward; depth and its mask back (masked bilinear).
    def maps(warp):  # contiguous float32 maps, so cv2.remap copies nothing per call
        return [tuple(np.ascontiguousarray(m[..., i].numpy()) for i in (0, 1)) for m in warp.pixels.float()]

    maps_f, maps_b = maps(forward), maps(backward)
    images_np = [np.ascontiguousarray(im.permute(1, 2, 0).numpy()) for im in images]
    depth_np = [d[0].numpy() for d in depth]
    valid_np = [v.numpy().astype(np.float32) for v in forward.valid]
    all_valid = [bool(v.all()) for v in forward.valid]

    def cv2_step():
        lin, rep = cv2.INTER_LINEAR, cv2.BORDER_REPLICATE
        for i in range(len(images_np)):
            cv2.remap(images_np[i], *maps_f[i], lin, borderMode=rep)
            if all_valid[i]:  # the same shortcut WarpGrid.apply takes: nothing to mask
                cv2.remap(depth_np[i], *maps_b[i], lin, borderMode=rep)
                continue
            num = cv2.remap(depth_np[i] * valid_np[i], *maps_b[i], lin, borderMode=rep)
            den = cv2.remap(valid_np[i], *maps_b[i], lin, borderMode=rep)
            np.divide(num, den, out=np.zeros_like(num), where=den > 1e-4)

    return torch_grids, torch_step, cv2_step, all_valid


def main():
    args = parse_args()
    kept = False if args.release_memory else keep_freed_memory()
    b, s = args.batch, args.size
    if args.threads:
        torch.set_num_threads(args.threads)
    cv2.setNumThreads(torch.get_num_threads())
    load_before = os.getloadavg()

    src = Pinhole(419.9 * s / 518, 419.9 * s / 518, (s - 1) / 2, (s - 1) / 2, s, s)  # NYUv2-like
    cams = sample_fisheye_cameras(b, src, torch.Generator().manual_seed(0), fit=args.fit)  # one per sample
    gen = torch.Generator().manual_seed(0)
    images = torch.rand(b, 3, s, s, generator=gen)
    depth = 1 + torch.rand(b, 1, s, s, generator=gen)
    torch_grids, torch_step, cv2_step, all_valid = warp_steps(src, cams, images, depth)

    med, rounds = interleaved({"torch": torch_step, "cv2": cv2_step}, args.repeats)
    t_torch, t_cv2 = med["torch"], med["cv2"]
    gmed, grounds = interleaved({"torch": torch_grids, "cv2": lambda: cv2_maps(src, cams)},
                                max(3, args.repeats // 4))
    grid_seconds = gmed["torch"]
    pixels = pixel_grid(s, s).expand(b, s, s, 2)
    rmed, rrounds = interleaved({"table": lambda: pixel_rays(cams), "per-pixel": lambda: cams.unproject(pixels)},
                                max(3, args.repeats // 4))
    load = os.getloadavg()
    print(f"tokenadapt.fisheye benchmark: batch {b}, {s}x{s}, fit={args.fit!r} ({sum(all_valid)}/{b} fisheye frames "
          f"without border), torch {torch.__version__} ({torch.get_num_threads()} threads), OpenCV "
          f"{cv2.__version__} ({cv2.getNumThreads()} threads), {args.repeats} alternating rounds, "
          f"keep_freed_memory: {kept}")
    print(f"  machine load (1-min average, {os.cpu_count()} CPUs): {load_before[0]:.2f} at start, {load[0]:.2f} "
          f"after the geometry timings")
    print(f"  grids, both directions, tokenadapt.fisheye:           {grid_seconds * 1e3:8.1f} ms")
    print(f"  maps, both directions, cv2.fisheye:                   {gmed['cv2'] * 1e3:8.1f} ms")
    print(f"  grids / cv2 maps:                                     {ratio(grounds, 'torch', 'cv2'):8.2f}x")
    print(f"  pixel_rays of the 16 fisheye cameras (1-D table):     {rmed['table'] * 1e3:8.1f} ms")
    print(f"  the same by per-pixel unproject (Newton):             {rmed['per-pixel'] * 1e3:8.1f} ms")
    print(f"  table / per-pixel:                                    {ratio(rrounds, 'table', 'per-pixel'):8.2f}x")
    print(f"  synthesis + undo, torch grid_sample:                  {t_torch * 1e3:8.1f} ms")
    print(f"  synthesis + undo, cv2.remap loop (maps given):        {t_cv2 * 1e3:8.1f} ms")
    print(f"  torch / cv2.remap:                                    {ratio(rounds, 'torch', 'cv2'):8.2f}x")
    print(f"  torch / cv2, both including their map build:          "
          f"{(t_torch + grid_seconds) / (t_cv2 + gmed['cv2']):8.2f}x")
    if not args.skip_model:
        mb = min(args.model_batch, b)
        t_model, n_params = model_step_seconds(mb, s)
        scale = b / mb
        t_model_b = t_model * scale
        note = f" (timed at batch {mb}, scaled x{scale:g})" if mb != b else ""
        print(f"  Depth-Anything-V2-Small-sized fwd+bwd ({n_params / 1e6:.1f}M params){note}: "
              f"{t_model_b:8.2f} s")
        print(f"  synthesis + undo / model step:                        {100 * t_torch / t_model_b:8.2f} %")
        print(f"  synthesis + undo + grid build / model step:           "
              f"{100 * (t_torch + grid_seconds) / t_model_b:8.2f} %")


if __name__ == "__main__":
    main()
