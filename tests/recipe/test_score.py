"""Scoring: hand-computed values on tiny arrays, angle bins, wide lenses, degenerate and bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from tokenadapt.fisheye import KannalaBrandt
from tokenadapt.recipe.score import compare, is_scored, mean_scores, score, score_batch


def _rays(*degrees: float) -> torch.Tensor:
    """Rays ``(1, N, 3)`` at the given angles from the axis (in the x-z plane)."""
    t = torch.tensor([math.radians(d) for d in degrees], dtype=torch.float64)
    return torch.stack([torch.sin(t), torch.zeros_like(t), torch.cos(t)], -1)[None]


def test_scale_alignment_by_hand() -> None:
    # gt (1, 2) m; a metric model says (1, 1). Fit in inverse depth: s = (1 + 0.5) / 2 = 0.75, both
    # pixels become 4/3 m: AbsRel (1/3 + 1/3) / 2, RMSE sqrt(((1/3)^2 + (2/3)^2) / 2), ratios 4/3 and 3/2.
    row = score(torch.ones(1, 2), torch.tensor([[1.0, 2.0]]), output_kind="depth", depth="raydist")
    assert row["abs_rel"] == pytest.approx(1 / 3)
    assert row["rmse"] == pytest.approx(math.sqrt(5 / 18))
    assert (row["delta1"], row["delta2"]) == (0.0, 1.0)
    assert row["scale"] == pytest.approx(0.75) and row["valid_pixels"] == 2 and row["scored"]


def test_scale_shift_alignment_by_hand() -> None:
    # gt (1, 2, 4): q = (1, 1/2, 1/4); disparity (0, 1, 2). Mean x 1, mean q 7/12, cov -3/4, var 2:
    # s = -3/8, t = 7/12 + 3/8 = 23/24; q_hat = (23, 14, 5) / 24, depth (24/23, 12/7, 24/5).
    gt = torch.tensor([[1.0, 2.0, 4.0]])
    row = score(torch.tensor([[0.0, 1.0, 2.0]]), gt, output_kind="disparity", depth="zdepth")
    assert row["abs_rel"] == pytest.approx((1 / 23 + (2 - 12 / 7) / 2 + (24 / 5 - 4) / 4) / 3)
    assert (row["scale"], row["shift"]) == pytest.approx((-3 / 8, 23 / 24))
    # ratios 24/23, 7/6, 6/5: all below 1.25
    assert row["delta1"] == 1.0


def test_alignment_space_follows_the_compared_depth() -> None:
    # A model predicting exact inverse ray distance: perfect in ray distance; compared as z-depth
    # (converted from the same ray distances), the fit cannot be exact off the axis.
    rays = _rays(0.0, 20.0, 40.0, 60.0, 80.0)
    dist = torch.tensor([[1.0, 2.0, 3.0, 4.0, 5.0]])
    pred = 1.0 / dist
    ray = score(pred, dist, output_kind="disparity", gt_kind="raydist", depth="raydist", rays=rays[0])
    z = score(pred, dist, output_kind="disparity", gt_kind="raydist", depth="zdepth", rays=rays[0])
    assert ray["abs_rel"] == pytest.approx(0.0, abs=1e-12) and z["abs_rel"] > 0.05
    # and the reverse: exact inverse z-depth is perfect in z-depth, not in ray distance
    zd = dist * torch.cos(torch.deg2rad(torch.tensor([0.0, 20.0, 40.0, 60.0, 80.0], dtype=torch.float64)))
    zrow = score(1.0 / zd, dist, output_kind="disparity", gt_kind="raydist", depth="zdepth", rays=rays[0])
    assert zrow["abs_rel"] == pytest.approx(0.0, abs=1e-6)  # float32 ground truth


def test_angle_bins_by_hand() -> None:
    # One pixel per default bin (10, 40, 70, 100 degrees), no alignment: each bin's AbsRel is its pixel's.
    gt = torch.tensor([[2.0, 2.0, 4.0, 5.0]])
    pred = torch.tensor([[2.0, 3.0, 3.5, 10.0]])
    row = score(pred, gt, output_kind="depth", gt_kind="raydist", alignment="none", rays=_rays(10, 40, 70, 100)[0],
                depth_cap=100.0)
    expected = {"0-30": 0.0, "30-60": 0.5, "60-90": 0.125, ">90": 1.0}
    assert {k: b["abs_rel"] for k, b in row["bins"].items()} == pytest.approx(expected)
    assert {k: b["valid_pixels"] for k, b in row["bins"].items()} == dict.fromkeys(expected, 1)
    assert row["bins"]["30-60"]["delta1"] == 0.0 and row["bins"]["60-90"]["delta1"] == 1.0  # ratios 1.5 and 8/7
    assert row["abs_rel"] == pytest.approx(1.625 / 4)
    # Custom edges, [lo, hi) with the last bin closed: 40 lands in 40-100 and 100 stays in it.
    custom = score(pred, gt, output_kind="depth", gt_kind="raydist", alignment="none", rays=_rays(10, 40, 70, 100)[0],
                   angle_bins=(0, 40, 100), depth_cap=100.0)
    assert {k: b["valid_pixels"] for k, b in custom["bins"].items()} == {"0-40": 1, "40-100": 3}
    assert custom["bins"]["40-100"]["abs_rel"] == pytest.approx((0.5 + 0.125 + 1.0) / 3)


def test_bins_share_the_image_fit() -> None:
    # The scale is fitted once over the image, then each bin is scored with it.
    gt = torch.tensor([[1.0, 2.0]])
    row = score(torch.ones(1, 2), gt, output_kind="depth", gt_kind="raydist", rays=_rays(10, 50)[0],
                angle_bins=(0, 30, 90))
    assert row["bins"]["0-30"]["abs_rel"] == pytest.approx(1 / 3)  # 4/3 vs 1
    assert row["bins"]["30-90"]["abs_rel"] == pytest.approx(1 / 3)  # 4/3 vs 2


def test_mean_over_images_each_weighing_one() -> None:
    rays = _rays(10, 40, 70)[0].expand(2, 3, 3)[:, None]  # (B=2, H=1, W=3, 3)
    gt = torch.tensor([[[1.0, 1.0, 1.0]], [[1.0, 0.0, 0.0]]])  # image 2: one pixel, in 0-30
    pred = torch.tensor([[[2.0, 1.0, 1.0]], [[1.5, 1.0, 1.0]]])
    rows = score_batch(pred, gt, output_kind="depth", gt_kind="raydist", alignment="none", rays=rays)
    mean = mean_scores(rows)
    assert [r["abs_rel"] for r in rows] == pytest.approx([1 / 3, 0.5])
    assert mean["abs_rel"] == pytest.approx((1 / 3 + 0.5) / 2)  # not pooled: pooled would be 1.5 / 4
    assert mean["images"] == 2 and mean["valid_pixels"] == 4
    assert mean["bins"]["0-30"]["abs_rel"] == pytest.approx((1.0 + 0.5) / 2) and mean["bins"]["0-30"]["images"] == 2
    assert mean["bins"]["30-60"]["abs_rel"] == 0.0 and mean["bins"]["30-60"]["images"] == 1
    assert mean["bins"][">90"]["images"] == 0 and math.isnan(mean["bins"][">90"]["abs_rel"])


def _wide_lens_scene(fov: float = 240.0, size: int = 16):
    camera = KannalaBrandt.equidistant(fov, size, size)
    v, u = np.mgrid[:size, :size]
    f = (size / 2) / (math.radians(fov) / 2)
    theta = np.hypot(u - (size - 1) / 2, v - (size - 1) / 2) / f  # independent of the library
    inside = theta <= math.pi
    dist = np.where(inside, 2.0 + 0.1 * u + 0.05 * v, 0.0)
    return camera, torch.from_numpy(dist)[None], theta, inside


def test_lens_past_180_degrees() -> None:
    camera, dist, theta, inside = _wide_lens_scene()
    pred = 0.5 / dist.clamp_min(1e-9) + 0.2  # exact inverse ray distance, up to scale and shift
    ray = compare(pred, dist, output_kind="disparity", gt_kind="raydist", depth="raydist", camera=camera)
    row = ray.rows[0]
    assert row["abs_rel"] < 1e-6 and row["valid_pixels"] == int(inside.sum())
    assert row["bins"][">90"]["valid_pixels"] == int((inside & (theta > math.pi / 2)).sum()) > 0
    assert row["undefined_pixels"] == 0
    # z-depth: every pixel 90 degrees or more off the axis is left out and counted as undefined
    zrow = score(pred[0], dist[0], output_kind="disparity", gt_kind="raydist", depth="zdepth", camera=camera)
    past_90 = inside & (np.cos(theta) <= 1e-6)
    assert zrow["undefined_pixels"] == int(past_90.sum()) > 0
    assert zrow["valid_pixels"] == int((inside & ~past_90).sum())
    assert zrow["bins"][">90"]["valid_pixels"] == 0 and math.isnan(zrow["bins"][">90"]["abs_rel"])
    # max_angle leaves out the far periphery and says how much
    cut = score(pred[0], dist[0], output_kind="disparity", gt_kind="raydist", camera=camera, max_angle=60.0)
    assert cut["beyond_max_angle"] == int((inside & (np.degrees(theta) > 60.0 + 1e-4)).sum())
    assert cut["bins"]["60-90"]["valid_pixels"] == 0 and cut["bins"]["0-30"]["valid_pixels"] > 0


def test_legacy_protocol_is_ruled_by_the_periphery() -> None:
    # A model exact in inverse ray distance through a 170-degree lens: the sound protocol scores it
    # perfect; the legacy one (z-depth disparity, whole frame) does not.
    camera, dist, _theta, _inside = _wide_lens_scene(fov=170.0)
    pred = 1.0 / dist.clamp_min(1e-9)
    sound = score(pred[0], dist[0], output_kind="disparity", gt_kind="raydist", camera=camera)
    legacy = score(pred[0], dist[0], output_kind="disparity", gt_kind="raydist", camera=camera,
                   protocol="legacy-zdisparity", angle_bins=())
    assert sound["abs_rel"] < 1e-6 and legacy["abs_rel"] > 0.1
    assert legacy["bins"] == {}


def test_degenerate_images() -> None:
    gt = torch.tensor([[[1.0, 2.0, 0.0]], [[1.0, 2.0, 4.0]], [[0.0, 0.0, 0.0]]])
    pred = torch.tensor([[[1.0, 2.0, 3.0]], [[5.0, 5.0, 5.0]], [[1.0, 1.0, 1.0]]])
    rows = score_batch(pred, gt, output_kind="disparity", depth="zdepth")
    # two valid pixels cannot be fitted with scale and shift (they would match by construction)
    assert not rows[0]["scored"] and "too few valid pixels" in rows[0]["reason"] and math.isnan(rows[0]["abs_rel"])
    # a constant prediction is scored as the best constant: disparity 7/12, depth 12/7
    assert rows[1]["scored"] and rows[1]["abs_rel"] == pytest.approx((5 / 7 + 2 / 7 / 2 + (4 - 12 / 7) / 4) / 3)
    assert rows[2]["reason"] == "no valid pixels" and rows[2]["valid_pixels"] == 0
    mean = mean_scores(rows)
    assert mean["images"] == 1 and mean["unscored"] == 2 and mean["abs_rel"] == pytest.approx(rows[1]["abs_rel"])
    assert [is_scored(r) for r in rows] == [False, True, False]
    # a row without the flag (an angle bin's) counts where it has pixels
    assert is_scored({"valid_pixels": 3}) and not is_scored({"valid_pixels": 0})


def test_all_invalid_ground_truth_is_refused() -> None:
    with pytest.raises(ValueError, match="no pixel can be scored"):
        score(torch.ones(2, 2), torch.zeros(2, 2), output_kind="disparity", depth="zdepth")
    with pytest.raises(ValueError, match=r"no pixel can be scored.*outside \[0.001, 80.0\] m"):
        score_batch(torch.ones(1, 2, 2), torch.full((1, 2, 2), 500.0), output_kind="depth", depth="zdepth")
    # a lens whose every pixel is past 90 degrees, compared as z-depth
    with pytest.raises(ValueError, match=r"\(2 where depth='zdepth' is undefined"):
        score(torch.ones(1, 2), torch.ones(1, 2), output_kind="depth", gt_kind="raydist", depth="zdepth",
              rays=_rays(95, 120)[0])


def test_bad_arguments_are_clear_errors() -> None:
    p, g = torch.ones(1, 2, 2), torch.ones(1, 2, 2)
    cases = [
        (dict(depth="z"), ValueError, "depth='z'"),
        (dict(alignment="mean"), ValueError, "alignment='mean'"),
        (dict(bins=(0, 90)), TypeError, r"unknown score options \['bins'\]"),
        (dict(angle_bins=(0, 30)), ValueError, "angle_bins needs each pixel's angle"),
        (dict(max_angle=60.0), ValueError, "max_angle needs each pixel's angle"),
        (dict(camera=KannalaBrandt.equidistant(180.0, 3, 3), gt_kind="raydist"), ValueError, "the camera is 3x3"),
        (dict(camera=KannalaBrandt.equidistant(180.0, 2, 2)), ValueError, "say what the ground truth is"),
        (dict(gt_kind="raydist", depth="zdepth"), ValueError, "converting needs each pixel's ray"),
    ]
    for kwargs, error, message in cases:
        with pytest.raises(error, match=message):
            score_batch(p, g, output_kind="disparity", **kwargs)
    with pytest.raises(ValueError, match=r"expected one \(B, H, W\) shape"):
        score_batch(p, g[0], output_kind="disparity")
    with pytest.raises(ValueError, match=r"score\(\) takes one image \(H, W\)"):
        score(p, g, output_kind="disparity")
    with pytest.raises(ValueError, match="output_kind='metric'"):
        score_batch(p, g, output_kind="metric", depth="zdepth")
    with pytest.raises(ValueError, match="NaN or infinite on 1 scored pixels"):
        score_batch(torch.tensor([[[1.0, float("nan")], [1.0, 2.0]]]), g, output_kind="disparity", depth="zdepth")
    with pytest.raises(ValueError, match="covered has shape"):
        compare(p, g, output_kind="disparity", depth="zdepth", covered=torch.ones(2, 2, dtype=torch.bool))


def test_coverage_share() -> None:
    gt = torch.tensor([[[1.0, 2.0, 4.0, 8.0]]])
    covered = torch.tensor([[[True, True, True, False]]])
    row = compare(1.0 / gt, gt, output_kind="disparity", depth="zdepth", covered=covered).rows[0]
    assert row["uncovered"] == 0.25 and row["valid_pixels"] == 3 and row["abs_rel"] == pytest.approx(0.0, abs=1e-9)


def test_comparison_maps_and_settings() -> None:
    camera, dist, _, _inside = _wide_lens_scene(fov=200.0, size=8)
    out = compare(1.0 / dist.clamp_min(1e-9), dist, output_kind="disparity", gt_kind="raydist", camera=camera)
    assert out.depth.shape == out.gt.shape == out.valid.shape == out.angles.shape == (1, 8, 8)
    assert out.settings["depth"] == "raydist" and out.settings["alignment"] == "scale_shift"
    assert out.settings["angle_bins"] == [0.0, 30.0, 60.0, 90.0, math.inf]
    torch.testing.assert_close(out.depth[out.valid], dist[out.valid].float(), rtol=1e-5, atol=1e-5)


def test_legacy_protocol_matches_the_old_definition_in_numpy() -> None:
    # The old protocol, written out independently: z = r cos(theta), z-disparity fitted by np.polyfit on
    # 0.001 < z <= cap, aligned disparity floored at 1 / cap, inverted, AbsRel over those pixels.
    camera, dist, theta, inside = _wide_lens_scene(fov=150.0, size=12)
    rng = np.random.default_rng(1)
    pred = (1.0 / dist.clamp_min(1e-9)) * torch.from_numpy(rng.uniform(0.8, 1.2, dist.shape))
    cap = 80.0
    z = dist[0].numpy() * np.cos(theta)
    ok = inside & (np.cos(theta) > 1e-6) & (z > 1e-3) & (z <= cap)
    s, t = np.polyfit(pred[0].numpy()[ok], 1.0 / z[ok], 1)
    d = 1.0 / np.maximum(s * pred[0].numpy() + t, 1.0 / cap)
    expected = float(np.mean(np.abs(d[ok] - z[ok]) / z[ok]))
    row = score(pred[0], dist[0], output_kind="disparity", gt_kind="raydist", camera=camera,
                protocol="legacy-zdisparity", depth_cap=cap)
    assert row["abs_rel"] == pytest.approx(expected, rel=1e-5) and row["valid_pixels"] == int(ok.sum())
