"""Is the sandbox model a credible stand-in? Scores on held-out perspective and true-fisheye renders.

    python benchmarks/sandbox_quality.py              # 200 renders per set, 64 x 64
    python benchmarks/sandbox_quality.py --n 50 --weights /tmp/s.safetensors

For every set (family x camera) it prints AbsRel / delta1 of the model and of image-independent
predictors: a constant, a vertical ramp, a radial bowl, their best mix (mixing angle fitted on
that very set) and the per-pixel mean disparity of the set (also fitted on it). Fitting on the
evaluation set favours the baselines. Every prediction gets the MiDaS per-image scale-and-shift
alignment in disparity; depth capped at 80 m. Pixels more than ``--max-theta`` degrees off the
optical axis are left out (z-depth tends to 0 towards 90 degrees, so its inverse would swamp the
fit; the pinhole set lies within 43 degrees anyway). The model must beat the best prior by a wide margin
on perspective renders (AbsRel at most half) and be clearly worse on fisheye renders.
"""

from __future__ import annotations

import argparse
import math

import torch

from tokenadapt.fisheye import KannalaBrandt, Pinhole, UnifiedCamera
from tokenadapt.recipe import mean_scores, score_batch
from tokenadapt.synthetic import SyntheticDepthDataset, camera_rays, load_sandbox_model

MAX_DEPTH = 80.0


def priors(size: int) -> dict[str, torch.Tensor]:
    """Image-independent disparity maps ``(H, W)``: vertical ramp and radial bowl (constant is 1)."""
    v, u = torch.meshgrid(torch.linspace(-1, 1, size), torch.linspace(-1, 1, size), indexing="ij")
    return {"ramp": v, "bowl": u * u + v * v}


def score(pred: torch.Tensor, data: dict[str, torch.Tensor]) -> dict[str, float]:
    pred = pred.expand_as(data["depth"]) if pred.ndim == 2 else pred
    rows = score_batch(pred, data["depth"], data["valid"], output_kind="disparity", depth="zdepth", angle_bins=(),
                       max_depth=MAX_DEPTH)
    return mean_scores(rows)


def baseline_rows(data: dict[str, torch.Tensor], size: int) -> dict[str, dict[str, float]]:
    maps = priors(size)
    rows = {"constant": score(torch.ones(size, size), data), "vertical ramp": score(maps["ramp"], data),
            "radial bowl": score(maps["bowl"], data)}
    best = min(
        (score(math.cos(a) * maps["ramp"] + math.sin(a) * maps["bowl"], data) | {"angle": a}
         for a in torch.linspace(0, math.pi, 25).tolist()),
        key=lambda r: r["abs_rel"],
    )
    rows["best ramp+bowl mix"] = best
    mask = data["valid"] & (data["depth"] <= MAX_DEPTH)
    disp = torch.where(mask, 1 / data["depth"].clamp_min(1e-3), torch.zeros(()))
    disp = disp / (disp.sum((1, 2)) / mask.sum((1, 2)).clamp_min(1))[:, None, None]
    mean_map = disp.sum(0) / mask.sum(0).clamp_min(1)
    rows["mean disparity map"] = score(mean_map, data)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n", type=int, default=200, help="renders per set (default %(default)s)")
    parser.add_argument("--size", type=int, default=64, help="image side (default %(default)s)")
    parser.add_argument("--seed", type=int, default=77, help="evaluation scene seed (training used 1000+)")
    parser.add_argument("--max-theta", type=float, default=80.0, help="largest ray angle scored, degrees (default %(default)s)")
    parser.add_argument("--weights", default=None, help="weights file (default: the shipped ones)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    model = load_sandbox_model(args.weights)
    s = args.size
    cameras = {
        "pinhole 65°": Pinhole.from_fov(65.0, s, s),
        "KB equidistant 180°": KannalaBrandt.equidistant(180.0, s, s),
        "KB equidistant 200°": KannalaBrandt.equidistant(200.0, s, s),
        "unified xi=1 180°": UnifiedCamera.from_fov(180.0, s, s, xi=1.0),
    }
    print(f"{args.n} renders per set at {s}x{s}; z-depth cap {MAX_DEPTH:.0f} m; rays within {args.max_theta:.0f} deg "
          "of the axis; cells are AbsRel (lower is better) / delta1\n")
    print("| family | camera | model | constant | vertical ramp | radial bowl | best ramp+bowl mix | mean disparity map | model / best prior |")
    print("|---|---|---|---|---|---|---|---|---|")
    summary = {}
    for family in ("room", "street"):
        for name, camera in cameras.items():
            data = SyntheticDepthDataset(family, camera, args.n, seed=args.seed).stack()
            rays, _ = camera_rays(camera)
            data["valid"] &= rays[..., 2] >= math.cos(math.radians(args.max_theta))
            with torch.no_grad():
                pred = torch.cat([model(data["image"][i : i + 50].float() / 255) for i in range(0, args.n, 50)])
            ours = score(pred, data)
            rows = baseline_rows(data, s)
            best = min(r["abs_rel"] for r in rows.values())
            cells = " | ".join(f"{r['abs_rel']:.3f} / {r['delta1']:.2f}" for r in rows.values())
            print(f"| {family} | {name} | **{ours['abs_rel']:.3f} / {ours['delta1']:.2f}** | {cells} | {ours['abs_rel'] / best:.2f} |",
                  flush=True)
            summary[(family, name)] = ours
    print("\nFisheye gap (model AbsRel on the fisheye set / on the pinhole set):")
    for family in ("room", "street"):
        base = summary[(family, "pinhole 65°")]["abs_rel"]
        gaps = ", ".join(f"{name} x{summary[(family, name)]['abs_rel'] / base:.2f}" for name in list(cameras)[1:])
        print(f"- {family}: {gaps}")


if __name__ == "__main__":
    main()
