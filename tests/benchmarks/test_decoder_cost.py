"""benchmarks/decoder_cost.py on tiny random models (seconds, CPU, offline)."""

import pytest
import torch

pytest.importorskip("transformers")
pytest.importorskip("peft")

import decoder_cost
import overhead
import train_cost
from bench_helpers import TINY

SIZE = (28, 28)


@pytest.fixture(scope="module")
def adapter():
    return overhead.build(TINY["da"], image_size=SIZE[0])


@pytest.mark.parametrize("kind", decoder_cost.KINDS)
def test_inference_off_is_bit_exact_and_on_changes_the_output(adapter, kind):
    r = decoder_cost.inference(TINY["da"], kind, SIZE, rounds=2, m=4, rank=2, adapter=adapter)
    assert r["off_equals_base"] and not r["on_equals_base"]
    assert r["flops"]["off"] == r["flops"]["base"] < r["flops"]["on"]
    assert r["off_same_ops_as_base"]
    assert len(r["times"]["on"]) == 2 and r["on_ratio"][0] > 0
    assert all(p.requires_grad for p in adapter.model.parameters())  # the set is gone, the flags restored
    assert ta_tokens(adapter) is None


def ta_tokens(adapter):
    from tokenadapt import get_calibration_tokens

    tokens = get_calibration_tokens(adapter.model)
    return None if tokens is None or not tokens.names else tokens


def test_the_decoder_adapter_is_on_in_the_on_variant(adapter):
    """LoRA adds convolutions (more FLOPs than tokens alone); affine changes the output of tokens alone."""
    out = {}
    x = torch.rand(1, 3, *SIZE)
    for kind in decoder_cost.KINDS:
        tokens = decoder_cost.attacher(adapter, kind, m=4, rank=2)()
        counter = torch.utils.flop_counter.FlopCounterMode(display=False)
        with torch.inference_mode(), counter:
            out[kind] = (adapter(x), counter.get_total_flops())
        tokens.remove()
    assert out["lora"][1] > out["tokens"][1] == out["affine"][1]  # FlopCounterMode counts no elementwise op
    assert not torch.equal(out["affine"][0], out["tokens"][0])
    assert not torch.equal(out["lora"][0], out["tokens"][0])


@pytest.mark.parametrize("kind", ["affine", "lora"])
def test_parameter_counts_are_the_real_trainable_count(adapter, kind):
    r = decoder_cost.set_sizes(adapter, decoder_cost.attacher(adapter, kind, m=4, rank=2))
    assert r["token_params"] == len(adapter.blocks) * 4 * TINY["da"]["hidden"]
    assert r["requires_grad"] == r["set_params"] == r["token_params"] + r["decoder_params"] > r["token_params"]
    assert r["file_bytes"] > 4 * r["set_params"]  # fp32 values plus the header
    assert all(p.requires_grad for p in adapter.model.parameters())


def test_lora_rank_scales_the_lora_parameters(adapter):
    n = {rank: decoder_cost.set_sizes(adapter, decoder_cost.attacher(adapter, "lora", 4, rank))["decoder_params"]
         for rank in (1, 3)}
    assert n[3] == 3 * n[1]


def test_training_rows_train_the_set_and_memory_child_runs(monkeypatch):
    monkeypatch.setattr(train_cost, "SPEC", TINY["da"])
    res = decoder_cost.training(decoder_cost.TRAIN_VARIANTS, SIZE, 1, ["flops", "time"], rounds=1)
    tok, aff, lora, ft = (res[v] for v in decoder_cost.TRAIN_VARIANTS)
    assert tok["trainable"] < aff["trainable"] < lora["trainable"] < ft["trainable"]
    assert tok["flops"] < lora["flops"] < ft["flops"]  # LoRA's extra convs; weight gradients
    assert all(len(r["times"]) == 1 for r in res.values())
    child = train_cost.memory_child("tokens+lora", SIZE, 1)
    assert child["peak"] > child["held"] > 0 and child["optimizer_state"] > 0


@pytest.mark.parametrize("argv", [["--rounds", "-1"], ["--batch", "0"], ["--rank", "0"], ["--m", "0"],
                                  ["--rank", "8"], ["--models", "vit-x"], ["--size", "518"]])
def test_bad_arguments_exit_with_a_message(argv, capsys):
    with pytest.raises(SystemExit) as err:
        decoder_cost.parse_args(["--device", "cpu", *argv])
    assert err.value.code == 2 and argv[0] in capsys.readouterr().err


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without a GPU")
def test_cuda_without_a_gpu_exits():
    with pytest.raises(SystemExit):
        decoder_cost.parse_args(["--device", "cuda"])


def test_an_inference_row_fills_every_column(adapter, capsys):
    r = decoder_cost.inference(TINY["da"], "affine", SIZE, rounds=0, m=4, adapter=adapter)
    decoder_cost.print_inference("tiny", "affine", r)
    row = capsys.readouterr().out.strip()
    assert row.count("|") == 16 and row.count("not timed") == 4 and "| yes | yes | not profiled |" in row
