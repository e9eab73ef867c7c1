"""Tiny random models of every supported family, built from configs (no downloads).

Each case returns ``(model, images)``; `outputs(model, images)` flattens what the
model returns (final output, hidden states, feature maps) into a list of tensors
so one test body can compare any family.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
from torch import nn


@dataclass(frozen=True)
class Case:
    name: str
    build: Callable[[], nn.Module]
    size: int  # square input size
    num_blocks: int
    dim: int

    def make(self, seed: int = 0, batch: int = 2) -> tuple[nn.Module, torch.Tensor]:
        torch.manual_seed(seed)
        model = self.build().eval()
        images = torch.rand(batch, 3, self.size, self.size, generator=torch.Generator().manual_seed(seed + 1))
        return model, images


def _timm(name: str, **kw) -> Callable[[], nn.Module]:
    def build() -> nn.Module:
        import timm

        return timm.create_model(name, pretrained=False, **kw)

    return build


_TINY = dict(depth=3, embed_dim=48, num_heads=2)


def _hf_vit() -> nn.Module:
    from transformers import ViTConfig, ViTModel

    return ViTModel(ViTConfig(hidden_size=32, num_hidden_layers=3, num_attention_heads=2, intermediate_size=64, image_size=32, patch_size=8))


def _dinov2_config(**kw):
    from transformers import Dinov2Config

    base = dict(hidden_size=32, num_hidden_layers=4, num_attention_heads=2, mlp_ratio=2, image_size=28, patch_size=7)
    base.update(kw)
    return Dinov2Config(**base)


def _hf_dinov2() -> nn.Module:
    from transformers import Dinov2Model

    return Dinov2Model(_dinov2_config())


def _hf_dinov2_backbone() -> nn.Module:
    from transformers import Dinov2Backbone

    return Dinov2Backbone(_dinov2_config(out_features=["stage2", "stage4"]))


def _hf_dinov2_registers() -> nn.Module:
    from transformers import Dinov2WithRegistersConfig, Dinov2WithRegistersModel

    return Dinov2WithRegistersModel(
        Dinov2WithRegistersConfig(hidden_size=32, num_hidden_layers=3, num_attention_heads=2, mlp_ratio=2, image_size=28, patch_size=7, num_register_tokens=2)
    )


def _dpt_head_kw() -> dict:
    return dict(neck_hidden_sizes=[8, 16, 32, 32], fusion_hidden_size=16, reassemble_factors=[4, 2, 1, 0.5])


def _hf_dpt_vit() -> nn.Module:
    from transformers import DPTConfig, DPTForDepthEstimation

    cfg = DPTConfig(hidden_size=32, num_hidden_layers=4, num_attention_heads=2, intermediate_size=64, image_size=32, patch_size=8, backbone_out_indices=[0, 1, 2, 3], **_dpt_head_kw())
    return DPTForDepthEstimation(cfg)


def _hf_dpt_hybrid() -> nn.Module:
    from transformers import BitConfig, DPTConfig, DPTForDepthEstimation

    bit = BitConfig(global_padding="same", layer_type="bottleneck", depths=[1, 1, 1], hidden_sizes=[16, 32, 64], embedding_size=8, num_groups=4, out_features=["stage1", "stage2", "stage3"], embedding_dynamic_padding=True)
    cfg = DPTConfig(
        is_hybrid=True, backbone_config=bit, hidden_size=32, num_hidden_layers=4, num_attention_heads=2, intermediate_size=64,
        image_size=64, patch_size=16, backbone_out_indices=[0, 1, 2, 3], neck_hidden_sizes=[16, 32, 32, 32], fusion_hidden_size=16,
        reassemble_factors=[1, 1, 1, 0.5], backbone_featmap_shape=[1, 64, 4, 4],
    )
    return DPTForDepthEstimation(cfg)


def _hf_dpt_dinov2() -> nn.Module:
    from transformers import DPTConfig, DPTForDepthEstimation

    backbone = _dinov2_config(out_features=["stage1", "stage2", "stage3", "stage4"], reshape_hidden_states=False, apply_layernorm=True)
    cfg = DPTConfig(backbone_config=backbone, neck_hidden_sizes=[8, 16, 32, 32], fusion_hidden_size=16, reassemble_factors=[4, 2, 1, 0.5], hidden_size=32, head_in_index=-1, use_batch_norm_in_fusion_residual=False)
    return DPTForDepthEstimation(cfg)


def _hf_depth_anything() -> nn.Module:
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation

    backbone = _dinov2_config(out_features=["stage1", "stage2", "stage3", "stage4"], reshape_hidden_states=False, apply_layernorm=True)
    cfg = DepthAnythingConfig(backbone_config=backbone, neck_hidden_sizes=[8, 16, 32, 32], fusion_hidden_size=16, reassemble_hidden_size=32, patch_size=7, head_hidden_size=8)
    return DepthAnythingForDepthEstimation(cfg)


CASES = [
    Case("timm-vit", _timm("vit_tiny_patch16_224", img_size=32, **_TINY), 32, 3, 48),
    Case("timm-deit-distilled", _timm("deit_tiny_distilled_patch16_224", img_size=32, **_TINY), 32, 3, 48),
    Case("timm-dinov2", _timm("vit_small_patch14_dinov2", img_size=28, **_TINY), 28, 3, 48),
    Case("timm-dinov2-reg", _timm("vit_small_patch14_reg4_dinov2", img_size=28, **_TINY), 28, 3, 48),
    Case("timm-siglip", _timm("vit_base_patch16_siglip_224", img_size=32, **_TINY), 32, 3, 48),
    Case("timm-eva02", _timm("eva02_tiny_patch14_224", img_size=28, **_TINY), 28, 3, 48),
    Case("hf-vit", _hf_vit, 32, 3, 32),
    Case("hf-dinov2", _hf_dinov2, 28, 4, 32),
    Case("hf-dinov2-backbone", _hf_dinov2_backbone, 28, 4, 32),
    Case("hf-dinov2-registers", _hf_dinov2_registers, 28, 3, 32),
    Case("hf-dpt-vit", _hf_dpt_vit, 32, 4, 32),
    Case("hf-dpt-hybrid", _hf_dpt_hybrid, 64, 4, 32),
    Case("hf-dpt-dinov2", _hf_dpt_dinov2, 28, 4, 32),
    Case("hf-depth-anything", _hf_depth_anything, 28, 4, 32),
]
CASE_IDS = [c.name for c in CASES]


def outputs(model: nn.Module, images: torch.Tensor) -> list[torch.Tensor]:
    """Every tensor the model exposes: final output plus intermediate features."""
    module = type(model).__module__
    if module.startswith("timm."):
        final = model(images)
        feats = model.forward_intermediates(images, intermediates_only=True)
        return [final, *feats]
    out = model(pixel_values=images, output_hidden_states=True) if "Backbone" not in type(model).__name__ else model(pixel_values=images)
    found = []
    for key in ("predicted_depth", "last_hidden_state", "pooler_output", "feature_maps", "hidden_states"):
        value = getattr(out, key, None)
        if value is None:
            continue
        found.extend([value] if isinstance(value, torch.Tensor) else list(value))
    return found
