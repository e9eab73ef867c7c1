"""Zero-shot credibility of a sandbox depth model: per scene family, against image-independent priors.

    python benchmarks/zero_shot.py                        # shipped sandbox, every family, 64 images each
    python benchmarks/zero_shot.py --fov 90 --fisheye 160 200 --n 32
    python benchmarks/zero_shot.py --weights my.safetensors --families terrain town
    python benchmarks/zero_shot.py --families town --n 128 --by-height 2.5   # also split by camera height

For each family it renders ``--n`` images (64 x 64 by default) through a pinhole of ``--fov``
degrees and, with ``--fisheye``, through equidistant Kannala-Brandt lenses of those fields of
view, and scores four predictions of the **ray distance** (the distance along each pixel's ray,
sound at any angle) on every pixel that hits a surface within ``--max-depth``:

- ``model``: the model's relative inverse depth, aligned per image by scale and shift on the
  ground-truth inverse ray distance (the library's protocol, ``tokenadapt.recipe.score_batch``);
- ``ramp``: prior (a), constant + vertical ramp + radial bowl fitted per image by least squares
  on the ground-truth inverse ray distance itself (an upper bound on what knowing only "up is far,
  the centre is far" gives);
- ``mean map``: prior (b), the mean inverse ray distance per pixel over the family's images,
  aligned per image exactly like the model;
- ``pooled truth``: reference (c), not a prior: the truth's inverse ray distance averaged in
  ``--block``-pixel blocks (16: a 4 x 4 grid at 64 px) and aligned like the model. It says how
  coarse a prediction may be and still pass the bar: knowing depth only at that scale is enough.
- ``true zdepth``: reference (d), where every scored pixel is in front of the camera (pinholes): the
  truth's inverse **z-depth** aligned like the model. A perfect z-depth model (the sandbox and the
  foundation models predict z-depth disparity) scores this, not 0: scale and shift in inverse ray
  distance cannot undo the ``cos`` of each pixel's angle between the two. It is the protocol's floor
  for such a model.

AbsRel and delta1 are computed per image and averaged. ``model / prior`` is the ratio of AbsRel;
a model that generalises is clearly better than both priors (ratio <= 0.8, ``credible``). The
priors see the ground truth, the model only the image: a ratio above 1 means the image did not
help at all. With ``--by-height`` each family's images are also split into camera-height buckets
(the camera's height above the ground or floor, cut at the given metres), each bucket's mean AbsRel
and ratios with 95% bootstrap intervals: whether a family fails from viewpoints its training lacked.
Renders and the model run on ``--threads`` threads (default one).
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import time

import torch
import torch.nn.functional as F

CREDIBLE = 0.8  # model / prior AbsRel ratio at or below which a model is clearly better than the prior
TEST_SEED, TEST_FOV, MAX_DEPTH = 777, 70.0, 80.0  # the zero-shot test sets: dataset seed, pinhole FOV, ray-distance cap


def fit_least_squares(basis: torch.Tensor, raydist: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Per-image linear combination of ``basis (B, K, H, W)`` closest to ``1 / raydist`` on ``mask``, ``(B, H, W)``."""
    m = mask.double()[:, None]  # (B, 1, H, W)
    target = torch.where(mask, 1.0 / raydist.double().clamp_min(1e-6), 0.0)[:, None]
    a = basis.double() * m
    gram = torch.einsum("bkhw,bjhw->bkj", a, basis.double())  # (B, K, K)
    rhs = (a * target).sum((2, 3))  # (B, K)
    eye = torch.eye(basis.shape[1], dtype=torch.float64)
    ridge = 1e-9 * gram.diagonal(dim1=1, dim2=2).amax(-1) + 1e-12  # keeps empty or flat images solvable
    coef = torch.linalg.solve(gram + ridge[:, None, None] * eye, rhs)
    return torch.einsum("bk,bkhw->bhw", coef, basis.double()).float()


def ramp_bowl_basis(b: int, h: int, w: int) -> torch.Tensor:
    """Prior (a)'s basis ``(B, 3, H, W)``: constant, vertical ramp in [-1, 1], squared radius."""
    v, u = torch.meshgrid(torch.linspace(-1, 1, h), torch.linspace(-1, 1, w), indexing="ij")
    return torch.stack([torch.ones_like(v), v, u * u + v * v])[None].expand(b, 3, h, w)


