"""Every depth adapter as a tiny random model (no downloads): one table for the adapter tests,
the end-to-end CLI test and the adapter rows of docs/SUPPORT.md (scripts/support_table.py).

`CASES` take tokens (each runs the tests in test_adapters.py and the CLI recipe in
test_adapter_recipe.py); `REFUSALS` are the layouts `load_depth_model` refuses with a reason.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

IMAGENET = ((0.485, 0.456, 0.406), (0.229, 0.224, 0.225))
HALF = ((0.5, 0.5, 0.5), (0.5, 0.5, 0.5))
HIDDEN = 32


@dataclass(frozen=True)
class Case:
    """One adapter on one tiny model.

    Attributes:
        name: test id.
        classes: what a user loads (support table).
        build: the model (random weights, train mode).
        adapter: the adapter class's name.
        patch: the adapter's patch size.
        kind: its output kind.
        size: a valid non-square size.
        norm: (mean, std).
        side: a square size at which the adapter equals the model's own forward; None: not comparable.
        recipe: the CLI recipe's square training size; None: not run through the CLI.
        note: the support table's note.
    """

    name: str
    classes: str
    build: Callable[[], nn.Module]
    adapter: str
    patch: int
    kind: str
    size: tuple[int, int]
    norm: tuple[tuple[float, float, float], tuple[float, float, float]]
    side: int | None = None
    recipe: int | None = None
    note: str = ""
    hf: bool = True
    calibrate: Callable[[nn.Module], None] | None = None

    def make(self, seed: int = 0) -> nn.Module:
        """The model with lively random weights (`tokenadapt_lab.tiny.lively`), eval mode."""
        from tokenadapt_lab.tiny import lively

        torch.manual_seed(seed)
        model = lively(self.build(), seed)
        if self.calibrate is not None:
            with torch.no_grad():
                self.calibrate(model)
        return model


@dataclass(frozen=True)
class Refusal:
    name: str
    classes: str
    build: Callable[[], nn.Module]
    match: str
    reason: str
    instead: str


def _dinov2(layers: int = 4, **kw: Any) -> Any:
    from transformers import Dinov2Config

    return Dinov2Config(hidden_size=HIDDEN, num_hidden_layers=layers, num_attention_heads=2, intermediate_size=64,
                        patch_size=14, image_size=28, out_indices=list(range(1, layers + 1)), reshape_hidden_states=False,
                        **kw)


def _beit(**kw: Any) -> Any:
    from transformers import BeitConfig

    return BeitConfig(hidden_size=HIDDEN, num_hidden_layers=4, num_attention_heads=2, intermediate_size=64, image_size=32,
                      patch_size=8, use_relative_position_bias=True, out_indices=[1, 2, 3, 4], reshape_hidden_states=False,
                      **kw)


_NECK = {"neck_hidden_sizes": [8, 16, 16, 32], "fusion_hidden_size": 16, "reassemble_factors": [4, 2, 1, 0.5]}


def prompt_depth_anything() -> nn.Module:
    from transformers import PromptDepthAnythingConfig, PromptDepthAnythingForDepthEstimation

    config = PromptDepthAnythingConfig(backbone_config=_dinov2(), patch_size=14, reassemble_hidden_size=HIDDEN,
                                       head_hidden_size=8, depth_estimation_type="metric", **_NECK)
    return PromptDepthAnythingForDepthEstimation(config)


def dpt_beit() -> nn.Module:
    """MiDaS v3.1 BEiT layout: DPT on a BEiT backbone with relative-position bias."""
    from transformers import DPTConfig, DPTForDepthEstimation

    return DPTForDepthEstimation(DPTConfig(backbone_config=_beit(), hidden_size=HIDDEN, head_in_index=-1, **_NECK))


def _zoedepth(backbone: Any, patch: int) -> nn.Module:
    from transformers import ZoeDepthConfig, ZoeDepthForDepthEstimation

    bins = [{"n_bins": 8, "min_depth": 0.001, "max_depth": 10.0, "name": "nyu"}]
    config = ZoeDepthConfig(backbone_config=backbone, backbone_hidden_size=HIDDEN, bottleneck_features=16,
                            num_attractors=[4, 4, 4, 4], bin_embedding_dim=16, num_relative_features=8,
                            patch_size=[patch, patch], bin_configurations=bins, **_NECK)
    return ZoeDepthForDepthEstimation(config)


def zoedepth_beit() -> nn.Module:
    return _zoedepth(_beit(), 8)


def zoedepth_dinov2() -> nn.Module:
    return _zoedepth(_dinov2(), 14)


def depth_pro(fov: bool = False) -> nn.Module:
    """Depth Pro at a native size of 64 (tiles of 32 at scales 0.5 and 1); DINOv2 encoders."""
    from transformers import DepthProConfig, DepthProForDepthEstimation

    small = {"model_type": "dinov2", "hidden_size": HIDDEN, "num_hidden_layers": 2, "num_attention_heads": 2,
             "mlp_ratio": 2, "image_size": 32, "patch_size": 8}
    config = DepthProConfig(
        patch_size=32, patch_model_config=small, image_model_config=small, fov_model_config=small, use_fov_model=fov,
        scaled_images_ratios=[0.5, 1.0], scaled_images_overlap_ratios=[0.0, 0.25], scaled_images_feature_dims=[16, 16],
        intermediate_hook_ids=[1, 0], intermediate_feature_dims=[16, 16], fusion_hidden_size=16,
    )
    return DepthProForDepthEstimation(config)


def _fov_near_60_degrees(model: nn.Module) -> None:
    # Random heads predict a FOV near 0 and an inverse depth near 1e5: both clamp the metric depth.
    last = model.fov_model.head.layers[-1]
    last.weight.mul_(0.01)
    last.bias.fill_(60.0)
    model.head.layers[4].weight.mul_(1e-4)
    model.head.layers[4].bias.fill_(0.5)


def dpt_swinv2() -> nn.Module:
    from transformers import DPTConfig, DPTForDepthEstimation, Swinv2Config

    backbone = Swinv2Config(image_size=32, patch_size=4, embed_dim=16, depths=[1, 1, 1, 1], num_heads=[1, 1, 2, 2],
                            window_size=2, out_features=["stage1", "stage2", "stage3", "stage4"])
    return DPTForDepthEstimation(DPTConfig(backbone_config=backbone, neck_hidden_sizes=[16, 32, 64, 128],
                                           fusion_hidden_size=16, reassemble_factors=[4, 2, 1, 0.5]))


def _lab(name: str, **kw: Any) -> Callable[[], nn.Module]:
    def build() -> nn.Module:
        from tokenadapt_lab import tiny

        return getattr(tiny, name)(**kw)

    return build


def _timm_depth() -> nn.Module:
    from tokenadapt_lab.tiny import TimmDepth

    return TimmDepth()


CASES = [
    Case("depth-anything-relative", "DepthAnythingForDepthEstimation (V1/V2 relative)", _lab("depth_anything"),
         "DepthAnythingAdapter", 14, "disparity", (28, 42), IMAGENET, side=28, recipe=28),
    Case("depth-anything-v2-metric", "DepthAnythingForDepthEstimation (V2 metric)", _lab("depth_anything", metric=True),
         "DepthAnythingAdapter", 14, "depth", (42, 28), IMAGENET, side=28, recipe=28),
    Case("depth-anything-giant-swiglu", "DepthAnythingForDepthEstimation (giant, SwiGLU)", _lab("depth_anything", swiglu=True),
         "DepthAnythingAdapter", 14, "disparity", (28, 56), IMAGENET, side=28),
    Case("prompt-depth-anything", "PromptDepthAnythingForDepthEstimation", prompt_depth_anything,
         "PromptDepthAnythingAdapter", 14, "depth", (28, 42), IMAGENET, side=28, recipe=28,
         note="the recipe feeds no prompt depth: depth up to scale and shift"),
    Case("dpt-large", "DPTForDepthEstimation (MiDaS v3 DPT-Large, ViT)", _lab("dpt_large"), "DPTAdapter", 8, "disparity",
         (32, 48), HALF, side=32, recipe=32),
    Case("dpt-hybrid", "DPTForDepthEstimation (MiDaS v3 DPT-Hybrid)", _lab("dpt_hybrid"), "DPTAdapter", 16, "disparity",
         (32, 48), HALF, side=32),
    Case("dpt-dinov2-backbone", "DPTForDepthEstimation (DINOv2 backbone)", _lab("dpt_dinov2"), "DPTAdapter", 14,
         "disparity", (28, 42), HALF, side=28),
    Case("dpt-beit", "DPTForDepthEstimation (MiDaS v3.1 BEiT backbone)", dpt_beit, "DPTAdapter", 8, "disparity", (32, 48),
         HALF, side=32, recipe=32, note="relative-position bias: zero rows/columns for the tokens"),
    Case("zoedepth-beit", "ZoeDepthForDepthEstimation (BEiT backbone)", zoedepth_beit, "ZoeDepthAdapter", 8, "depth",
         (32, 48), HALF, side=32, recipe=32, note="metric depth; no input padding (ZoeDepth's processor pads)"),
    Case("zoedepth-dinov2", "ZoeDepthForDepthEstimation (DINOv2 backbone)", zoedepth_dinov2, "ZoeDepthAdapter", 14,
         "depth", (28, 42), HALF, side=28, recipe=28),
    Case("depth-pro", "DepthProForDepthEstimation", depth_pro, "DepthProAdapter", 1, "disparity", (40, 56), HALF, side=64,
         recipe=32, note="patch + image encoders share one token set (patch layers first); input resized to the native size"),
    Case("depth-pro-fov", "DepthProForDepthEstimation (use_fov_model=True)", lambda: depth_pro(fov=True),
         "DepthProAdapter", 1, "depth", (40, 56), HALF, recipe=32, calibrate=_fov_near_60_degrees,
         note="+ FOV encoder (layers last); metric depth from the predicted FOV"),
    Case("generic-timm", "GenericAdapter (your model on a timm encoder)", _timm_depth, "GenericAdapter", 16, "disparity",
         (32, 48), IMAGENET, hf=False, note="blocks found on the encoder submodule, with its family's extensions"),
]

REFUSALS = [
    Refusal("dpt-swinv2", "DPTForDepthEstimation (MiDaS v3.1 Swin-v2 backbone)", dpt_swinv2, "Swin-v2 backbone",
            "windowed attention has no place for calibration tokens", "a ViT-based DPT (DPT-Large, DPT-Hybrid, DPT on BEiT or DINOv2)"),
]
