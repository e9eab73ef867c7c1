"""Adapters for the Hugging Face depth models on a DPT-style neck: Depth Anything (V1, V2, relative
and metric), Prompt Depth Anything, DPT/MiDaS (ViT, hybrid, DINOv2 and BEiT backbones) and ZoeDepth.

Nothing here imports ``transformers`` at import time: the adapters only read a model's ``config``
and submodules; `tokenadapt.models.load_depth_model` imports it when called.

DPT (MiDaS v3 DPT-Large and DPT-Hybrid) runs its encoder block by block instead of through
``DPTForDepthEstimation.forward``, which only reshapes square token grids and, for the hybrid,
refuses any size but ``config.image_size``. The result is identical at those sizes (tested) and
also defined for rectangular images such as 462x616. DPT on a ``backbone_config`` backbone
(DINOv2; BEiT, the MiDaS v3.1 BEiT-L layout) runs through its own forward.

Prompt Depth Anything takes an optional low-resolution prompt depth (e.g. from a phone's LiDAR).
The recipe feeds it none: teacher and student both run image-only, so the tokens adapt the
image-only path. Without a prompt the model predicts depth normalized to the prompt's range
(affine-invariant depth, ``output_kind="depth"``); evaluate it with scale-and-shift alignment.
`PromptDepthAnythingAdapter.forward_normalized` takes a prompt for your own use.

ZoeDepth (BEiT or DINOv2 backbone) predicts metric depth. Its image processor pads the input
(``do_pad``); the adapter does not, so the image's border is not mirrored as in ZoeDepth's
reference pipeline.

Where the encoder's blocks are is the backends' business (`tokenadapt.backends`): the adapters
check at construction that the Hugging Face backend accepts the model.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from tokenadapt.backends import resolve_blocks
from tokenadapt.models.base import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    DepthAdapter,
    register_adapter,
)

__all__ = ["DPTAdapter", "DepthAnythingAdapter", "PromptDepthAnythingAdapter", "ZoeDepthAdapter"]

_HALF = (0.5, 0.5, 0.5)  # MiDaS v3 / DPT normalization


def _patch(size: Any) -> int:
    return int(size[0] if isinstance(size, (list, tuple)) else size)


def _dpt_decoder_stages(neck: nn.Module, head: nn.Module) -> list[nn.Module]:
    """DPT / Depth Anything: reassemble layers, the neck's 3x3 convolutions, fusion layers, head convolutions.

    Stages without parameters (the hybrid's ``Identity`` reassemble slots) are left out; each
    stage's output is a feature map ``(B, C, h, w)`` (the head's last convolution: ``C = 1``,
    before its activation).
    """
    stages = [layer for layer in neck.reassemble_stage.layers if any(True for _ in layer.parameters())]
    stages += list(neck.convs) + list(neck.fusion_stage.layers)
    stages += [m for m in head.modules() if isinstance(m, nn.Conv2d)]
    return stages


def _defaults(model: nn.Module, kwargs: dict[str, Any], patch: Any, norm: tuple[float, float, float] | None) -> dict[str, Any]:
    """Check the backend accepts `model` (refusing a backbone that cannot take tokens, naming why),
    then fill the adapter's defaults: patch size and input normalization (None: ImageNet's)."""
    resolve_blocks(model)
    kwargs.setdefault("patch_size", _patch(patch))
    kwargs.setdefault("mean", norm or IMAGENET_MEAN)
    kwargs.setdefault("std", norm or IMAGENET_STD)
    return kwargs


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
        kwargs = _defaults(model, kwargs, model.config.patch_size, None)
        if kwargs.get("output_kind") is None:
            metric = getattr(model.config, "depth_estimation_type", "relative") == "metric"
            kwargs["output_kind"] = "depth" if metric else "disparity"
        return cls(model, **kwargs)

    def decoder_stages(self) -> list[nn.Module]:
        return _dpt_decoder_stages(self.model.neck, self.model.head)

    def forward_normalized(self, pixel_values: torch.Tensor) -> torch.Tensor:
        return self.model(pixel_values=pixel_values).predicted_depth  # (B, H, W)


@register_adapter("DPTForDepthEstimation")
class DPTAdapter(DepthAdapter):
    """DPT / MiDaS v3: DPT-Large (ViT), DPT-Hybrid (``is_hybrid=True``, BiT stem) and DPT with a
    ``backbone_config`` ViT-like backbone: DINOv2, or BEiT (MiDaS v3.1 BEiT-L, relative-position
    bias). Output: relative disparity by default. Swin-v2 backbones (MiDaS v3.1 Swin) are refused.
    """

    @classmethod
    def from_model(cls, model: nn.Module, **kwargs: Any) -> DPTAdapter:
        config = model.config
        backbone = getattr(config, "backbone_config", None)
        if getattr(model, "backbone", None) is not None:
            if getattr(backbone, "model_type", None) == "swinv2":
                raise TypeError(
                    "DPT with a Swin-v2 backbone is not supported: its windowed attention has no place "
                    "for calibration tokens; use a ViT-based DPT (DPT-Large, DPT-Hybrid, DPT on BEiT or DINOv2) instead"
                )
            patch = backbone.patch_size
        else:
            patch = config.patch_size
        return cls(model, **_defaults(model, kwargs, patch, _HALF))

    def decoder_stages(self) -> list[nn.Module]:
        return _dpt_decoder_stages(self.model.neck, self.model.head)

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


@register_adapter("PromptDepthAnythingForDepthEstimation")
class PromptDepthAnythingAdapter(DepthAdapter):
    """Prompt Depth Anything: Depth Anything with an optional prompt depth ``(B, 1, h, w)``.

    Output: depth (``output_kind="depth"``), normalized to the prompt's range; without a prompt
    (what the recipe feeds it) that range is unknown, so the prediction is depth up to scale and
    shift. See the module docstring.
    """

    output_kind = "depth"

    @classmethod
    def from_model(cls, model: nn.Module, **kwargs: Any) -> PromptDepthAnythingAdapter:
        return cls(model, **_defaults(model, kwargs, model.config.patch_size, None))

    def decoder_stages(self) -> list[nn.Module]:
        return _dpt_decoder_stages(self.model.neck, self.model.head)

    def forward_normalized(self, pixel_values: torch.Tensor, prompt_depth: torch.Tensor | None = None) -> torch.Tensor:
        """``(B, 3, H, W)`` normalized images, optional prompt depth ``(B, 1, h, w)`` in metres -> ``(B, H, W)``."""
        return self.model(pixel_values=pixel_values, prompt_depth=prompt_depth).predicted_depth


@register_adapter("ZoeDepthForDepthEstimation")
class ZoeDepthAdapter(DepthAdapter):
    """ZoeDepth (BEiT or DINOv2 backbone): metric depth in metres.

    Decoder stages: the neck (reassemble layers, 3x3 convolutions, fusion layers) and the relative
    head's convolutions; the metric head (bins and attractors) is left as it is.
    """

    output_kind = "depth"

    @classmethod
    def from_model(cls, model: nn.Module, **kwargs: Any) -> ZoeDepthAdapter:
        return cls(model, **_defaults(model, kwargs, model.config.backbone_config.patch_size, _HALF))

    def decoder_stages(self) -> list[nn.Module]:
        return _dpt_decoder_stages(self.model.neck, self.model.relative_head)

    def forward_normalized(self, pixel_values: torch.Tensor) -> torch.Tensor:
        return self.model(pixel_values=pixel_values).predicted_depth  # (B, h, w)