def pooled_truth(raydist: torch.Tensor, mask: torch.Tensor, k: int) -> torch.Tensor:
    """Reference (c): the truth's inverse ray distance averaged over ``k x k`` pixel blocks (valid pixels only),
    bilinearly upsampled, ``(B, H, W)``: a predictor that knows depth only at that coarse scale."""
    inv = torch.where(mask, 1.0 / raydist.clamp_min(1e-6), 0.0)[:, None]
    m = mask.float()[:, None]
    pooled = F.avg_pool2d(inv, k, ceil_mode=True) / F.avg_pool2d(m, k, ceil_mode=True).clamp_min(1e-6)
    return F.interpolate(pooled, size=raydist.shape[-2:], mode="bilinear", align_corners=False)[:, 0]


def raydist_scores(pred: torch.Tensor, raydist: torch.Tensor, mask: torch.Tensor, max_depth: float) -> dict:
    """AbsRel / delta1 of a relative inverse-depth map against ray distance, by the library's protocol
    (`tokenadapt.recipe.score_batch`: fitted in inverse ray distance, per-image means)."""
    from tokenadapt.recipe import is_scored, mean_scores, score_batch

    rows = score_batch(pred, raydist, mask, output_kind="disparity", gt_kind="raydist", depth="raydist",
                       alignment="scale_shift", angle_bins=(), depth_cap=max_depth)
    scores = mean_scores(rows)
    # per_image: each image's AbsRel (None where no pixel was scored), for paired intervals (lofo.py)
    per_image = [r["abs_rel"] if is_scored(r) else None for r in rows]
    return {"abs_rel": scores["abs_rel"], "delta1": scores["delta1"], "images": scores["images"],  # scored images
            "per_image": per_image}


def jittered_renders(family: str, camera, n: int, seed: int, jitter: float) -> dict[str, torch.Tensor]:
    """The renders of ``SyntheticDepthDataset(family, camera, n, seed)`` with every surface's texture
    world size multiplied by its own factor, log-uniform in ``[exp(-jitter), exp(jitter)]``: the same
    scenes, but a texture's size no longer says how far away it is."""
    import dataclasses

    from tokenadapt.synthetic import SyntheticDepthDataset
    from tokenadapt.synthetic.raycast import camera_rays, render
    from tokenadapt.synthetic.scenes import sample_scene

    data = SyntheticDepthDataset(family, camera, n, seed=seed)
    rays, ray_valid = camera_rays(camera)
    gen = torch.Generator().manual_seed(seed)
    images, raydists, zdepths = [], [], []
    for i in range(n):
        scene = sample_scene(family, data.scene_seed(i))
        k = scene.material_tint.shape[0]
        factor = torch.exp((2 * torch.rand(k, generator=gen) - 1) * jitter)  # (K,)
        scale = factor if scene.material_scale is None else scene.material_scale * factor
        out = render(dataclasses.replace(scene, material_scale=scale), rays, ray_valid)
        images.append((out.rgb * 255).round().to(torch.uint8))
        raydists.append(out.raydist)
        zdepths.append(out.zdepth)
    return {"image": torch.stack(images), "raydist": torch.stack(raydists), "depth": torch.stack(zdepths)}


def recorded_training_set(weights: str):
    """The training set (a ``SyntheticDepthDataset``) recorded in a sandbox weights file's recipe."""
    from tokenadapt.synthetic import sandbox_metadata
    from tokenadapt_lab.sandbox_train import training_set

    recipe = sandbox_metadata(weights).get("recipe")
    if not recipe:
        raise SystemExit(f"{weights} records no training recipe; --training-set needs a file written by "
                         "scripts/train_sandbox.py")
    return training_set(recipe)


def training_renders(data, family: str, n: int) -> dict[str, torch.Tensor]:
    """The first ``n`` renders of ``family`` in training set ``data`` (``recorded_training_set``), each
    through the camera it was trained with (``SyntheticDepthDataset.stack`` output)."""
    if family not in data.families:
        raise SystemExit(f"--training-set: {family!r} is not one of the training families {list(data.families)}")
    return data.stack(indices=[i for i in range(len(data)) if data.family_of(i) == family][:n])


