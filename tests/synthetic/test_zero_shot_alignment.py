"""benchmarks/zero_shot.py: the priors' fit and the scores (by the library's protocol)."""

import importlib.util
from pathlib import Path

import torch

_PATH = Path(__file__).resolve().parents[2] / "benchmarks" / "zero_shot.py"
_spec = importlib.util.spec_from_file_location("zero_shot", _PATH)
zero_shot = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(zero_shot)


def test_an_affine_inverse_depth_scores_perfectly():
    raydist = 1 + 9 * torch.rand(2, 6, 5)
    mask = torch.rand(2, 6, 5) > 0.3
    pred = torch.where(mask, 0.25 / raydist - 3.0, torch.randn(2, 6, 5) * 100)  # junk off the mask is ignored
    scores = zero_shot.raydist_scores(pred, raydist, mask, max_depth=80.0)
    assert scores["abs_rel"] < 1e-4 and scores["delta1"] == 1.0 and scores["images"] == 2


def test_ramp_prior_fits_a_ramp_and_bowl_and_hand_computed_scores():
    basis = zero_shot.ramp_bowl_basis(1, 8, 8)
    inv = 0.5 + 0.1 * basis[:, 1] + 0.05 * basis[:, 2]
    mask = torch.ones(1, 8, 8, dtype=torch.bool)
    fitted = zero_shot.fit_least_squares(basis, 1 / inv, mask)
    torch.testing.assert_close(fitted, inv, rtol=1e-5, atol=1e-6)
    # Hand-computed: a constant prediction aligns to the mean inverse distance, (1 + 1/4) / 2 = 5/8, so
    # 1.6 m against 1 m and 4 m: AbsRel (0.6 + 0.6) / 2 = 0.6, and neither pixel within 1.25x.
    gt, m = torch.tensor([[[1.0, 4.0, 1.0, 4.0]]]), torch.ones(1, 1, 4, dtype=torch.bool)  # a fit needs > 3 pixels
    s = zero_shot.raydist_scores(torch.full((1, 1, 4), 0.3), gt, m, max_depth=80.0)
    assert abs(s["abs_rel"] - 0.6) < 1e-6 and s["delta1"] == 0.0


def test_an_empty_mask_is_skipped_not_an_error():
    raydist, pred = 1 + torch.rand(2, 4, 4), torch.rand(2, 4, 4)
    mask = torch.ones(2, 4, 4, dtype=torch.bool)
    mask[1] = False
    assert zero_shot.raydist_scores(pred, raydist, mask, 80.0)["images"] == 1
