"""A convolutional probe for the sandbox question "is it the ViT, or the world and the budget?".

``ConvUNetProbe`` is a plain U-Net (no transformer, so no calibration tokens): it maps images to relative
disparity like ``SandboxDepthModel`` and trains with the sandbox's own recipe
(``tokenadapt_lab.sandbox_train.fit``), so the two can be compared at the same data, steps and parameter
count (`benchmarks/conv_probe.py`).
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

__all__ = ["ConvUNetProbe"]


def _double_conv(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1), nn.GroupNorm(8, cout), nn.ReLU(inplace=True),
                         nn.Conv2d(cout, cout, 3, padding=1), nn.GroupNorm(8, cout), nn.ReLU(inplace=True))


class ConvUNetProbe(nn.Module):
    """U-Net: two 3x3 conv + GroupNorm + ReLU per level, max-pool down, bilinear up with skips; softplus out.

    Args:
        widths: channels per level, finest first; each a multiple of 8 (GroupNorm). The default, about 2.8 M
            parameters, matches the 2.8M sandbox (width 128, 8 blocks).

    >>> ConvUNetProbe((8, 16))(torch.rand(2, 3, 16, 24)).shape
    torch.Size([2, 16, 24])
    """

    output_kind = "disparity"

    def __init__(self, widths: tuple[int, ...] = (24, 48, 96, 192, 192)) -> None:
        super().__init__()
        if len(widths) < 2 or any(w < 8 or w % 8 for w in widths):
            raise ValueError(f"widths={widths}; expected two or more levels, each a positive multiple of 8 (GroupNorm)")
        self.downs = nn.ModuleList()
        c = 3
        for w in widths:
            self.downs.append(_double_conv(c, w))
            c = w
        self.ups = nn.ModuleList()
        for w in reversed(widths[:-1]):
            self.ups.append(_double_conv(c + w, w))
            c = w
        self.head = nn.Conv2d(c, 1, 1)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """Relative disparity ``(B, H, W)`` (non-negative) of images ``(B, 3, H, W)`` in [0, 1]."""
        x, skips = images, []
        for i, down in enumerate(self.downs):
            x = down(x if i == 0 else F.max_pool2d(x, 2))
            skips.append(x)
        skips.pop()
        for up in self.ups:
            skip = skips.pop()
            x = up(torch.cat([F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False), skip], 1))
        return F.softplus(self.head(x))[:, 0]
