"""Depth-model adapters, table-driven across model families."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import torch
import torch.nn.functional as F
from adapter_cases import CASES, REFUSALS, Case
from torch import nn

import tokenadapt as ta
from tokenadapt.models import (
    DepthAdapter,
    DepthAnythingAdapter,
    GenericAdapter,
    adapter_for,
    as_adapter,
    base,
    load_depth_model,
    register_adapter,
    registered_adapters,
)
from tokenadapt_lab.tiny import depth_anything

HF_CASES = [c for c in CASES if c.hf]
OWN_FORWARD = [c for c in HF_CASES if c.side is not None]


def _adapter(case: Case) -> DepthAdapter:
    model = case.make()
    return GenericAdapter(model) if not case.hf else adapter_for(model)


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_adapter_describes_model(case: Case) -> None:
    adapter = _adapter(case)
    assert type(adapter).__name__ == case.adapter
    assert (adapter.patch_size, adapter.output_kind) == (case.patch, case.kind)
    assert (adapter.mean, adapter.std) == case.norm
    blocks = adapter.blocks
    model_modules = {id(m) for m in adapter.model.modules()}
    assert len(blocks) in (2, 4, 6) and all(id(b) in model_modules for b in blocks)
    assert len({id(b) for b in blocks}) == len(blocks)


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_prediction_shape_and_gradient(case: Case) -> None:
    adapter = _adapter(case)
    images = torch.rand(1, 3, *case.size, generator=torch.Generator().manual_seed(0)).requires_grad_()  # fixed: a metric head can saturate on some draws
    out = adapter(images)
    assert out.shape == (1, *case.size) and torch.isfinite(out).all()
    out.mean().backward()  # the trainer backpropagates through the adapter
    assert images.grad is not None and images.grad.abs().sum() > 0


@pytest.mark.parametrize("case", OWN_FORWARD, ids=lambda c: c.name)
def test_matches_the_models_own_forward(case: Case) -> None:
    # At a square size every HF model accepts, the adapter equals model(pixel_values) resized.
    adapter = _adapter(case)
    side = case.side
    images = torch.rand(2, 3, side, side, generator=torch.Generator().manual_seed(1))
    mean, std = (torch.tensor(v).view(1, 3, 1, 1) for v in case.norm)
    with torch.no_grad():
        reference = adapter.model(pixel_values=(images - mean) / std).predicted_depth
        reference = F.interpolate(reference[:, None], size=(side, side), mode="bilinear", align_corners=False)[:, 0]
        ours = adapter(images)
    assert reference.std() > 1e-4  # a live model, so the comparison means something
    torch.testing.assert_close(ours, reference)


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_bad_size_names_nearest_valid_sizes(case: Case) -> None:
    adapter = _adapter(case)
    p = case.patch
    if p == 1:  # any size fits (the adapter resizes to the model's own)
        assert adapter(torch.rand(1, 3, 31, 33)).shape == (1, 31, 33)
        return
    with pytest.raises(ValueError, match=rf"multiples of the patch size {p}.*width {2 * p + 1} -> {2 * p} or {3 * p}"):
        adapter(torch.rand(1, 3, 2 * p, 2 * p + 1))
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        adapter(torch.rand(3, 2 * p, 2 * p))


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_blocks_take_calibration_tokens(case: Case) -> None:
    adapter = _adapter(case)
    images = torch.rand(1, 3, *case.size)
    with torch.no_grad():
        base = adapter(images)
    tokens = ta.add_calibration_tokens(adapter.model, m=2, init_std=1.0)  # the backend finds the blocks
    assert tokens.blocks == tuple(adapter.blocks) and tokens.family != "explicit"
    try:
        with torch.no_grad():
            tuned = adapter(images)
            with tokens.disabled():
                disabled = adapter(images)
    finally:
        tokens.remove()
    assert tuned.shape == base.shape and not torch.allclose(tuned, base)
    torch.testing.assert_close(disabled, base, rtol=0, atol=0)


@pytest.mark.parametrize("case", HF_CASES, ids=lambda c: c.name)
def test_load_depth_model_from_local_directory(case: Case, tmp_path) -> None:
    model = case.make()
    model.save_pretrained(tmp_path)
    (tmp_path / "preprocessor_config.json").write_text(json.dumps({"image_mean": [0.1, 0.2, 0.3],
                                                                   "image_std": [0.4, 0.5, 0.6]}))
    adapter = load_depth_model(tmp_path)
    assert type(adapter).__name__ == case.adapter and not adapter.model.training
    assert adapter.mean == (0.1, 0.2, 0.3) and adapter.std == (0.4, 0.5, 0.6)
    images = torch.rand(1, 3, *case.size)
    expected = type(adapter).from_model(model, mean=(0.1, 0.2, 0.3), std=(0.4, 0.5, 0.6))
    with torch.no_grad():
        torch.testing.assert_close(adapter(images), expected(images))
    assert type(as_adapter(str(tmp_path))).__name__ == case.adapter  # what evaluate(model=path) and predict use


@pytest.mark.parametrize("refusal", REFUSALS, ids=lambda r: r.name)
def test_refused_layouts_name_the_reason(refusal, tmp_path) -> None:
    refusal.build().save_pretrained(tmp_path)
    with pytest.raises(TypeError, match=refusal.match):
        load_depth_model(tmp_path)


def test_prompt_depth_is_optional() -> None:
    adapter = _adapter(next(c for c in CASES if c.name == "prompt-depth-anything"))
    images = adapter.normalize(torch.rand(1, 3, 28, 42))
    prompt = torch.rand(1, 1, 8, 12) * 4 + 1  # metres, e.g. a phone's LiDAR
    with torch.no_grad():
        alone = adapter.forward_normalized(images)
        prompted = adapter.forward_normalized(images, prompt)
    assert alone.shape == prompted.shape and not torch.allclose(alone, prompted)


def test_depth_pro_token_order_is_patch_image_fov() -> None:
    model = next(c for c in CASES if c.name == "depth-pro-fov").make()
    blocks = adapter_for(model).blocks
    encoders = [model.depth_pro.encoder.patch_encoder, model.depth_pro.encoder.image_encoder, model.fov_model.fov_encoder]
    expected = [layer for encoder in encoders for layer in encoder.model.encoder.layer]
    assert [id(b) for b in blocks] == [id(b) for b in expected]


def test_load_depth_model_errors(tmp_path, monkeypatch) -> None:
    with pytest.raises(FileNotFoundError, match="only from disk"):
        load_depth_model(tmp_path / "depth-anything/Depth-Anything-V2-Small-hf")
    (tmp_path / "config.json").write_text("{}")
    monkeypatch.setitem(sys.modules, "transformers", None)  # as if it were not installed
    with pytest.raises(ImportError, match=r"tokenadapt\[hf\]"):
        load_depth_model(tmp_path)


def test_importing_models_and_recipe_does_not_import_transformers() -> None:
    code = ("import sys, tokenadapt.models, tokenadapt.recipe; "
            "print('transformers' in sys.modules, 'timm' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]


def test_unknown_model_names_class_and_supported() -> None:
    with pytest.raises(TypeError, match=r"Conv2d.*DPTForDepthEstimation, DepthAnythingForDepthEstimation.*GenericAdapter"):
        adapter_for(nn.Conv2d(3, 1, 1))


def test_registry_rejects_duplicates_and_matches_subclasses() -> None:
    with pytest.raises(ValueError, match="'DepthAnythingForDepthEstimation' is already registered"):
        register_adapter("DepthAnythingForDepthEstimation")(DepthAnythingAdapter)

    class MyDepthAnything(type(depth_anything())):  # a user's subclass still finds the adapter
        pass

    assert type(adapter_for(MyDepthAnything(depth_anything().config))) is DepthAnythingAdapter
    assert set(registered_adapters()) >= {"DepthAnythingForDepthEstimation", "DPTForDepthEstimation"}


def test_register_a_new_model_family() -> None:
    class PlainDepth(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.blocks = nn.ModuleList([nn.Identity(), nn.Identity()])

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return x.mean(1)

    @register_adapter("PlainDepthForTest")
    class PlainAdapter(DepthAdapter):
        output_kind = "depth"

        @classmethod
        def from_model(cls, model, **kwargs):
            return cls(model, patch_size=4, **kwargs)

        @property
        def blocks(self):
            return list(self.model.blocks)

        def forward_normalized(self, pixel_values):
            return self.model(pixel_values)

    PlainDepth.__name__ = "PlainDepthForTest"
    try:
        adapter = adapter_for(PlainDepth())
        assert isinstance(adapter, PlainAdapter) and adapter(torch.rand(1, 3, 8, 12)).shape == (1, 8, 12)
    finally:
        base.unregister_adapter("PlainDepthForTest")  # leave the real registry as it was
    assert "PlainDepthForTest" not in registered_adapters()


def test_generic_adapter_needs_blocks_and_patch_for_non_timm_models() -> None:
    with pytest.raises(ValueError, match="pass patch_size"):
        GenericAdapter(nn.Conv2d(3, 1, 1))
    with pytest.raises(ValueError, match="pass blocks="):
        GenericAdapter(nn.Conv2d(3, 1, 1), patch_size=4)
    with pytest.raises(ValueError, match="output_kind='metres'"):
        GenericAdapter(nn.Conv2d(3, 1, 1), blocks=[], patch_size=4, output_kind="metres")
    adapter = GenericAdapter(nn.Conv2d(3, 1, 1), blocks=[], patch_size=4, output_kind="depth")
    assert adapter(torch.rand(2, 3, 8, 8)).shape == (2, 8, 8)
