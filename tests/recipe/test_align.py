"""Alignment: exact recovery of known scale/shift, against numpy's least squares, and its errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tokenadapt.recipe.align import align, default_alignment

GEN = torch.Generator().manual_seed(0)
GT = torch.rand(2, 6, 8, generator=GEN, dtype=torch.float64) * 9 + 1  # (B, H, W) in [1, 10] m
VALID = torch.ones_like(GT, dtype=torch.bool)


@pytest.mark.parametrize(
    ("kind", "method", "make"),
    [
        ("disparity", "scale_shift", lambda gt: 2.5 / gt + 0.3),
        ("depth", "scale_shift", lambda gt: gt / 3.0),  # disparity 3 / gt: a pure scale
        ("depth", "median", lambda gt: 2.0 * gt),
        ("disparity", "median", lambda gt: 5.0 / gt),
        ("depth", "none", lambda gt: gt),
    ],
)
def test_recovers_ground_truth(kind: str, method: str, make) -> None:
    out = align(make(GT).float(), GT.float(), VALID, output_kind=kind, method=method, depth_cap=100)
    torch.testing.assert_close(out, GT.float(), rtol=1e-4, atol=1e-4)


def test_each_image_gets_its_own_fit() -> None:
    pred = torch.stack([2.0 / GT[0] + 1.0, 7.0 / GT[1] - 0.05])
    out = align(pred.float(), GT.float(), VALID, output_kind="disparity", method="scale_shift", depth_cap=100)
    torch.testing.assert_close(out, GT.float(), rtol=1e-4, atol=1e-4)


def test_scale_shift_matches_numpy_least_squares_and_cap() -> None:
    rng = np.random.default_rng(3)
    gt = rng.uniform(1, 20, (1, 10, 10))
    pred = 1.0 / gt + rng.normal(0, 0.05, gt.shape)
    valid = rng.random(gt.shape) > 0.2
    s, t = np.polyfit(pred[valid], 1.0 / gt[valid], 1)
    cap = 8.0
    expected = 1.0 / np.maximum(s * pred + t, 1.0 / cap)
    out = align(torch.from_numpy(pred), torch.from_numpy(gt), torch.from_numpy(valid), output_kind="disparity",
                method="scale_shift", depth_cap=cap)
    np.testing.assert_allclose(out.numpy(), expected, rtol=1e-5)
    assert out.max() <= cap


def test_errors_name_the_fix() -> None:
    with pytest.raises(ValueError, match="use alignment='scale_shift'"):
        align(GT, GT, VALID, output_kind="disparity", method="none")
    with pytest.raises(ValueError, match="alignment 'mean' is unknown"):
        align(GT, GT, VALID, output_kind="depth", method="mean")
    with pytest.raises(ValueError, match="depth_cap=0"):
        align(GT, GT, VALID, output_kind="depth", method="median", depth_cap=0)
    with pytest.raises(ValueError, match=r"must all be \(B, H, W\)"):
        align(GT[0], GT[0], VALID[0], output_kind="depth", method="median")
    assert (default_alignment("depth"), default_alignment("disparity")) == ("none", "scale_shift")
