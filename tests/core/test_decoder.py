"""Decoder adapters owned by token sets: bit-exact off, gradients, files, refusals, mixed batches.

One table of model families (every family with a decoder adapter: Hugging Face Depth Anything,
DPT-Large, DPT-Hybrid, DPT with a DINOv2 backbone, and a `GenericAdapter` given ``decoder=``, the
sandbox model) times the two adapter kinds.
"""

from __future__ import annotations

import copy
import json
import warnings

import pytest
import torch
from safetensors.torch import save_file

import tokenadapt as ta
from tokenadapt.decoder import DecoderAdapters, DecoderConfig, StageForward, stage_channels
from tokenadapt.io import read_token_file
from tokenadapt.models import GenericAdapter, adapter_for
from tokenadapt.synthetic.sandbox import SandboxConfig, SandboxDepthModel
from tokenadapt_lab import tiny


def _sandbox(features: int = 16) -> GenericAdapter:
    torch.manual_seed(0)
    model = SandboxDepthModel(SandboxConfig(img_size=32, depth=2, taps=(0, 1, 1, 1), embed_dim=48, num_heads=2,
                                            features=features)).eval()
    return GenericAdapter(model, blocks=list(model.blocks), patch_size=8, mean=(0.0, 0.0, 0.0), std=(1.0, 1.0, 1.0),
                          decoder=[*model.fusion, model.head])


FAMILIES = {
    "depth_anything": (lambda: adapter_for(tiny.lively(tiny.depth_anything())), 28),
    "dpt_large": (lambda: adapter_for(tiny.lively(tiny.dpt_large())), 32),
    "dpt_hybrid": (lambda: adapter_for(tiny.lively(tiny.dpt_hybrid())), 32),
    "dpt_dinov2": (lambda: adapter_for(tiny.lively(tiny.dpt_dinov2())), 28),
    "generic_sandbox": (_sandbox, 32),
}
KINDS = ["affine", "lora"]


def _build(family: str):
    make, side = FAMILIES[family]
    adapter = make()
    x = torch.rand(3, 3, side, side, generator=torch.Generator().manual_seed(1))
    return adapter, x


def _attach(adapter, kind: str, name: str = "cam", **kw):
    return ta.add_calibration_tokens(adapter.model, m=2, name=name, blocks=adapter.blocks,
                                     decoder=adapter.decoder_stages(), decoder_kind=kind, decoder_rank=2, **kw)


