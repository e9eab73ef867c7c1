"""Metrics against hand-computed values and an independent numpy implementation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from tokenadapt.recipe.metrics import batch_metrics, depth_metrics, mean_metrics, valid_mask


def test_hand_computed_values() -> None:
    # valid pixels (pred, gt): (2, 1), (1, 1), (3, 4); the gt = 0 pixel is skipped.
    pred = torch.tensor([[2.0, 1.0], [3.0, 8.0]])
    gt = torch.tensor([[1.0, 1.0], [4.0, 0.0]])
    m = depth_metrics(pred, gt, valid_mask(gt))
    assert m["valid_pixels"] == 3
    assert m["abs_rel"] == pytest.approx((1 / 1 + 0 + 1 / 4) / 3)
    assert m["rmse"] == pytest.approx(math.sqrt((1 + 0 + 1) / 3))
    # ratios 2, 1, 4/3 against thresholds 1.25, 1.5625, 1.953125
    assert (m["delta1"], m["delta2"], m["delta3"]) == pytest.approx((1 / 3, 2 / 3, 2 / 3))


def _numpy_metrics(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    ratio = np.maximum(pred / gt, gt / pred)
    return {"abs_rel": float(np.mean(np.abs(pred - gt) / gt)), "rmse": float(np.sqrt(np.mean((pred - gt) ** 2))),
            **{f"delta{k}": float(np.mean(ratio < 1.25**k)) for k in (1, 2, 3)}}


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_numpy(seed: int) -> None:
    rng = np.random.default_rng(seed)
    gt = rng.uniform(0.5, 10, (3, 7, 9))
    pred = gt * rng.uniform(0.6, 1.6, gt.shape)
    mask = rng.random(gt.shape) > 0.3
    rows = batch_metrics(torch.from_numpy(pred), torch.from_numpy(gt), torch.from_numpy(mask))
    for row, p, g, v in zip(rows, pred, gt, mask):
        expected = _numpy_metrics(p[v], g[v])
        assert {k: row[k] for k in expected} == pytest.approx(expected, rel=1e-12)
        assert row["valid_pixels"] == int(v.sum())


def test_valid_mask_rules() -> None:
    gt = torch.tensor([0.0, -1.0, float("nan"), float("inf"), 0.0005, 1.0, 50.0, 100.0])
    mask = torch.tensor([True] * 7 + [False])
    assert valid_mask(gt, mask, max_depth=80).tolist() == [False] * 5 + [True, True, False]
    with pytest.raises(ValueError, match=r"mask has shape \(2,\)"):
        valid_mask(gt, torch.ones(2, dtype=torch.bool))


def test_no_valid_pixel_gives_nan_and_is_left_out_of_the_mean() -> None:
    empty = depth_metrics(torch.ones(2, 2), torch.zeros(2, 2), torch.zeros(2, 2, dtype=torch.bool))
    assert empty["valid_pixels"] == 0 and math.isnan(empty["rmse"])
    full = depth_metrics(torch.full((2, 2), 2.0), torch.ones(2, 2), torch.ones(2, 2, dtype=torch.bool))
    mean = mean_metrics([empty, full])
    assert mean["images"] == 1 and mean["abs_rel"] == pytest.approx(1.0) and mean["delta3"] == 0.0


def test_non_positive_prediction_is_never_within_a_threshold() -> None:
    m = depth_metrics(torch.tensor([0.0, 1.0]), torch.tensor([1.0, 1.0]), torch.tensor([True, True]))
    assert m["delta3"] == 0.5 and m["abs_rel"] == pytest.approx(0.5)


def test_shape_mismatch_is_an_error() -> None:
    with pytest.raises(ValueError, match="must have one shape"):
        depth_metrics(torch.ones(2, 2), torch.ones(2, 3), torch.ones(2, 3, dtype=torch.bool))
