"""tokenadapt_lab.probes and sandbox_train.fit: the convolutional probe trains with the sandbox's recipe, reproducibly."""

import dataclasses

import pytest
import torch

from tokenadapt_lab.probes import ConvUNetProbe
from tokenadapt_lab.sandbox_train import SandboxTrainConfig, fit, training_set


def test_probe_maps_any_size_to_non_negative_disparity_and_refuses_bad_widths():
    out = ConvUNetProbe((8, 16, 24)).eval()(torch.rand(2, 3, 20, 28))
    assert out.shape == (2, 20, 28) and bool((out >= 0).all())
    for bad in [(8,), (8, 12), (0, 16)]:
        with pytest.raises(ValueError, match="multiple of 8"):
            ConvUNetProbe(bad)


def test_fit_is_reproducible_and_moves_the_weights():
    cfg = dataclasses.replace(SandboxTrainConfig(), image_size=16, train_images=6, val_images=2, steps=4, batch_size=2,
                              warmup=1, log_every=2, families=("room", "clutter"))
    train, val = training_set(cfg).stack(), training_set(cfg, "val").stack()
    states, logs = [], []
    for _ in range(2):
        torch.manual_seed(0)
        model = ConvUNetProbe((8, 16))
        start = {k: v.clone() for k, v in model.state_dict().items()}
        loss = fit(model, train, val, cfg, log=logs.append)
        assert loss > 0 and torch.isfinite(torch.tensor(loss))
        states.append(model.state_dict())
    assert all(torch.equal(states[0][k], states[1][k]) for k in states[0])  # same seed, same weights
    assert not torch.equal(states[0]["head.weight"], start["head.weight"])
    assert sum("val AbsRel" in line for line in logs) == 4  # steps 2 and 4, twice
