"""benchmarks/zero_shot.py: the alignment on inverse ray distance, the priors' fit and the scores."""

import importlib.util
from pathlib import Path

import torch

_PATH = Path(__file__).resolve().parents[2] / "benchmarks" / "zero_shot.py"
_spec = importlib.util.spec_from_file_location("zero_shot", _PATH)
zero_shot = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(zero_shot)


def test_alignment_recovers_an_affine_inverse_depth_exactly():
    raydist = 1 + 9 * torch.rand(2, 6, 5)
    mask = torch.rand(2, 6, 5) > 0.3
    pred = torch.where(mask, 0.25 / raydist - 3.0, torch.randn(2, 6, 5) * 100)  # junk off the mask is ignored
    aligned = zero_shot.align_on_inverse_raydist(pred, raydist, mask)
    torch.testing.assert_close(aligned[mask], 1 / raydist[mask], rtol=1e-4, atol=1e-5)
    scores = zero_shot.raydist_scores(aligned, raydist, mask, max_depth=80.0)
    assert scores["abs_rel"] < 1e-4 and scores["delta1"] == 1.0 and scores["images"] == 2


def test_ramp_prior_fits_a_ramp_and_bowl_and_hand_computed_scores():
    basis = zero_shot.ramp_bowl_basis(1, 8, 8)
    inv = 0.5 + 0.1 * basis[:, 1] + 0.05 * basis[:, 2]
    mask = torch.ones(1, 8, 8, dtype=torch.bool)
    fitted = zero_shot.fit_least_squares(basis, 1 / inv, mask)
    torch.testing.assert_close(fitted, inv, rtol=1e-5, atol=1e-6)
    # Hand-computed: a prediction of 2 m against 1 m and 4 m gives AbsRel (1 + 0.5) / 2 and delta1 0.
    gt, m = torch.tensor([[[1.0, 4.0]]]), torch.ones(1, 1, 2, dtype=torch.bool)
    s = zero_shot.raydist_scores(torch.full((1, 1, 2), 0.5), gt, m, max_depth=80.0)
    assert abs(s["abs_rel"] - 0.75) < 1e-6 and s["delta1"] == 0.0
    capped = zero_shot.raydist_scores(torch.zeros(1, 1, 2), torch.full((1, 1, 2), 80.0), m, max_depth=80.0)
    assert capped["abs_rel"] < 1e-6  # non-positive inverse depth becomes the cap, not inf


def test_an_empty_mask_is_skipped_not_an_error():
    raydist, pred = 1 + torch.rand(2, 4, 4), torch.rand(2, 4, 4)
    mask = torch.ones(2, 4, 4, dtype=torch.bool)
    mask[1] = False
    aligned = zero_shot.align_on_inverse_raydist(pred, raydist, mask)
    assert torch.isfinite(aligned[0]).all()
    assert zero_shot.raydist_scores(aligned, raydist, mask, 80.0)["images"] == 1
