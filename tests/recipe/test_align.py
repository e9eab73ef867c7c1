"""Alignment: exact recovery of known scale/shift, against numpy's least squares, and its errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tokenadapt.recipe.align import align, align_fit, default_alignment, fit_scale, fit_scale_shift, legacy_alignment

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
        ("depth", "scale", lambda gt: 0.4 * gt),
        ("disparity", "scale", lambda gt: 3.0 / gt),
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
    with pytest.raises(ValueError, match="output_kind='metric'"):
        default_alignment("metric")
    with pytest.raises(ValueError, match=r"one \(B, H, W\) shape"):
        fit_scale_shift(GT[0], GT[0], VALID[0])


def test_default_alignment_by_model_kind() -> None:
    # Updated with the sound protocol: metric depth gets a scale fit (its scale hangs on the unknown
    # focal length); "none" only for a model given the intrinsics, and in the legacy protocol.
    assert (default_alignment("depth"), default_alignment("disparity")) == ("scale", "scale_shift")
    assert default_alignment("depth", intrinsics=True) == "none"
    assert (legacy_alignment("depth"), legacy_alignment("disparity")) == ("none", "scale_shift")


def test_fits_by_hand() -> None:
    x = torch.tensor([[[0.0, 1.0, 2.0]]], dtype=torch.float64)
    y = torch.tensor([[[1.0, 2.0, 4.0]]], dtype=torch.float64)
    ok = torch.ones_like(x, dtype=torch.bool)
    # mean x = 1, mean y = 7/3, cov = (-1)(1 - 7/3) + (1)(4 - 7/3) = 3, var = 2: s = 3/2, t = 7/3 - 3/2.
    s, t = fit_scale_shift(x, y, ok)
    assert (s.item(), t.item()) == pytest.approx((1.5, 7 / 3 - 1.5))
    # s * x ~ y: s = sum(xy) / sum(x^2) = (0 + 2 + 8) / (0 + 1 + 4) = 2.
    assert fit_scale(x, y, ok).item() == pytest.approx(2.0)
    # Off the mask (even NaN) a value does not count: fitting (1, 2) -> (2, 4) alone is exact.
    y_nan = torch.tensor([[[float("nan"), 2.0, 4.0]]], dtype=torch.float64)
    s, t = fit_scale_shift(x, y_nan, x > 0)
    assert (s.item(), t.item()) == pytest.approx((2.0, 0.0))


def test_batched_fit_matches_numpy_and_has_gradients() -> None:
    rng = np.random.default_rng(5)
    x, y = rng.normal(size=(3, 5, 6)), rng.normal(size=(3, 5, 6))
    valid = rng.random(x.shape) > 0.3
    s, t = fit_scale_shift(torch.from_numpy(x), torch.from_numpy(y), torch.from_numpy(valid))
    for i in range(3):
        expected = np.polyfit(x[i][valid[i]], y[i][valid[i]], 1)
        np.testing.assert_allclose([s[i].item(), t[i].item()], expected, rtol=1e-10)
    xt = torch.from_numpy(x).requires_grad_()
    assert torch.autograd.gradcheck(lambda a: fit_scale_shift(a, torch.from_numpy(y), torch.from_numpy(valid)), (xt,))


def test_scale_alignment_is_in_inverse_depth() -> None:
    # gt (1, 2) m, a metric model says (1, 1): x = 1/p = (1, 1), q = (1, 0.5), s = 1.5 / 2 = 0.75,
    # so both pixels become 1 / 0.75 = 4/3 m. (A depth-space scale fit would give 1.5 m instead.)
    gt = torch.tensor([[[1.0, 2.0]]])
    out = align_fit(torch.ones(1, 1, 2), gt, gt > 0, output_kind="depth", method="scale")
    torch.testing.assert_close(out.depth, torch.full((1, 1, 2), 4 / 3))
    assert out.scale.item() == pytest.approx(0.75) and bool(out.fitted.all())


def test_degenerate_fits() -> None:
    gt = torch.tensor([[[1.0, 2.0, 4.0]]])
    ok = gt > 0
    # A constant prediction gets the best constant: disparity mean(1, 1/2, 1/4) = 7/12.
    const = align_fit(torch.full((1, 1, 3), 5.0), gt, ok, output_kind="disparity", method="scale_shift")
    torch.testing.assert_close(const.depth, torch.full((1, 1, 3), 12 / 7))
    assert const.scale.item() == 0.0 and bool(const.fitted.all())
    # Three pixels are needed for a two-parameter fit, two for a scale: else the image is not fitted.
    two = torch.tensor([[[True, True, False]]])
    assert not bool(align_fit(gt, gt, two, output_kind="disparity", method="scale_shift").fitted.any())
    assert bool(align_fit(gt, gt, two, output_kind="depth", method="scale").fitted.all())
    # A non-positive predicted depth is infinitely far: at the cap after the fit, not 1e8 m.
    pred = torch.tensor([[[1.0, 2.0, -1.0]]])
    out = align(pred, gt, ok, output_kind="depth", method="scale", depth_cap=50.0)
    assert out[0, 0, 2].item() == 50.0 and torch.isfinite(out).all()
