"""Adapters for Hugging Face depth models: Depth Anything (V1, V2, relative and metric) and DPT/MiDaS.

Nothing here imports ``transformers`` at import time: the adapters only read a model's ``config``
and submodules; `tokenadapt.models.load_depth_model` imports it when called.

DPT (MiDaS v3 DPT-Large and DPT-Hybrid) runs its encoder block by block instead of through
``DPTForDepthEstimation.forward``, which only reshapes square token grids and, for the hybrid,
refuses any size but ``config.image_size``. The result is identical at those sizes (tested) and
also defined for rectangular images such as 462x616.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from tokenadapt.models.base import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    DepthAdapter,
    register_adapter,
)

__all__ = ["DPTAdapter", "DepthAnythingAdapter"]

_HALF = (0.5, 0.5, 0.5)  # MiDaS v3 / DPT normalization


def _patch(size: Any) -> int:
    return int(size[0] if isinstance(size, (list, tuple)) else size)


def _dpt_decoder_stages(model: nn.Module) -> list[nn.Module]:
    """DPT / Depth Anything: reassemble layers, the neck's 3x3 convolutions, fusion layers, head convolutions.

    Stages without parameters (the hybrid's ``Identity`` reassemble slots) are left out; each
    stage's output is a feature map ``(B, C, h, w)`` (the head's last convolution: ``C = 1``,
    before its activation).
    """
    neck, head = model.neck, model.head
    stages = [layer for layer in neck.reassemble_stage.layers if any(True for _ in layer.parameters())]
    stages += list(neck.convs) + list(neck.fusion_stage.layers)
    stages += [m for m in head.modules() if isinstance(m, nn.Conv2d)]
    return stages


def _encoder_layers(backbone: nn.Module, model: nn.Module) -> list[nn.Module]:
    layers = getattr(getattr(backbone, "encoder", None), "layer", None)
    if not isinstance(layers, nn.ModuleList):
        raise TypeError(
            f"cannot find the transformer blocks of {type(model).__name__}'s backbone "
            f"{type(backbone).__name__} (expected backbone.encoder.layer); wrap the model in "
            "tokenadapt.models.GenericAdapter(model, forward=..., blocks=..., patch_size=...)"
        )
    return list(layers)


@register_adapter("DepthAnythingForDepthEstimation")
class DepthAnythingAdapter(DepthAdapter):
    """Depth Anything V1/V2 (any size). Relative models give disparity, metric ones depth in metres.

    >>> from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config
    >>> backbone = Dinov2Config(hidden_size=32, num_hidden_layers=2, num_attention_heads=2,
    ...     intermediate_size=64, image_size=28, out_indices=[1, 2], reshape_hidden_states=False)
    >>> config = DepthAnythingConfig(backbone_config=backbone, reassemble_hidden_size=32,
    ...     reassemble_factors=[2, 1], neck_hidden_sizes=[16, 32], fusion_hidden_size=16)
    >>> adapter = DepthAnythingAdapter.from_model(DepthAnythingForDepthEstimation(config).eval())
    >>> adapter(torch.rand(1, 3, 28, 42)).shape, adapter.output_kind, len(adapter.blocks)
    (torch.Size([1, 28, 42]), 'disparity', 2)
    """

    @classmethod
    def from_model(cls, model: nn.Module, **kwargs: Any) -> DepthAnythingAdapter:
        config = model.config
        kwargs.setdefault("patch_size", _patch(config.patch_size))
        kwargs.setdefault("mean", IMAGENET_MEAN)
        kwargs.setdefault("std", IMAGENET_STD)
        if kwargs.get("output_kind") is None:
            metric = getattr(config, "depth_estimation_type", "relative") == "metric"
            kwargs["output_kind"] = "depth" if metric else "disparity"
        return cls(model, **kwargs)

    @property
    def blocks(self) -> list[nn.Module]:
        return _encoder_layers(self.model.backbone, self.model)

    def decoder_stages(self) -> list[nn.Module]:
        return _dpt_decoder_stages(self.model)

    def forward_normalized(self, pixel_values: torch.Tensor) -> torch.Tensor:
        return self.model(pixel_values=pixel_values).predicted_depth  # (B, H, W)


@register_adapter("DPTForDepthEstimation")
class DPTAdapter(DepthAdapter):
    """DPT / MiDaS v3: DPT-Large (ViT), DPT-Hybrid (``is_hybrid=True``, BiT stem) and DPT with a
    ``backbone_config`` ViT-like backbone (e.g. DINOv2). Output: relative disparity by default.
    """

    @classmethod
    def from_model(cls, model: nn.Module, **kwargs: Any) -> DPTAdapter:
        config = model.config
        backbone = getattr(config, "backbone_config", None)
        if getattr(model, "backbone", None) is not None:
            if getattr(backbone, "model_type", None) == "swinv2":
                raise TypeError(
                    "DPT with a Swin-v2 backbone is not supported: its windowed attention has no place "
                    "for calibration tokens; use a ViT-based DPT (DPT-Large, DPT-Hybrid) instead"
                )
            patch = backbone.patch_size
        else:
            patch = config.patch_size
        kwargs.setdefault("patch_size", _patch(patch))
        kwargs.setdefault("mean", _HALF)
        kwargs.setdefault("std", _HALF)
        return cls(model, **kwargs)

    @property
    def blocks(self) -> list[nn.Module]:
        if getattr(self.model, "backbone", None) is not None:
            return _encoder_layers(self.model.backbone, self.model)
        return _encoder_layers(self.model.dpt, self.model)

    def decoder_stages(self) -> list[nn.Module]:
        return _dpt_decoder_stages(self.model)

    def forward_normalized(self, pixel_values: torch.Tensor) -> torch.Tensor:
        model, config = self.model, self.model.config
        if getattr(model, "backbone", None) is not None:
            return model(pixel_values=pixel_values).predicted_depth
        # The steps of DPTForDepthEstimation.forward, with the token grid's true height and width.
        embeddings = model.dpt.embeddings
        if config.is_hybrid:
            out = embeddings(pixel_values, interpolate_pos_encoding=True)
        else:
            out = embeddings(pixel_values)
        hidden = out.last_hidden_states  # (B, 1 + N, C)
        per_layer = []
        for block in model.dpt.encoder.layer:
            hidden = block(hidden)
            hidden = hidden[0] if isinstance(hidden, tuple) else hidden
            per_layer.append(hidden)
        indices = list(config.backbone_out_indices)
        if config.is_hybrid:  # the first two DPT stages read the BiT stem's feature maps
            features = list(out.intermediate_activations) + [per_layer[i] for i in indices[2:]]
        else:
            features = [per_layer[i] for i in indices]
        grid = (pixel_values.shape[-2] // self.patch_size, pixel_values.shape[-1] // self.patch_size)
        features = model.neck(features, *grid)
        return model.head(features)  # (B, h, w)
