"""Fisheye synthesis + undo (tokenadapt.fisheye) beside a cv2.remap loop and a Depth-Anything-V2-Small step.

One training step of the recipe warps a batch of perspective images to fisheye (T, bilinear) and the
predicted depth back (T^-1, masked bilinear). The recipe draws fresh cameras every step, so it times
both the grid build and the resampling with per-sample random cameras, the resampling done by
cv2.remap one image at a time on the same maps (same thread count), and one forward+backward pass of
a Depth-Anything-V2-Small-sized model (random weights), and prints the ratios and the machine load.

    python benchmarks/geometry.py            # batch 16 at 518 x 518, ~1-2 minutes on 2 CPU cores
    python benchmarks/geometry.py --help
"""

import argparse
import os
import statistics
import time

import cv2
import numpy as np
import torch

from tokenadapt.fisheye import Pinhole, WarpGrid, sample_fisheye_cameras


def timed(fn, repeats):
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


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


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch", type=int, default=16, help="images per step")
    parser.add_argument("--size", type=int, default=518, help="square image size in pixels")
    parser.add_argument("--repeats", type=int, default=5, help="timed repeats (median reported)")
    parser.add_argument("--model-batch", type=int, default=4,
                        help="batch for the model pass, scaled linearly to --batch (CPU time and memory)")
    parser.add_argument("--skip-model", action="store_true", help="do not time the model pass")
    parser.add_argument("--threads", type=int, default=None, help="torch and OpenCV threads (default: torch's)")
    parser.add_argument("--fit", choices=("fill", "fit"), default="fill",
                        help="camera focal rule: 'fill' (no empty border) or 'fit' (a border, so depth is masked)")
    args = parser.parse_args()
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

    grid_seconds = timed(lambda: (WarpGrid(src, cams), WarpGrid(cams, src)), args.repeats)
    forward, backward = WarpGrid(src, cams), WarpGrid(cams, src)

    def torch_step():
        fish, valid = forward.apply(images, "bilinear")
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
        for i in range(b):
            cv2.remap(images_np[i], *maps_f[i], lin, borderMode=rep)
            if all_valid[i]:  # the same shortcut WarpGrid.apply takes: nothing to mask
                cv2.remap(depth_np[i], *maps_b[i], lin, borderMode=rep)
                continue
            num = cv2.remap(depth_np[i] * valid_np[i], *maps_b[i], lin, borderMode=rep)
            den = cv2.remap(valid_np[i], *maps_b[i], lin, borderMode=rep)
            np.divide(num, den, out=np.zeros_like(num), where=den > 1e-4)

    t_torch = timed(torch_step, args.repeats)
    t_cv2 = timed(cv2_step, args.repeats)
    load = os.getloadavg()
    print(f"tokenadapt.fisheye benchmark: batch {b}, {s}x{s}, fit={args.fit!r} ({sum(all_valid)}/{b} fisheye frames "
          f"without border), torch {torch.__version__} ({torch.get_num_threads()} threads), OpenCV "
          f"{cv2.__version__} ({cv2.getNumThreads()} threads)")
    print(f"  machine load (1-min average, {os.cpu_count()} CPUs): {load_before[0]:.2f} at start, {load[0]:.2f} "
          f"after the geometry timings")
    print(f"  grids, both directions, per camera batch:             {grid_seconds * 1e3:8.1f} ms")
    print(f"  synthesis + undo, torch grid_sample:                  {t_torch * 1e3:8.1f} ms")
    print(f"  synthesis + undo, cv2.remap loop (maps given):        {t_cv2 * 1e3:8.1f} ms")
    print(f"  torch / cv2.remap:                                    {t_torch / t_cv2:8.2f}x")
    print(f"  torch incl. grid build / cv2.remap:                   {(t_torch + grid_seconds) / t_cv2:8.2f}x")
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
