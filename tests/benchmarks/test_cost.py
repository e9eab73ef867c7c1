"""Smoke tests: the cost benchmarks' functions on tiny random models (seconds, CPU, offline)."""

import pytest
import torch

pytest.importorskip("transformers")

import overhead
import train_cost

TINY = {
    "da": dict(family="da", hidden=32, depth=2, heads=2, out=[1, 2], neck=[16, 32], fusion=16),
    "dpt": dict(family="dpt", hidden=32, depth=2, heads=2, out=[0, 1], neck=[16, 32], fusion=16),
}


@pytest.mark.parametrize("family", ["da", "dpt"])
def test_measure_counts_tokens_and_keeps_fused_attention(family):
    adapter = overhead.build(TINY[family], image_size=28 if family == "da" else 32)
    r = overhead.measure(adapter, adapter.valid_size(28, 42), m=4, rounds=2)
    assert r["params"]["on"] - r["params"]["base"] == 2 * 4 * 32 * 4  # L * M * F * 4 bytes
    assert r["flops"]["off"] == r["flops"]["base"] < r["flops"]["on"]
    assert r["sdpa_calls"] == {"base": 2, "off": 2, "on": 2}
    assert r["off_same_ops_as_base"]


def test_lean_convs_give_the_same_token_gradients_and_save_less():
    size = (28, 28)
    grads, saved = {}, {}
    for variant in ("tokens-full-save", "tokens"):
        run = train_cost.make_run(variant, size, 2, spec=TINY["da"])
        x = train_cost.images(2, size)
        saved[variant] = train_cost.saved_bytes(run, x)["total"]
        run.optimizer.zero_grad(set_to_none=True)
        run.loss(x).backward()
        grads[variant] = run.params[0].grad.clone()
    torch.testing.assert_close(grads["tokens"], grads["tokens-full-save"], rtol=1e-4, atol=1e-7)
    assert saved["tokens"] < saved["tokens-full-save"]


def test_step_flops_finetune_backward_does_weight_gradients():
    size = (28, 28)
    x = train_cost.images(2, size)
    tok = train_cost.step_flops(train_cost.make_run("tokens", size, 2, spec=TINY["da"]), x)
    ft = train_cost.step_flops(train_cost.make_run("finetune", size, 2, spec=TINY["da"]), x)
    assert tok[0] == ft[0] or abs(tok[0] - ft[0]) / ft[0] < 0.05  # same forwards (+ tokens)
    assert tok[1] < 0.75 * ft[1]  # no weight-gradient matmuls in the token backward


def test_phases_split_the_step_and_a_warm_teacher_cache_skips_the_teacher(monkeypatch):
    monkeypatch.setattr(train_cost, "SPEC", TINY["da"])
    ph = train_cost.phases(["tokens", "tokens-cached"], (28, 28), 2, rounds=1)
    assert ph["tokens"]["teacher forward"] > 0 and ph["tokens-cached"]["teacher forward"] == 0
    for v in ph.values():
        parts = sum(t for k, t in v.items() if k != "step")
        assert abs(parts - v["step"]) < 1e-3 + 0.05 * v["step"]
