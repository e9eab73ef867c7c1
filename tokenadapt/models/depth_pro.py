"""The Depth Pro adapter (Apple's ``DepthProForDepthEstimation`` in transformers).

Depth Pro has two ViT encoders, three with its FOV model: the patch encoder runs every image as
overlapping tiles at several scales, the image encoder runs the whole image at low resolution,
and the FOV encoder (``use_fov_model=True``) estimates the field of view. One token set covers
all of them; the Hugging Face backend stores its layers in this order (token index ``i`` is the
``i``-th layer): the patch encoder's layers, then the image encoder's, then the FOV encoder's.
A ``layers=[...]`` selection counts in that order too.

Depth Pro runs at one square size (1536 for the released model: ``config.patch_size`` over the
smallest of ``config.scaled_images_ratios``); the adapter resizes any input to it and the
prediction back, as Depth Pro's image processor does, so any image size is accepted
(``patch_size=1``).

Output: with the FOV model, metric depth in metres (``1 / (inverse depth · 2·tan(fov/2))``, the
image processor's post-processing); without it, Depth Pro's canonical inverse depth
(``output_kind="disparity"``).

Mixed-camera batches are refused: the patch encoder's batch is the images' tiles, not the images.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from tokenadapt.backends import resolve_blocks
from tokenadapt.models.base import DepthAdapter, register_adapter

__all__ = ["DepthProAdapter"]

_HALF = (0.5, 0.5, 0.5)  # Depth Pro's image processor: IMAGENET_STANDARD_MEAN / STD


def native_size(config: Any) -> int:
    """Depth Pro's input side: the tile size over the smallest scale (384 / 0.25 = 1536)."""
    return round(config.patch_size / min(config.scaled_images_ratios))


@register_adapter("DepthProForDepthEstimation")
class DepthProAdapter(DepthAdapter):
    """Depth Pro: every encoder (patch, image, FOV) takes the tokens; see the module docstring."""

    @classmethod
    def from_model(cls, model: nn.Module, **kwargs: Any) -> DepthProAdapter:
        resolve_blocks(model)  # the patch, image (and FOV) encoders' layers, in that order
        kwargs.setdefault("patch_size", 1)
        kwargs.setdefault("mean", _HALF)
        kwargs.setdefault("std", _HALF)
        if kwargs.get("output_kind") is None:
            kwargs["output_kind"] = "depth" if model.use_fov_model else "disparity"
        return cls(model, **kwargs)

    def decoder_stages(self) -> list[nn.Module]:
        """The fusion layers (low to high resolution, then the final one) and the head's convolutions."""
        fusion = self.model.fusion_stage
        head = [m for m in self.model.head.layers if isinstance(m, nn.Conv2d)]
        return [*fusion.intermediate, fusion.final, *head]

    def forward_normalized(self, pixel_values: torch.Tensor) -> torch.Tensor:
        side = native_size(self.model.config)
        if pixel_values.shape[-2:] != (side, side):
            pixel_values = F.interpolate(pixel_values, size=(side, side), mode="bilinear", align_corners=False)
        out = self.model(pixel_values=pixel_values)
        inverse = out.predicted_depth  # (B, h, w) canonical inverse depth
        if out.field_of_view is None or self.output_kind == "disparity":
            return inverse
        half_angle = torch.deg2rad(out.field_of_view.reshape(-1, 1, 1).to(inverse.dtype)) / 2
        return 1.0 / torch.clamp(inverse * 2 * torch.tan(half_angle), min=1e-4, max=1e4)

