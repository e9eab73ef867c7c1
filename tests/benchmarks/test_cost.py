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
# The dpt-beit-l and depth-pro layouts at toy size; Depth Pro: tiles of 32 at scales 0.5 and 1 (input 64x64).
BEIT = dict(family="dpt-beit", hidden=32, depth=2, heads=2, out=[1, 2], neck=[16, 32], fusion=16, patch=8, image=32)
DEPTH_PRO = dict(family="depth-pro", hidden=32, depth=2, heads=2, patch=8, image=32, fov=True,
                 config=dict(scaled_images_ratios=[0.5, 1.0], scaled_images_overlap_ratios=[0.0, 0.25],
                             scaled_images_feature_dims=[16, 16], intermediate_hook_ids=[1, 0],
                             intermediate_feature_dims=[16, 16], fusion_hidden_size=16))


@pytest.mark.parametrize("family", ["da", "dpt"])
def test_measure_counts_tokens_and_keeps_fused_attention(family):
    adapter = overhead.build(TINY[family], image_size=28 if family == "da" else 32)
    r = overhead.measure(adapter, adapter.valid_size(28, 42), m=4, rounds=2)
    assert r["params"]["on"] - r["params"]["base"] == 2 * 4 * 32 * 4  # L * M * F * 4 bytes
    assert r["flops"]["off"] == r["flops"]["base"] < r["flops"]["on"]
    assert r["sdpa_calls"] == {"base": 2, "off": 2, "on": 2}
    assert r["off_same_ops_as_base"]


@pytest.mark.parametrize("spec, size, layers, sequence", [
    (BEIT, (32, 48), 2, "25"),  # 4 x 6 patches + CLS
    (DEPTH_PRO, (64, 64), 6, "17 in each of 5 tiles + image + FOV"),  # patch, image and FOV encoders; 1 + 2 x 2 tiles
])
def test_real_size_layouts_keep_fused_attention_and_the_untouched_ops(spec, size, layers, sequence):
    adapter = overhead.build(spec)
    assert overhead.sizes_for(spec) == [(32, 32) if spec is BEIT else (64, 64)]
    r = overhead.measure(adapter, size, m=4, rounds=1)
    assert r["blocks"] == layers and r["params"]["on"] - r["params"]["base"] == layers * 4 * 32 * 4
    assert r["flops"]["off"] == r["flops"]["base"] < r["flops"]["on"]
    assert r["sdpa_calls"] == dict.fromkeys(overhead.VARIANTS, layers)  # one fused call per layer: tiles are a batch
    assert r["off_same_ops_as_base"] and r["off_equals_base"]
    assert overhead.sequence(adapter, spec, size) == sequence


def test_eager_beit_attention_is_counted_and_reported_not_hidden():
    adapter = overhead.build({**BEIT, "attn": "eager"})
    r = overhead.measure(adapter, (32, 32), m=4, rounds=1)
    assert r["sdpa_calls"] == dict.fromkeys(overhead.VARIANTS, 0)
    assert r["softmax_calls"] == dict.fromkeys(overhead.VARIANTS, 2)
    assert r["flops"]["off"] == r["flops"]["base"] < r["flops"]["on"] and r["off_same_ops_as_base"]


def test_depth_pro_refuses_a_size_other_than_its_own(monkeypatch, capsys):
    with pytest.raises(ValueError, match=r"size 48x48: Depth Pro runs at one input size, 64x64.*use 64x64"):
        overhead.build(DEPTH_PRO, image_size=48)
    with pytest.raises(ValueError, match="size 64x96"):
        overhead.sizes_for(DEPTH_PRO, [(64, 64), (64, 96)])
    assert overhead.sizes_for(DEPTH_PRO, [(64, 64)], all_sizes=True) == [(64, 64)]
    monkeypatch.setitem(overhead.MODELS, "tiny-depth-pro", DEPTH_PRO)
    with pytest.raises(SystemExit) as exc:
        overhead.parse_args(["--device", "cpu", "--models", "da2-s", "tiny-depth-pro", "--sizes", "518x518"])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "--models tiny-depth-pro --sizes: size 518x518" in err and "use 64x64" in err


@pytest.mark.parametrize("spec, cells", [
    (DEPTH_PRO, ["64x64 (17 in each of 5 tiles + image + FOV)", "6144 (= 6144)", "6/6/6", "True"]),
    ({**BEIT, "attn": "eager"}, ["32x32 (17)", "2048 (= 2048)", "0/0/0 (softmax 2/2/2)", "True"]),
])
def test_cpu_table_row_names_the_sequences_and_the_attention_kernel(monkeypatch, capsys, spec, cells):
    """The printed row: Depth Pro's per-tile sequences, token bytes of m = 8 on every layer, the attention kernel."""
    monkeypatch.setitem(overhead.MODELS, "tiny", spec)
    overhead.main(["--device", "cpu", "--models", "tiny", "--rounds", "1", "--release-memory"])
    row = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| tiny |")]
    assert len(row) == 1 and set(cells) <= {c.strip() for c in row[0].split("|")}


def test_real_size_specs_mirror_the_released_configs():
    """The configs the two real-size specs build (no model: built at full size it would take seconds and GBs)."""
    config = overhead._depth_pro_config(overhead.MODELS["depth-pro"])
    assert overhead.native_size("depth-pro") == (1536, 1536) and config.use_fov_model
    for encoder in (config.patch_model_config, config.image_model_config, config.fov_model_config):
        assert (encoder.hidden_size, encoder.num_hidden_layers, encoder.patch_size, encoder.image_size) == (1024, 24, 16, 384)
    assert overhead.sizes_for("dpt-beit-l") == [(512, 512)] and overhead.sizes_for("dpt-l") == [(518, 518)]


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