def score_family(model, family: str, camera, n: int, seed: int, max_depth: float, jitter: float = 0.0,
                 block: int = 16, renders: dict[str, torch.Tensor] | None = None) -> dict:
    """Model, both priors and reference (c) (``pooled_truth`` in ``block``-pixel blocks) on ``n`` renders of
    ``family`` through ``camera`` (``jitter``: see ``jittered_renders``; 0 renders the family as it is), or on
    ``renders`` (``image`` uint8, ``raydist``) when given."""
    from tokenadapt.synthetic import SyntheticDepthDataset

    if renders is not None:
        data = renders
    elif jitter > 0:
        data = jittered_renders(family, camera, n, seed, jitter)
    else:
        data = SyntheticDepthDataset(family, camera, n, seed=seed).stack()
    images, raydist = data["image"].float() / 255, data["raydist"]
    n = images.shape[0]
    mask = (raydist > 1e-3) & (raydist <= max_depth)  # every pixel that hits a surface in range
    with torch.no_grad():  # inference only: no autograd graph (less memory, no grad-to-scalar warnings)
        pred = torch.cat([model(images[i : i + 32]) for i in range(0, n, 32)])
    inv = torch.where(mask, 1.0 / raydist.clamp_min(1e-3), 0.0)
    count = mask.float().sum(0)
    mean_map = torch.where(count > 0, inv.sum(0) / count.clamp_min(1), inv.sum() / mask.sum().clamp_min(1))
    b, h, w = raydist.shape
    return {
        "model": raydist_scores(pred, raydist, mask, max_depth),
        # prior (a) is a least-squares fit to the truth that includes a constant: aligning it again is the identity
        "ramp": raydist_scores(fit_least_squares(ramp_bowl_basis(b, h, w), raydist, mask), raydist, mask, max_depth),
        "mean map": raydist_scores(mean_map.expand(b, h, w), raydist, mask, max_depth),
        "pooled truth": {**raydist_scores(pooled_truth(raydist, mask, block), raydist, mask, max_depth), "block": block},
        "true zdepth": true_zdepth_scores(data.get("depth"), raydist, mask, max_depth),
        "pixels_valid": float(mask.float().mean()),
    }


def true_zdepth_scores(zdepth: torch.Tensor | None, raydist: torch.Tensor, mask: torch.Tensor, max_depth: float) -> dict | None:
    """Reference (d): the truth's inverse z-depth scored like the model; ``None`` without z-depth, or where a scored
    pixel is not in front of the camera (a lens past 180 degrees has no z-depth there)."""
    if zdepth is None or not bool((zdepth[mask] > 0).all()):
        return None
    return raydist_scores(torch.where(mask, 1.0 / zdepth.clamp_min(1e-6), 0.0), raydist, mask, max_depth)


def figure_rows(model, family: str, camera, seed: int, max_depth: float, k: int = 8) -> torch.Tensor:
    """``(3, 3 * H, k * W)`` in [0, 1]: the first ``k`` renders of ``family``, their inverse ray distance,
    and the model's prediction aligned to it (each map stretched to its own range; black: no ground truth)."""
    from tokenadapt.recipe import fit_scale_shift
    from tokenadapt.synthetic import SyntheticDepthDataset

    data = SyntheticDepthDataset(family, camera, k, seed=seed).stack()
    images, raydist = data["image"].float() / 255, data["raydist"]
    mask = (raydist > 1e-3) & (raydist <= max_depth)
    with torch.no_grad():
        pred = model(images)
    inverse = torch.where(mask, 1.0 / raydist.clamp_min(1e-3), 0.0)
    scale, shift = fit_scale_shift(pred, inverse, mask)
    aligned = scale[:, None, None] * pred + shift[:, None, None]

    def stretch(maps: torch.Tensor) -> torch.Tensor:  # (k, H, W) -> (k, 3, H, W), per image on its valid pixels
        lo = torch.where(mask, maps, torch.inf).amin((1, 2), keepdim=True)
        hi = torch.where(mask, maps, -torch.inf).amax((1, 2), keepdim=True)
        out = ((maps - lo) / (hi - lo).clamp_min(1e-9)).clamp(0, 1) * mask
        return out[:, None].expand(-1, 3, -1, -1)

    columns = torch.cat([images, stretch(inverse), stretch(aligned)], dim=2)  # (k, 3, 3H, W)
    return torch.cat(list(columns), dim=2)


