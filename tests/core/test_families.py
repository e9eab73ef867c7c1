"""One test body per property, run across every model family (tests/core/families.py)."""

import copy

import pytest
import torch
from families import CASE_IDS, CASES, REFUSAL_IDS, REFUSALS, features

import tokenadapt as ta
from tokenadapt.patch import patched_forward


def _run(case, model, images, **flags):
    with torch.no_grad():
        return case.run(model, images, **flags)


def _features(case, model, images):
    return features(_run(case, model, images))


def _same(a, b):
    return len(a) == len(b) and all(torch.equal(x, y) for x, y in zip(a, b))


def _frozen_features(case, model, images):
    """Features of ``model`` with every parameter frozen, as `add_calibration_tokens` leaves it.

    Tokens off must equal the *frozen* base model: torch's CPU kernels may round differently when
    a weight does not require grad (seen on SigLIP's `nn.MultiheadAttention` pooling head, outside
    any patched block: 1 ulp), so the reference freezes a copy the same way.
    """
    frozen = copy.deepcopy(model).requires_grad_(False)
    return _features(case, frozen, images)


@pytest.mark.parametrize("case", CASES, ids=CASE_IDS)
def test_off_and_remove_are_bit_exact_and_state_dict_is_untouched(case):
    model, images = case.make()
    base, frozen_base = _features(case, model, images), _frozen_features(case, model, images)
    state = {k: v.clone() for k, v in model.state_dict().items()}
    flags = [p.requires_grad for p in model.parameters()]  # ViTMAE's fixed sin-cos table is frozen

    tokens = ta.add_calibration_tokens(model, m=3)
    assert tokens.num_blocks == case.num_blocks and tokens.dim == case.dim
    on = _features(case, model, images)
    with tokens.disabled():
        off = _features(case, model, images)
    patched_state = model.state_dict()

    assert [o.shape for o in on] == [b.shape for b in base]  # every exposed feature keeps its shape
    assert not torch.equal(on[0], base[0])
    assert _same(off, frozen_base)
    assert list(patched_state) == list(state)
    assert all(torch.equal(patched_state[k], state[k]) for k in state)

    tokens.remove()
    assert _same(_features(case, model, images), base)
    assert ta.get_calibration_tokens(model) is None
    assert [p.requires_grad for p in model.parameters()] == flags


@pytest.mark.parametrize("case", CASES, ids=CASE_IDS)
def test_save_load_round_trip_gives_identical_outputs(case, tmp_path):
    model, images = case.make()
    tokens = ta.add_calibration_tokens(model, layers=[0, -1], m=2, generator=torch.Generator().manual_seed(3))
    expected = _features(case, model, images)
    size = tokens.save(tmp_path / "t.safetensors", metadata={"camera": case.name})

    fresh, _ = case.make()
    loaded = ta.load_calibration_tokens(fresh, tmp_path / "t.safetensors")
    assert loaded.config("default").layers == (0, case.num_blocks - 1)
    assert _same(_features(case, fresh, images), expected)
    assert ta.read_metadata(tmp_path / "t.safetensors") == {"camera": case.name}
    assert size <= 2 * 2 * case.dim * 4 + 4096


@pytest.mark.parametrize("case", CASES, ids=CASE_IDS)
def test_only_tokens_get_gradients(case):
    model, images = case.make()
    tokens = ta.add_calibration_tokens(model, m=2)
    features(case.run(model, images))[0].square().mean().backward()
    grad = tokens["default"].grad
    assert grad is not None and grad.abs().sum() > 0
    assert all(p.grad is None for n, p in model.named_parameters() if not n.startswith("_tokenadapt."))


@pytest.mark.parametrize("case", CASES, ids=CASE_IDS)
def test_mixed_camera_batch_matches_each_sample_alone_or_refuses(case):
    model, images = case.make(batch=3)
    tokens = ta.add_calibration_tokens(model, m=2, name="cam_a", generator=torch.Generator().manual_seed(1))
    ta.add_calibration_tokens(model, m=4, layers=[1], name="cam_b", generator=torch.Generator().manual_seed(2))
    selection = ["cam_a", None, "cam_b"]
    tokens.use(selection)
    if case.mixed is not None:
        with pytest.raises(case.mixed_error, match=case.mixed):
            _features(case, model, images)
        tokens.use("cam_a")  # one camera per batch still works
        assert _features(case, model, images)[0].shape[0] == 3
        return
    mixed = _features(case, model, images)[0]
    for i, name in enumerate(selection):
        tokens.use(name)
        alone = _features(case, model, images[i : i + 1])[0]
        torch.testing.assert_close(mixed[i : i + 1], alone, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("case", [c for c in CASES if c.attentions], ids=lambda c: c.name)
def test_attention_maps_cover_the_original_sequence(case):
    model, images = case.make()
    model.set_attn_implementation("eager")  # SDPA returns no maps
    base = _run(case, model, images, attentions=True).attentions
    length = base[0].shape[-1]  # the untouched model's sequence
    assert len(base) == case.num_blocks and base[0].shape[-2] == length

    tokens = ta.add_calibration_tokens(model, m=3)
    out = _run(case, model, images, attentions=True)
    assert [a.shape for a in out.attentions] == [a.shape for a in base]
    # The tokens took part of each query's attention: the rows over the original keys sum below 1.
    assert all((a.sum(-1) < 1 - 1e-4).all() for a in out.attentions)
    assert _same(features(out)[:1], _features(case, model, images)[:1])  # asking for maps changes nothing else
    with tokens.disabled():
        assert _same(_run(case, model, images, attentions=True).attentions, base)


@pytest.mark.parametrize("case", [c for c in CASES if c.dynamic], ids=lambda c: c.name)
def test_other_input_sizes_still_work(case):
    model, images = case.make(size=case.dynamic)
    base = _frozen_features(case, model, images)
    tokens = ta.add_calibration_tokens(model, m=3)
    on = _features(case, model, images)
    with tokens.disabled():
        off = _features(case, model, images)
    assert [o.shape for o in on] == [b.shape for b in base]
    assert not torch.equal(on[0], base[0])
    assert _same(off, base)


@pytest.mark.parametrize("case", [c for c in CASES if c.name in ("timm-vit", "hf-dinov2", "hf-depth-anything", "hf-beit-relpos", "hf-dinov3")], ids=lambda c: c.name)
def test_deepcopy_carries_independent_tokens(case):
    model, images = case.make()
    tokens = ta.add_calibration_tokens(model, m=2)
    clone = copy.deepcopy(model)
    clone_tokens = ta.get_calibration_tokens(clone)
    assert clone_tokens is not tokens
    torch.testing.assert_close(_features(case, clone, images)[0], _features(case, model, images)[0], rtol=0, atol=0)
    with torch.no_grad():
        clone_tokens["default"].add_(1.0)
    assert not torch.equal(_features(case, clone, images)[0], _features(case, model, images)[0])
    clone_tokens.remove()
    assert ta.get_calibration_tokens(model) is tokens


@pytest.mark.parametrize("refusal", REFUSALS, ids=REFUSAL_IDS)
def test_refused_families_name_the_reason_and_change_nothing(refusal):
    torch.manual_seed(0)
    model = refusal.build()
    flags = [p.requires_grad for p in model.parameters()]
    with pytest.raises(NotImplementedError, match=refusal.match):
        ta.add_calibration_tokens(model)
    assert ta.get_calibration_tokens(model) is None
    assert all(patched_forward(m) is None for m in model.modules())
    assert [p.requires_grad for p in model.parameters()] == flags
