"""The synthetic experiment harness end to end at toy size (the demo and paper tables run it big)."""

import torch

from tokenadapt.synthetic import SandboxConfig, SandboxDepthModel
from tokenadapt_lab import experiment as ex


def test_variants_train_and_score_without_touching_the_base_model():
    torch.manual_seed(0)
    model = SandboxDepthModel(SandboxConfig(depth=2, taps=(0, 1, 1, 1), embed_dim=48, num_heads=2)).eval()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    cfg = ex.ExperimentConfig(train_images=8, test_images=2, steps=2, batch_size=4)
    train_set = ex.make_train_set(cfg)
    tests = ex.make_test_sets(cfg, kinds=["perspective", "kb-paper"])
    assert sorted(tests) == ["room/kb-paper", "room/perspective", "street/kb-paper", "street/perspective"]
    assert all(t.images.shape == (2, 3, 64, 64) for t in tests.values())

    results = {v: ex.run_variant(v, model, train_set, tests, cfg) for v in ("base", "tokens", "rectify", "finetune")}
    for per_test in results.values():
        assert set(per_test) == set(tests)
        assert all(0 <= m["delta1"] <= 1 and m["abs_rel"] >= 0 for m in per_test.values())
    # tokens are off on perspective images: the same numbers as the base model
    assert results["tokens"]["room/perspective"] == results["base"]["room/perspective"]
    assert results["rectify"]["room/kb-paper"]["covered"] <= 1.0
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())