def save_figure(path: str, rows: list[torch.Tensor], zoom: int = 3) -> None:
    """Stack ``figure_rows`` outputs and write a PNG, each pixel ``zoom`` x ``zoom``."""
    import numpy as np
    from PIL import Image

    grid = torch.cat(rows, dim=1).permute(1, 2, 0).mul(255).round().to(torch.uint8).numpy()
    Image.fromarray(np.ascontiguousarray(grid)).resize((grid.shape[1] * zoom, grid.shape[0] * zoom),
                                                       Image.NEAREST).save(path)


def credible(row: dict) -> bool:
    """The bar of issue 15: the model's AbsRel at or below ``CREDIBLE`` x both priors' (a row of ``score_family``)."""
    model = row["model"]["abs_rel"]
    return max(model / row["ramp"]["abs_rel"], model / row["mean map"]["abs_rel"]) <= CREDIBLE


def ratio_interval(model: list[float | None], prior: list[float | None], draws: int = 2000,
                   seed: int = 0) -> tuple[float, float]:
    """95% percentile-bootstrap interval of ``mean(model) / mean(prior)``, the test images resampled in pairs
    (``per_image`` AbsRel of ``zero_shot.raydist_scores``; images either left unscored are dropped)."""
    pairs = torch.tensor([(m, p) for m, p in zip(model, prior, strict=True) if m is not None and p is not None],
                         dtype=torch.float64)  # (n, 2)
    if len(pairs) < 2:
        raise ValueError(f"{len(pairs)} images scored by both; a bootstrap interval needs at least 2")
    draw = pairs[torch.randint(len(pairs), (draws, len(pairs)), generator=torch.Generator().manual_seed(seed))]
    ratios = draw[..., 0].mean(1) / draw[..., 1].mean(1)  # (draws,)
    lo, hi = torch.quantile(ratios, torch.tensor([0.025, 0.975], dtype=torch.float64)).tolist()
    return lo, hi


def camera_heights(family: str, camera, n: int, seed: int) -> list[float]:
    """The camera height of each of ``score_family``'s ``n`` renders: its centre's ``y``, in metres above the ground or
    floor plane ``y = 0`` of every family (terrain's ground is tilted by at most 6 degrees under the camera)."""
    from tokenadapt.synthetic import SyntheticDepthDataset
    from tokenadapt.synthetic.scenes import sample_scene

    data = SyntheticDepthDataset(family, camera, n, seed=seed)
    return [float(sample_scene(family, data.scene_seed(i)).origin[1]) for i in range(n)]


def split_by_height(row: dict, heights: list[float], edges: list[float]) -> list[dict]:
    """``row`` (of ``score_family``) in camera-height buckets cut at ``edges``: per bucket the images scored by the
    model and both priors, their mean AbsRel, and the ratios' 95% bootstrap intervals (``ratio_interval``)."""
    bounds = [0.0, *edges, math.inf]
    names = ("model", "ramp", "mean map")
    buckets = []
    for lo, hi in itertools.pairwise(bounds):
        keep = [i for i, h in enumerate(heights)
                if lo <= h < hi and all(row[k]["per_image"][i] is not None for k in names)]
        bucket: dict = {"heights": [lo, hi], "images": len(keep)}
        if keep:
            bucket.update({k: sum(row[k]["per_image"][i] for i in keep) / len(keep) for k in names})
        if len(keep) >= 2:
            model = [row["model"]["per_image"][i] for i in keep]
            bucket["intervals"] = {k: list(ratio_interval(model, [row[k]["per_image"][i] for i in keep]))
                                   for k in ("ramp", "mean map")}
        buckets.append(bucket)
    return buckets


