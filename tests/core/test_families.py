"""One test body per property, run across every supported model family."""

import copy

import pytest
import torch
from families import CASE_IDS, CASES, outputs

import tokenadapt as ta


def _no_grad_outputs(model, images):
    with torch.no_grad():
        return outputs(model, images)


@pytest.mark.parametrize("case", CASES, ids=CASE_IDS)
def test_off_and_remove_are_bit_exact_and_state_dict_is_untouched(case):
    model, images = case.make()
    base = _no_grad_outputs(model, images)
    state = {k: v.clone() for k, v in model.state_dict().items()}

    tokens = ta.add_calibration_tokens(model, m=3)
    assert tokens.num_blocks == case.num_blocks and tokens.dim == case.dim
    on = _no_grad_outputs(model, images)
    with tokens.disabled():
        off = _no_grad_outputs(model, images)
    patched_state = model.state_dict()

    assert [o.shape for o in on] == [b.shape for b in base]  # every exposed feature keeps its shape
    assert not torch.equal(on[0], base[0])
    assert all(torch.equal(a, b) for a, b in zip(off, base))
    assert list(patched_state) == list(state)
    assert all(torch.equal(patched_state[k], state[k]) for k in state)

    tokens.remove()
    assert all(torch.equal(a, b) for a, b in zip(_no_grad_outputs(model, images), base))
    assert ta.get_calibration_tokens(model) is None
    assert all(p.requires_grad for p in model.parameters())


@pytest.mark.parametrize("case", CASES, ids=CASE_IDS)
def test_save_load_round_trip_gives_identical_outputs(case, tmp_path):
    model, images = case.make()
    tokens = ta.add_calibration_tokens(model, layers=[0, -1], m=2, generator=torch.Generator().manual_seed(3))
    expected = _no_grad_outputs(model, images)
    size = tokens.save(tmp_path / "t.safetensors", metadata={"camera": case.name})

    fresh, _ = case.make()
    loaded = ta.load_calibration_tokens(fresh, tmp_path / "t.safetensors")
    assert loaded.config("default").layers == (0, case.num_blocks - 1)
    assert all(torch.equal(a, b) for a, b in zip(_no_grad_outputs(fresh, images), expected))
    assert ta.read_metadata(tmp_path / "t.safetensors") == {"camera": case.name}
    assert size <= 2 * 2 * case.dim * 4 + 4096


@pytest.mark.parametrize("case", CASES, ids=CASE_IDS)
def test_only_tokens_get_gradients(case):
    model, images = case.make()
    tokens = ta.add_calibration_tokens(model, m=2)
    outputs(model, images)[0].square().mean().backward()
    grad = tokens["default"].grad
    assert grad is not None and grad.abs().sum() > 0
    assert all(p.grad is None for n, p in model.named_parameters() if not n.startswith("_tokenadapt."))


@pytest.mark.parametrize("case", CASES, ids=CASE_IDS)
def test_mixed_camera_batch_matches_each_sample_alone(case):
    model, images = case.make(batch=3)
    tokens = ta.add_calibration_tokens(model, m=2, name="cam_a", generator=torch.Generator().manual_seed(1))
    ta.add_calibration_tokens(model, m=4, layers=[1], name="cam_b", generator=torch.Generator().manual_seed(2))
    selection = ["cam_a", None, "cam_b"]
    tokens.use(selection)
    mixed = _no_grad_outputs(model, images)[0]
    for i, name in enumerate(selection):
        tokens.use(name)
        alone = _no_grad_outputs(model, images[i : i + 1])[0]
        torch.testing.assert_close(mixed[i : i + 1], alone, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("case", [c for c in CASES if c.name in ("timm-vit", "hf-dinov2", "hf-depth-anything")], ids=lambda c: c.name)
def test_deepcopy_carries_independent_tokens(case):
    model, images = case.make()
    tokens = ta.add_calibration_tokens(model, m=2)
    clone = copy.deepcopy(model)
    clone_tokens = ta.get_calibration_tokens(clone)
    assert clone_tokens is not tokens
    torch.testing.assert_close(_no_grad_outputs(clone, images)[0], _no_grad_outputs(model, images)[0], rtol=0, atol=0)
    with torch.no_grad():
        clone_tokens["default"].add_(1.0)
    assert not torch.equal(_no_grad_outputs(clone, images)[0], _no_grad_outputs(model, images)[0])
    clone_tokens.remove()
    assert ta.get_calibration_tokens(model) is tokens
