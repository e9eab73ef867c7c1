"""Depth-model adapters, table-driven across model families."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass

import pytest
import torch
import torch.nn.functional as F
from torch import nn

import tokenadapt as ta
from tokenadapt.models import (
    DepthAdapter,
    DepthAnythingAdapter,
    DPTAdapter,
    GenericAdapter,
    adapter_for,
    as_adapter,
    base,
    load_depth_model,
    register_adapter,
    registered_adapters,
)
from tokenadapt_lab.tiny import TimmDepth, depth_anything, dpt_dinov2, dpt_hybrid, dpt_large, lively


@dataclass
class Case:
    name: str
    build: Callable[[], nn.Module]
    adapter: type[DepthAdapter]
    patch: int
    kind: str
    size: tuple[int, int]  # a valid, non-square size
    norm: tuple[tuple[float, float, float], tuple[float, float, float]]  # (mean, std)


IMAGENET = ((0.485, 0.456, 0.406), (0.229, 0.224, 0.225))
HALF = ((0.5, 0.5, 0.5), (0.5, 0.5, 0.5))
HF_CASES = [
    Case("depth-anything-relative", depth_anything, DepthAnythingAdapter, 14, "disparity", (28, 42), IMAGENET),
    Case("depth-anything-v2-metric", lambda: depth_anything(metric=True), DepthAnythingAdapter, 14, "depth",
         (42, 28), IMAGENET),
    Case("depth-anything-giant-swiglu", lambda: depth_anything(swiglu=True), DepthAnythingAdapter, 14,
         "disparity", (28, 56), IMAGENET),
    Case("dpt-large", dpt_large, DPTAdapter, 8, "disparity", (32, 48), HALF),
    Case("dpt-hybrid", dpt_hybrid, DPTAdapter, 16, "disparity", (32, 48), HALF),
    Case("dpt-dinov2-backbone", dpt_dinov2, DPTAdapter, 14, "disparity", (28, 42), HALF),
]
CASES = HF_CASES + [
    Case("generic-timm", lambda: GenericAdapter(TimmDepth()).model, GenericAdapter, 16, "disparity", (32, 48),
         IMAGENET),
]


def _adapter(case: Case) -> DepthAdapter:
    model = lively(case.build())
    return GenericAdapter(model) if case.adapter is GenericAdapter else adapter_for(model)


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_adapter_describes_model(case: Case) -> None:
    adapter = _adapter(case)
    assert type(adapter) is case.adapter
    assert (adapter.patch_size, adapter.output_kind) == (case.patch, case.kind)
    assert (adapter.mean, adapter.std) == case.norm
    blocks = adapter.blocks
    model_modules = {id(m) for m in adapter.model.modules()}
    assert len(blocks) in (2, 4) and all(id(b) in model_modules for b in blocks)
    assert len({id(b) for b in blocks}) == len(blocks)


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_prediction_shape_and_gradient(case: Case) -> None:
    adapter = _adapter(case)
    images = torch.rand(1, 3, *case.size, generator=torch.Generator().manual_seed(0)).requires_grad_()  # fixed: a metric head can saturate on some draws
    out = adapter(images)
    assert out.shape == (1, *case.size) and torch.isfinite(out).all()
    out.mean().backward()  # the trainer backpropagates through the adapter
    assert images.grad is not None and images.grad.abs().sum() > 0


@pytest.mark.parametrize("case", HF_CASES, ids=lambda c: c.name)
def test_matches_the_models_own_forward(case: Case) -> None:
    # At a square size every HF model accepts, the adapter equals model(pixel_values) resized.
    adapter = _adapter(case)
    side = 2 * case.patch if case.patch != 8 else 32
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
    tokens = ta.add_calibration_tokens(adapter.model, m=2, blocks=adapter.blocks, init_std=1.0)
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
    model = lively(case.build())
    model.save_pretrained(tmp_path)
    (tmp_path / "preprocessor_config.json").write_text(json.dumps({"image_mean": [0.1, 0.2, 0.3],
                                                                   "image_std": [0.4, 0.5, 0.6]}))
    adapter = load_depth_model(tmp_path)
    assert type(adapter) is case.adapter and not adapter.model.training
    assert adapter.mean == (0.1, 0.2, 0.3) and adapter.std == (0.4, 0.5, 0.6)
    images = torch.rand(1, 3, *case.size)
    expected = type(adapter).from_model(model, mean=(0.1, 0.2, 0.3), std=(0.4, 0.5, 0.6))
    with torch.no_grad():
        torch.testing.assert_close(adapter(images), expected(images))
    assert type(as_adapter(str(tmp_path))) is case.adapter  # what evaluate(model=path) and predict use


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