def _print_heights(lens: str, rows: dict[str, dict]) -> None:
    print(f"\n{lens}, by camera height: mean ray-distance AbsRel of the images in each bucket\n")
    print("| family | camera height | images | model | (a) ramp + bowl | (b) mean map | model / (a) (95% interval) "
          "| model / (b) (95% interval) |")
    print("|---|---|---|---|---|---|---|---|")
    for family, r in rows.items():
        for bucket in r["by height"]:
            lo, hi = bucket["heights"]
            span = f"{lo:g}-{hi:g} m" if hi < math.inf else f">= {lo:g} m"
            if not bucket["images"]:
                print(f"| {family} | {span} | 0 | | | | | |")
                continue
            m, a, b = bucket["model"], bucket["ramp"], bucket["mean map"]
            ratios = []
            for k, prior in (("ramp", a), ("mean map", b)):
                text = f"{m / prior:.2f}"
                if "intervals" in bucket:
                    text += " ({:.2f}-{:.2f})".format(*bucket["intervals"][k])
                ratios.append(text)
            print(f"| {family} | {span} | {bucket['images']} | {m:.3f} | {a:.3f} | {b:.3f} | {ratios[0]} | {ratios[1]} |")


def _print_table(lens: str, rows: dict[str, dict]) -> None:
    print(f"\n{lens}: ray-distance AbsRel / delta1 after alignment on inverse ray distance\n")
    block = next(iter(rows.values()))["pooled truth"]["block"]
    print(f"| family | model | (a) ramp + bowl | (b) mean map | model / (a) | model / (b) | credible (<= 0.8 both) "
          f"| (c) truth in {block}-px blocks / (a) | (d) true z-depth / (a) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for family, r in rows.items():
        m, a, b, c, d = r["model"], r["ramp"], r["mean map"], r["pooled truth"], r["true zdepth"]
        ra, rb = m["abs_rel"] / a["abs_rel"], m["abs_rel"] / b["abs_rel"]
        ok = "yes" if credible(r) else "no"
        floor = "-" if d is None else f"{d['abs_rel']:.3f} ({d['abs_rel'] / a['abs_rel']:.2f})"
        print(f"| {family} | {m['abs_rel']:.3f} / {m['delta1']:.3f} | {a['abs_rel']:.3f} / {a['delta1']:.3f} | "
              f"{b['abs_rel']:.3f} / {b['delta1']:.3f} | {ra:.2f} | {rb:.2f} | {ok} | "
              f"{c['abs_rel']:.3f} ({c['abs_rel'] / a['abs_rel']:.2f}) | {floor} |", flush=True)


def score_lenses(model, families: list[str], args: argparse.Namespace) -> dict[str, dict]:
    """``main``'s scoring on the pinhole and ``--fisheye`` lenses (tables printed, ``--figure`` written)."""
    from tokenadapt.fisheye import KannalaBrandt, Pinhole

    lenses = {f"pinhole {args.fov:g}°": Pinhole.from_fov(args.fov, args.size, args.size)}
    lenses.update({f"KB equidistant {f:g}°": KannalaBrandt.equidistant(f, args.size, args.size) for f in args.fisheye})
    print(f"model {args.weights or 'shipped sandbox'}, {args.n} images per family and lens, {args.size}x{args.size}, "
          f"seed {args.seed}, cap {args.max_depth:g} m, texture jitter {args.texture_jitter:g}, {args.threads} thread(s), load average {os.getloadavg()[0]:.2f}")
    results, t0 = {}, time.time()
    for lens, camera in lenses.items():
        results[lens] = {f: score_family(model, f, camera, args.n, args.seed, args.max_depth, args.texture_jitter,
                                       args.block)
                          for f in families}
        _print_table(lens, results[lens])
        if args.by_height:
            for f, row in results[lens].items():
                row["by height"] = split_by_height(row, camera_heights(f, camera, args.n, args.seed), args.by_height)
            _print_heights(lens, results[lens])
    if args.figure:
        pinhole = lenses[f"pinhole {args.fov:g}°"]
        save_figure(args.figure, [figure_rows(model, f, pinhole, args.seed, args.max_depth) for f in families])
    print(f"\n{time.time() - t0:.0f} s")
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--weights", default=None, help="sandbox weights (default: the shipped model)")
    parser.add_argument("--families", nargs="+", default=None, help="scene families (default: all registered)")
    parser.add_argument("--n", type=int, default=64, help="images per family and lens (default %(default)s)")
    parser.add_argument("--size", type=int, default=64, help="image side in pixels (default %(default)s)")
    parser.add_argument("--fov", type=float, default=TEST_FOV, help="pinhole horizontal FOV in degrees (default %(default)s)")
    parser.add_argument("--fisheye", type=float, nargs="*", default=[], help="also KB equidistant lenses of these FOVs")
    parser.add_argument("--seed", type=int, default=TEST_SEED, help="dataset seed; training sets use others (default %(default)s)")
    parser.add_argument("--max-depth", type=float, default=MAX_DEPTH, help="ray-distance cap in metres (default %(default)s)")
    parser.add_argument("--texture-jitter", type=float, default=0.0, metavar="J",
                        help="multiply each surface's texture world size by exp(U(-J, J)): tests whether the model "
                             "reads distance off known texture sizes (default 0: as rendered)")
    parser.add_argument("--block", type=int, default=16,
                        help="reference (c): the truth averaged in blocks of this many pixels, i.e. what a model that "
                             "knows depth only at that coarse scale scores (default %(default)s)")
    parser.add_argument("--training-set", action="store_true",
                        help="score on the model's own training renders instead (the first --n of each family, through "
                             "the cameras it trained with; --weights must record its recipe): whether it fits its "
                             "data at all, the other half of a held-out result")
    parser.add_argument("--by-height", type=float, nargs="+", default=None, metavar="METRES",
                        help="also score the images in camera-height buckets cut at these heights (e.g. 2.5: eye level "
                             "and below, raised above): whether a family fails from viewpoints its training lacked")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default %(default)s)")
    parser.add_argument("--json", default=None, help="also write the results to this JSON file")
    parser.add_argument("--figure", default=None,
                        help="also write a PNG: per family, 8 pinhole renders, their inverse ray distance, the "
                             "model's aligned prediction")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    from tokenadapt.synthetic import load_sandbox_model
    from tokenadapt.synthetic.scenes import FAMILIES

    families = args.families or list(FAMILIES)
    unknown = [f for f in families if f not in FAMILIES]
    if unknown:
        raise SystemExit(f"--families {unknown} are not scene families; use names from {sorted(FAMILIES)}")
    if not 0 <= args.texture_jitter <= 3:
        raise SystemExit(f"--texture-jitter {args.texture_jitter}; expected a value in [0, 3] (log of the largest factor)")
    if not 1 <= args.block <= args.size:
        raise SystemExit(f"--block {args.block}; expected a block side in pixels between 1 and --size {args.size}")
    if args.weights is not None and not os.path.isfile(args.weights):
        raise SystemExit(f"--weights {args.weights!r} is not a file; pass a file written by scripts/train_sandbox.py "
                         "(or leave --weights out for the shipped sandbox)")
    if args.by_height is not None and (any(h <= 0 for h in args.by_height) or args.by_height != sorted(set(args.by_height))):
        raise SystemExit(f"--by-height {' '.join(f'{h:g}' for h in args.by_height)}; expected increasing heights in "
                         "metres above 0, e.g. --by-height 2.5")
    if args.training_set and args.by_height:
        raise SystemExit("--by-height splits the test renders by camera height; leave it out with --training-set")
    if args.training_set and (args.weights is None or args.fisheye or args.texture_jitter):
        raise SystemExit("--training-set scores the renders a model trained on: pass --weights (a file written by "
                         "scripts/train_sandbox.py) and no --fisheye or --texture-jitter")
    model = load_sandbox_model(args.weights)
    if args.training_set:
        data = recorded_training_set(args.weights)
        untrained = [f for f in args.families or () if f not in data.families]
        if untrained:
            raise SystemExit(f"--training-set --families {untrained}: not trained on; {args.weights} trained on "
                             f"{list(data.families)}")
        results = {"training set": {f: score_family(model, f, None, args.n, args.seed, args.max_depth, block=args.block,
                                                    renders=training_renders(data, f, args.n))
                                    for f in (args.families or data.families)}}
        _print_table(f"{args.weights}, its own training renders", results["training set"])
    else:
        results = score_lenses(model, families, args)
    if args.json:
        from tokenadapt.recipe.files import save_text

        save_text(args.json, json.dumps({"args": vars(args), "results": results}, indent=1))


if __name__ == "__main__":
    main()
