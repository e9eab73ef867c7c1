"""Tiny random depth models (hidden 32, 2-4 blocks) of every supported family, built from configs.

The one place tests and benchmarks get them: `depth_anything`, `dpt_large`, `dpt_hybrid`,
`dpt_dinov2`, `TimmDepth` (a user's own timm-based model), `lively` (weights that give visibly
varying outputs), and `depth_anything_adapter`, the 2-block, 28-pixel Depth Anything adapter the
recipe tests train. Needs the ``timm`` and ``hf`` extras.
"""

from __future__ import annotations

import timm
import torch
from torch import nn
from transformers import (
    BitConfig,
    DepthAnythingConfig,
    DepthAnythingForDepthEstimation,
    Dinov2Config,
    DPTConfig,
    DPTForDepthEstimation,
)

from tokenadapt.models import DepthAdapter, adapter_for

__all__ = ["HIDDEN", "TimmDepth", "depth_anything", "depth_anything_adapter", "dpt_dinov2", "dpt_hybrid", "dpt_large",
           "lively"]

HIDDEN = 32


def _dinov2(layers: int = 4, **kwargs) -> Dinov2Config:
    return Dinov2Config(hidden_size=HIDDEN, num_hidden_layers=layers, num_attention_heads=2, intermediate_size=64,
                        patch_size=14, image_size=28, out_indices=list(range(1, layers + 1)),
                        reshape_hidden_states=False, **kwargs)


def depth_anything(*, metric: bool = False, swiglu: bool = False) -> nn.Module:
    """V1/V2 relative (small..large layout), V2 metric, or the giant layout (SwiGLU MLP)."""
    extra = dict(depth_estimation_type="metric", max_depth=20) if metric else {}
    config = DepthAnythingConfig(backbone_config=_dinov2(use_swiglu_ffn=swiglu), patch_size=14,
                                 reassemble_hidden_size=HIDDEN, neck_hidden_sizes=[8, 16, 16, 32],
                                 fusion_hidden_size=16, head_hidden_size=8, **extra)
    return DepthAnythingForDepthEstimation(config)


def dpt_large() -> nn.Module:
    """MiDaS v3 DPT-Large layout: a plain ViT encoder inside the DPT model."""
    config = DPTConfig(hidden_size=HIDDEN, num_hidden_layers=4, num_attention_heads=2, intermediate_size=64,
                       image_size=32, patch_size=8, neck_hidden_sizes=[8, 16, 16, 32], fusion_hidden_size=16,
                       backbone_out_indices=[0, 1, 2, 3], reassemble_factors=[4, 2, 1, 0.5])
    return DPTForDepthEstimation(config)


def dpt_hybrid() -> nn.Module:
    """MiDaS v3 DPT-Hybrid layout: a BiT stem (is_hybrid=True) and a ViT."""
    bit = BitConfig(global_padding="same", layer_type="bottleneck", depths=[1, 1, 1], hidden_sizes=[8, 16, 32],
                    embedding_size=8, out_features=["stage1", "stage2", "stage3"],
                    embedding_dynamic_padding=True, num_groups=2)
    config = DPTConfig(is_hybrid=True, backbone_config=bit, hidden_size=HIDDEN, num_hidden_layers=4,
                       num_attention_heads=2, intermediate_size=64, image_size=32, patch_size=16,
                       neck_hidden_sizes=[8, 16, 16, 32], fusion_hidden_size=16, backbone_out_indices=[0, 1, 2, 3],
                       backbone_featmap_shape=[1, 32, 2, 2], readout_type="project",
                       reassemble_factors=[1, 1, 1, 0.5], neck_ignore_stages=[0, 1])
    return DPTForDepthEstimation(config)


def dpt_dinov2() -> nn.Module:
    """DPT with a backbone_config (DINOv2) instead of its own ViT."""
    config = DPTConfig(backbone_config=_dinov2(), is_hybrid=False, hidden_size=HIDDEN,
                       neck_hidden_sizes=[8, 16, 16, 32], fusion_hidden_size=16, reassemble_factors=[4, 2, 1, 0.5])
    return DPTForDepthEstimation(config)


class TimmDepth(nn.Module):
    """A user's own model: a timm ViT encoder and a linear head on the patch tokens."""

    def __init__(self) -> None:
        super().__init__()
        self.encoder = timm.create_model("vit_tiny_patch16_224", pretrained=False, img_size=32, embed_dim=HIDDEN,
                                         depth=2, num_heads=2, num_classes=0, dynamic_img_size=True)
        self.head = nn.Linear(HIDDEN, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        tokens = self.encoder.forward_features(x)[:, self.encoder.num_prefix_tokens :]  # (B, N, C)
        return self.head(tokens).view(x.shape[0], x.shape[-2] // 16, x.shape[-1] // 16).exp()  # (B, h, w)


def lively(model: nn.Module, seed: int = 0) -> nn.Module:
    """Random weights large enough that outputs differ visibly (HF inits give near-zero depth), eval mode."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, param in model.named_parameters():
            if "norm" in name or "layernorm" in name:
                continue
            param.copy_(torch.randn(param.shape, generator=generator) * (0.3 if param.ndim > 1 else 0.1))
    return model.eval()


def depth_anything_adapter() -> DepthAdapter:
    """The recipe tests' model: Depth Anything, 2 DINOv2 blocks of width 32, 28x28 input, seeded weights."""
    backbone = Dinov2Config(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, intermediate_size=64,
                            image_size=28, out_indices=[1, 2], reshape_hidden_states=False)
    config = DepthAnythingConfig(backbone_config=backbone, reassemble_hidden_size=32, reassemble_factors=[2, 1],
                                 neck_hidden_sizes=[16, 32], fusion_hidden_size=16, head_hidden_size=8)
    torch.manual_seed(0)
    model = DepthAnythingForDepthEstimation(config).eval()
    with torch.no_grad():  # HF's init predicts ~0 everywhere; make the output vary
        for name, param in model.named_parameters():
            if "norm" not in name:
                param.normal_(0, 0.3 if param.ndim > 1 else 0.1)
    return adapter_for(model)
