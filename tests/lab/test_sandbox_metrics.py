"""Metrics: alignment recovers affine maps, AbsRel / delta1 reference values."""

import torch

from tokenadapt_lab.sandbox_metrics import align_scale_shift, depth_metrics, evaluate_disparity


def test_alignment_recovers_scale_and_shift_per_image():
    target = torch.rand(3, 5, 6) + 0.5
    pred = (target - torch.tensor([0.1, 0.2, 0.3])[:, None, None]) / torch.tensor([2.0, 0.5, 3.0])[:, None, None]
    mask = torch.ones_like(target, dtype=torch.bool)
    torch.testing.assert_close(align_scale_shift(pred, target, mask), target)


def test_alignment_of_a_constant_is_the_masked_mean():
    target = torch.tensor([[[1.0, 3.0], [5.0, 100.0]]])
    mask = torch.tensor([[[True, True], [True, False]]])
    torch.testing.assert_close(align_scale_shift(torch.ones(1, 2, 2), target, mask), torch.full((1, 2, 2), 3.0))


def test_depth_metrics_reference_values():
    gt = torch.ones(1, 2, 2)
    pred = torch.tensor([[[1.0, 1.1], [2.0, 0.5]]])  # rel errors 0, 0.1, 1, 0.5; ratios 1, 1.1, 2, 2
    m = depth_metrics(pred, gt, torch.ones(1, 2, 2, dtype=torch.bool))
    assert abs(m["abs_rel"] - 0.4) < 1e-6 and abs(m["delta1"] - 0.5) < 1e-6


def test_evaluate_disparity_ignores_invalid_and_capped_pixels():
    depth = torch.tensor([[[2.0, 4.0], [500.0, 0.0]]])
    valid = torch.tensor([[[True, True], [True, False]]])
    m = evaluate_disparity(7.0 / depth.clamp_min(1) + 1.0, depth, valid, max_depth=80.0)
    assert m["abs_rel"] < 1e-5 and m["delta1"] == 1.0
