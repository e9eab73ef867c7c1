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


def test_bf16_fit_trains_and_snapshots_leave_the_run_unchanged():
    """bf16 autocast only changes the forward pass; a snapshot sees eval-mode weights and alters nothing."""
    cfg = dataclasses.replace(SandboxTrainConfig(), image_size=16, train_images=6, val_images=2, steps=4, batch_size=2,
                              warmup=1, log_every=2, families=("room", "clutter"))
    train, val = training_set(cfg).stack(), training_set(cfg, "val").stack()

    def run(cfg, **snap):
        torch.manual_seed(0)
        model = ConvUNetProbe((8, 16))
        loss = fit(model, train, val, cfg, log=lambda _: None, **snap)
        return loss, model.state_dict()

    seen: list[tuple[int, bool]] = []
    plain = run(cfg)
    snapped = run(cfg, snapshot_every=1, snapshot=lambda step, m: seen.append((step, m.training)))
    assert seen == [(1, False), (2, False), (3, False)]  # not after the last step
    assert plain[0] == snapped[0] and all(torch.equal(plain[1][k], snapped[1][k]) for k in plain[1])
    bf16 = run(dataclasses.replace(cfg, precision="bf16"))
    assert torch.isfinite(torch.tensor(bf16[0])) and bf16[1]["head.weight"].dtype == torch.float32
    assert not torch.equal(bf16[1]["head.weight"], plain[1]["head.weight"])  # it did run in other arithmetic
    with pytest.raises(ValueError, match="precision='fp16'"):
        dataclasses.replace(cfg, precision="fp16")
    with pytest.raises(ValueError, match="snapshot_every=2"):
        fit(ConvUNetProbe((8, 16)), train, val, cfg, snapshot_every=2)


def test_the_target_decides_what_fit_regresses_and_what_evaluate_scores():
    from tokenadapt_lab.sandbox_train import evaluate

    cfg = dataclasses.replace(SandboxTrainConfig(), image_size=16, train_images=6, val_images=4, steps=2, batch_size=2,
                              warmup=1, log_every=2, families=("room", "clutter"))
    val = training_set(cfg, "val").stack()

    class Oracle(torch.nn.Module):  # returns the inverse of one stored map, batch by batch
        def __init__(self, maps):
            super().__init__()
            self.maps, self.at, self.p = maps, 0, torch.nn.Parameter(torch.zeros(()))

        def forward(self, images):
            out = self.maps[self.at : self.at + images.shape[0]]
            self.at = (self.at + images.shape[0]) % self.maps.shape[0]
            return torch.where(val["valid"][: out.shape[0]], 1 / out.clamp_min(1e-3), 0.0) + 0 * self.p

    assert evaluate(Oracle(val["depth"]), val)["abs_rel"] < 1e-5
    assert evaluate(Oracle(val["raydist"]), val, target="raydist")["abs_rel"] < 1e-5
    assert evaluate(Oracle(val["depth"]), val, target="raydist")["abs_rel"] > 0.01  # z is not ray distance
    train = training_set(cfg).stack()
    states = []
    for target in ("zdepth", "raydist"):
        torch.manual_seed(0)
        model = ConvUNetProbe((8, 16))
        fit(model, train, val, dataclasses.replace(cfg, target=target), log=lambda _: None)
        states.append(model.state_dict()["head.weight"])
    assert not torch.equal(*states)  # another regression target, other weights
    with pytest.raises(ValueError, match="target='metric'"):
        dataclasses.replace(cfg, target="metric")