def _perturb(tokens, name: str, seed: int = 0) -> None:
    """Move every parameter of the set away from its (identity) init."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in tokens.parameters_of(name):
            p.add_(torch.randn(p.shape, generator=g) * 0.2)


def _run(adapter, x):
    with torch.no_grad():
        return adapter(x)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("family", list(FAMILIES))
def test_off_is_bit_exact_and_remove_restores_the_model(family, kind):
    adapter, x = _build(family)
    untouched = copy.deepcopy(adapter)
    base = _run(untouched, x)
    tokens = _attach(adapter, kind)
    _perturb(tokens, "cam")
    on = _run(adapter, x)
    assert not torch.allclose(on, base)
    with tokens.disabled():
        assert torch.equal(_run(adapter, x), base)
    tokens.use(None)
    assert torch.equal(_run(adapter, x), base)
    tokens.use("cam")
    assert torch.equal(_run(adapter, x), on)  # back on, the same prediction
    tokens.remove()
    assert torch.equal(_run(adapter, x), base)
    after, before = adapter.model.state_dict(), untouched.model.state_dict()
    assert list(after) == list(before) and all(torch.equal(after[k], before[k]) for k in before)
    assert not any(isinstance(vars(m).get("forward"), StageForward) for m in adapter.model.modules())


@pytest.mark.parametrize("kind", KINDS)
def test_decoder_alone_leaves_the_encoder_and_its_identity_init_is_exact(kind):
    adapter, x = _build("generic_sandbox")
    base = _run(adapter, x)
    tokens = _attach(adapter, kind, with_tokens=False)
    assert not tokens.has_tokens("cam") and tokens.decoder_config("cam").kind == kind
    assert torch.equal(_run(adapter, x), base)  # scale 1 / shift 0, LoRA B = 0: the base model
    with pytest.raises(KeyError, match="holds no tokens"):
        tokens["cam"]
    assert tokens.num_parameters("cam") == tokens.decoder_config("cam").num_parameters


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("family", ["depth_anything", "dpt_large", "generic_sandbox"])
def test_gradients_reach_only_the_sets_parameters(family, kind):
    adapter, x = _build(family)
    tokens = _attach(adapter, kind)
    own = tokens.parameters_of("cam")
    assert own[0] is tokens["cam"] and len(own) > 1  # tokens first, then the decoder adapter
    adapter(x).mean().backward()
    # (not every LoRA layer is on the path: Depth Anything's first fusion layer never runs its residual unit)
    assert own[0].grad.abs().sum() > 0 and any(p.grad is not None and p.grad.abs().sum() > 0 for p in own[1:])
    ids = {id(p) for p in own}
    base = [p for p in adapter.model.parameters() if id(p) not in ids]
    assert base and all(p.grad is None for p in base)
    assert all(not p.requires_grad for p in base)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("family", list(FAMILIES))
def test_save_load_round_trip(family, kind, tmp_path):
    adapter, x = _build(family)
    fresh = copy.deepcopy(adapter)
    tokens = _attach(adapter, kind)
    _perturb(tokens, "cam")
    expected = _run(adapter, x)
    size = tokens.save(tmp_path / "cam.safetensors")
    payload = sum(p.numel() for p in tokens.parameters_of("cam")) * 4
    assert payload < size <= payload + 8192
    header, _ = read_token_file(tmp_path / "cam.safetensors")
    assert header["format_version"] == 2 and header["decoders"]["cam"] == tokens.decoder_config("cam")
    loaded = ta.load_calibration_tokens(fresh.model, tmp_path / "cam.safetensors", blocks=fresh.blocks,
                                        decoder=fresh.decoder_stages())
    assert torch.equal(_run(fresh, x), expected)
    for a, b in zip(loaded.parameters_of("cam"), tokens.parameters_of("cam"), strict=True):
        assert torch.equal(a, b)


def test_a_set_without_tokens_round_trips(tmp_path):
    adapter, x = _build("generic_sandbox")
    fresh = copy.deepcopy(adapter)
    tokens = _attach(adapter, "affine", with_tokens=False)
    _perturb(tokens, "cam")
    expected = _run(adapter, x)
    tokens.save(tmp_path / "d.safetensors")
    header, tensors = read_token_file(tmp_path / "d.safetensors")
    assert header["has_tokens"] == {"cam": False} and list(tensors) == ["decoder.cam.affine"]
    loaded = ta.load_calibration_tokens(fresh.model, tmp_path / "d.safetensors", decoder=fresh.decoder_stages())
    assert not loaded.has_tokens("cam") and torch.equal(_run(fresh, x), expected)


def _assert_untouched(adapter) -> None:
    assert ta.get_calibration_tokens(adapter.model) is None
    assert not any("forward" in vars(m) for m in adapter.model.modules())


@pytest.mark.parametrize("kind", KINDS)
def test_files_that_do_not_fit_the_decoder_are_refused_and_change_nothing(kind, tmp_path):
    adapter, _ = _build("generic_sandbox")
    _attach(adapter, kind).save(tmp_path / "cam.safetensors")
    path = tmp_path / "cam.safetensors"
    wider = _sandbox(features=24)  # same encoder, a wider decoder
    with pytest.raises(ValueError, match=r"decoder adapter is for 5 stages of widths \[16, 16, 16, 16, 1\].*24"):
        ta.load_calibration_tokens(wider.model, path, decoder=wider.decoder_stages())
    _assert_untouched(wider)
    other = _sandbox()
    with pytest.raises(ValueError, match="5 stages.*has 4"):
        ta.load_calibration_tokens(other.model, path, decoder=other.decoder_stages()[:4])
    with pytest.raises(ValueError, match="holds a decoder adapter; pass decoder="):
        ta.load_calibration_tokens(other.model, path)
    _assert_untouched(other)


def test_corrupt_decoder_tensors_are_refused(tmp_path):
    adapter, _ = _build("generic_sandbox")
    tokens = _attach(adapter, "affine")
    tokens.save(tmp_path / "cam.safetensors")
    raw = (tmp_path / "cam.safetensors").read_bytes()
    n = int.from_bytes(raw[:8], "little")
    meta = json.loads(raw[8 : 8 + n])["__metadata__"]
    _, tensors = read_token_file(tmp_path / "cam.safetensors")
    for key, bad in [("decoder.cam.affine", torch.ones(2, 5)), ("decoder.cam.extra", torch.ones(3))]:
        broken = dict(tensors)
        broken[key] = bad
        save_file(broken, tmp_path / "bad.safetensors", metadata=meta)
        with pytest.raises(ta.TokenFileError):
            read_token_file(tmp_path / "bad.safetensors")
    broken = dict(tensors)
    broken["decoder.cam.affine"] = torch.full_like(tensors["decoder.cam.affine"], float("nan"))
    save_file(broken, tmp_path / "nan.safetensors", metadata=meta)
    with pytest.raises(ta.TokenFileError, match="NaN"):
        read_token_file(tmp_path / "nan.safetensors")


@pytest.mark.parametrize("family", ["depth_anything", "generic_sandbox"])
def test_affine_mixed_batches_give_each_sample_its_own_set(family):
    adapter, x = _build(family)
    tokens = _attach(adapter, "affine", name="a")
    _perturb(tokens, "a", seed=1)
    ta.add_calibration_tokens(adapter.model, m=2, name="b", decoder_kind="affine")  # the same stages
    _perturb(tokens, "b", seed=2)
    singles = []
    for name, row in (("a", 0), (None, 1), ("b", 2)):
        tokens.use(name)
        singles.append(_run(adapter, x[row : row + 1]))
    tokens.use(["a", None, "b"])
    mixed = _run(adapter, x)
    for row, single in enumerate(singles):  # batch-size-dependent kernels: equal to float rounding
        torch.testing.assert_close(mixed[row : row + 1], single, rtol=1e-4, atol=1e-4 * single.abs().max().item())
    with pytest.raises(ValueError, match="3 per-sample selections but the decoder sees 2"):
        tokens.decoder.run_stage(0, torch.zeros(2, tokens.decoder.channels[0], 4, 4))


def test_lora_refuses_mixed_batches_and_switches_between_sets():
    adapter, x = _build("generic_sandbox")
    tokens = _attach(adapter, "lora", name="l1")
    _perturb(tokens, "l1", seed=1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a second set is no "multiple adapters" surprise to the user
        ta.add_calibration_tokens(adapter.model, m=2, name="l2", decoder_kind="lora", decoder_rank=2)
    _perturb(tokens, "l2", seed=2)
    tokens.use("l1")
    first = _run(adapter, x)
    with pytest.raises(ValueError, match=r"\['l1'\] carry a lora decoder adapter.*not per sample"):
        tokens.use(["l1", None, "l1"])
    assert tokens.active == "l1"  # the refused selection changed nothing
    tokens.use(["l1", "l1", "l1"])  # one set for the whole batch is fine
    assert torch.equal(_run(adapter, x), first)
    tokens.use("l2")
    assert not torch.allclose(_run(adapter, x), first)
    tokens.use("l1")
    assert torch.equal(_run(adapter, x), first)


def test_deleting_sets_and_deepcopy():
    adapter, x = _build("generic_sandbox")
    base = _run(adapter, x)
    tokens = _attach(adapter, "lora", name="l1")
    _perturb(tokens, "l1")
    on = _run(adapter, x)
    twin = copy.deepcopy(adapter)
    assert torch.equal(_run(twin, x), on)
    ta.get_calibration_tokens(twin.model).remove()  # the copy's adapters are its own
    assert torch.equal(_run(twin, x), base) and torch.equal(_run(adapter, x), on)
    tokens.delete_set("l1")  # the last lora set: PEFT's layers are unwrapped
    assert torch.equal(_run(adapter, x), base)
    assert not any(type(m).__module__.startswith("peft") for m in adapter.model.modules())


def test_bad_arguments_fail_before_the_model_changes():
    adapter, _ = _build("generic_sandbox")
    model = adapter.model
    with pytest.raises(ValueError, match="needs decoder="):
        ta.add_calibration_tokens(model, blocks=adapter.blocks, decoder_kind="affine")
    with pytest.raises(ValueError, match="without decoder_kind"):
        ta.add_calibration_tokens(model, blocks=adapter.blocks, decoder=adapter.decoder_stages())
    with pytest.raises(ValueError, match="decoder_kind='wide'"):
        ta.add_calibration_tokens(model, blocks=adapter.blocks, decoder=adapter.decoder_stages(), decoder_kind="wide")
    with pytest.raises(ValueError, match="hold no Conv2d or Linear"):
        ta.add_calibration_tokens(model, blocks=adapter.blocks, decoder=[torch.nn.ReLU()], decoder_kind="lora",
                                  decoder_channels=[4])
    with pytest.raises(ValueError, match="lists a stage twice"):
        ta.add_calibration_tokens(model, blocks=adapter.blocks, decoder=[model.head, model.head], decoder_kind="affine")
    _assert_untouched(adapter)


def test_stage_channels_and_config_round_trip():
    assert stage_channels(torch.nn.Linear(3, 7)) == 7
    with pytest.raises(ValueError, match="pass decoder_channels="):
        stage_channels(torch.nn.ReLU())
    cfg = DecoderConfig("lora", (8, 1), 4, 4.0, ((0, 0, (8, 3, 3, 3)), (1, 0, (1, 8))))
    assert DecoderConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    assert cfg.num_parameters == 4 * (27 + 8) + 4 * (8 + 1)
    with pytest.raises(ValueError, match="rank=0"):
        DecoderConfig("lora", (8,), 0, 0.0, ((0, 0, (8, 3)),))
    with pytest.raises(ValueError, match="unknown keys"):
        DecoderConfig.from_dict({**cfg.to_dict(), "path": "neck.0"})


def test_a_stage_returning_the_wrong_width_is_named():
    adapter, x = _build("generic_sandbox")
    model = adapter.model
    tokens = ta.add_calibration_tokens(model, blocks=adapter.blocks, decoder=[model.head], decoder_kind="affine",
                                       decoder_channels=[3])
    with pytest.raises(ValueError, match=r"decoder stage 0 returned \(3, 1, 32, 32\).*expects \(B, 3, ...\)"):
        _run(adapter, x)
    tokens.remove()


def test_stages_of_another_models_adapters_are_refused():
    adapter, _ = _build("generic_sandbox")
    DecoderAdapters(adapter.decoder_stages(), adapter.model)  # someone else's adapters on these stages
    with pytest.raises(ValueError, match="already carries a decoder adapter"):
        _attach(adapter, "affine")


def test_insert_set_checks_decoder_tensors_before_acting():
    adapter, _ = _build("generic_sandbox")
    tokens = _attach(adapter, "affine")
    cfg = tokens.new_config("other", None, 2, "layerwise", "normal", 0.02)
    with pytest.raises(ValueError, match=r"decoder tensors \{'affine': \(2, 3\)\}; its config says \{'affine': \(2, 65\)\}"):
        tokens.insert_set(cfg, None, tokens.decoder_config("cam"), {"affine": torch.ones(2, 3)})
    assert tokens.names == ["cam"] and tokens.decoder.config("other") is None


def test_lora_without_peft_names_the_extra(monkeypatch):
    adapter, _ = _build("generic_sandbox")
    monkeypatch.setitem(__import__("sys").modules, "peft", None)  # as if PEFT were not installed
    with pytest.raises(ImportError, match=r"pip install 'tokenadapt\[peft\]'"):
        _attach(adapter, "lora")
    _assert_untouched(adapter)
    _attach(adapter, "affine")  # the affine adapter needs nothing beyond the core


@pytest.mark.parametrize("kind", KINDS)
def test_a_patched_model_pickles_with_its_adapters(kind):
    import pickle

    adapter, x = _build("generic_sandbox")
    tokens = _attach(adapter, kind)
    _perturb(tokens, "cam")
    on = _run(adapter, x)
    clone = pickle.loads(pickle.dumps(adapter.model))
    assert torch.equal(_run(GenericAdapter(clone, blocks=list(clone.blocks), patch_size=8, mean=(0.0, 0.0, 0.0),
                                           std=(1.0, 1.0, 1.0)), x), on)
    ta.get_calibration_tokens(clone).use(None)
    tokens.use(None)
    assert torch.equal(clone(x), adapter.model(x))
