"""Training-time augmentation for the sandbox: photometric jitter and pinhole-preserving zoom.

A depth model that has seen one renderer learns that renderer's colours, exposure and texture
statistics; the issue's zero-shot test (rooms from an independent ray-caster) found exactly
that. These augmentations perturb what a different renderer or camera would change and leave
the geometry alone:

- photometric, per image: exposure gain, contrast about the image mean, gamma, per-channel
  gains (white balance), a random channel order, grayscale, Gaussian blur and sensor noise;
- zoom, per batch: a central-or-offset crop resized back to the input size. A crop of a pinhole
  image is a pinhole image of a narrower field of view (with a shifted principal point), so the
  z-depth target stays exact; depth and mask are resampled by nearest neighbour so no depth is
  invented across an edge.

Every draw comes from the caller's ``torch.Generator``: the same seed gives the same batch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

__all__ = ["AugmentConfig", "augment_batch"]


@dataclass(frozen=True)
class AugmentConfig:
    """Ranges of the augmentations; ``AugmentConfig()`` is the recipe's ``--augment`` setting."""

    exposure: tuple[float, float] = (0.6, 1.6)  # log-uniform gain
    contrast: tuple[float, float] = (0.6, 1.4)  # factor about the per-image mean
    gamma: tuple[float, float] = (0.6, 1.6)  # log-uniform exponent
    channel_gain: float = 0.2  # each channel's gain in [1 - g, 1 + g]
    p_channel_shuffle: float = 0.5
    p_gray: float = 0.2
    p_blur: float = 0.3  # 3x3 Gaussian of sigma in [0.3, 1.0] px
    noise: float = 0.04  # sensor noise sigma drawn in [0, noise]
    p_zoom: float = 0.5  # chance that a batch is zoomed
    zoom: tuple[float, float] = (1.0, 1.5)  # linear magnification of the zoom

    def __post_init__(self) -> None:
        for name in ("exposure", "contrast", "gamma", "zoom"):
            low, high = getattr(self, name)
            if not 0 < low <= high:
                raise ValueError(f"AugmentConfig.{name}={(low, high)}; expected 0 < low <= high")
        for name in ("p_channel_shuffle", "p_gray", "p_blur", "p_zoom"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"AugmentConfig.{name}={getattr(self, name)}; expected a probability in [0, 1]")
        if self.zoom[0] < 1:
            raise ValueError(f"AugmentConfig.zoom={self.zoom}; expected magnifications >= 1 (a crop, never padding)")


def _uniform(gen: torch.Generator, n: int, low: float, high: float, log: bool = False) -> torch.Tensor:
    u = torch.rand(n, generator=gen)
    if log:
        return torch.exp(math.log(low) + u * (math.log(high) - math.log(low)))
    return low + u * (high - low)


def _photometric(images: torch.Tensor, cfg: AugmentConfig, gen: torch.Generator) -> torch.Tensor:
    b = images.shape[0]
    x = images * _uniform(gen, b, *cfg.exposure, log=True)[:, None, None, None]
    mean = x.mean((1, 2, 3), keepdim=True)
    x = mean + (x - mean) * _uniform(gen, b, *cfg.contrast)[:, None, None, None]
    x = x.clamp(0, 1) ** _uniform(gen, b, *cfg.gamma, log=True)[:, None, None, None]
    x = x * (1 + cfg.channel_gain * (2 * torch.rand(b, 3, generator=gen) - 1))[:, :, None, None]
    perms = torch.stack([torch.randperm(3, generator=gen) for _ in range(b)])  # (B, 3)
    shuffle = torch.rand(b, generator=gen) < cfg.p_channel_shuffle
    perms = torch.where(shuffle[:, None], perms, torch.arange(3))
    x = torch.gather(x, 1, perms[:, :, None, None].expand_as(x))
    gray = torch.rand(b, generator=gen) < cfg.p_gray
    x = torch.where(gray[:, None, None, None], x.mean(1, keepdim=True).expand_as(x), x)
    blur = torch.rand(b, generator=gen) < cfg.p_blur
    sigma = _uniform(gen, b, 0.3, 1.0)
    taps = torch.exp(-torch.tensor([1.0, 0.0, 1.0])[None] / (2 * sigma[:, None] ** 2))  # (B, 3)
    taps = taps / taps.sum(1, keepdim=True)
    kernel = (taps[:, :, None] * taps[:, None, :])[:, None]  # (B, 1, 3, 3)
    padded = F.pad(x, (1, 1, 1, 1), mode="replicate")
    blurred = F.conv2d(padded.reshape(1, -1, *padded.shape[2:]), kernel.repeat_interleave(3, 0), groups=3 * b)
    x = torch.where(blur[:, None, None, None], blurred.reshape_as(x), x)
    x = x + torch.randn(x.shape, generator=gen) * (cfg.noise * torch.rand(b, generator=gen))[:, None, None, None]
    return x.clamp(0, 1)


def _zoom(images: torch.Tensor, depth: torch.Tensor, mask: torch.Tensor, cfg: AugmentConfig,
          gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    h, w = images.shape[-2:]
    scale = float(_uniform(gen, 1, *cfg.zoom))
    ch, cw = max(8, round(h / scale)), max(8, round(w / scale))
    top = int(torch.randint(h - ch + 1, (1,), generator=gen))
    left = int(torch.randint(w - cw + 1, (1,), generator=gen))
    crop = (slice(None), slice(None), slice(top, top + ch), slice(left, left + cw))
    images = F.interpolate(images[crop], size=(h, w), mode="bilinear", align_corners=False, antialias=False)
    # Nearest: depth is never averaged across an occlusion edge; a zoom only repeats pixels.
    depth = F.interpolate(depth[:, None][crop], size=(h, w), mode="nearest")[:, 0]
    mask = F.interpolate(mask[:, None].float()[crop], size=(h, w), mode="nearest")[:, 0] > 0.5
    return images, depth, mask


def augment_batch(
    images: torch.Tensor, depth: torch.Tensor, mask: torch.Tensor, cfg: AugmentConfig, gen: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Augment a training batch.

    Args:
        images: ``(B, 3, H, W)`` RGB in [0, 1].
        depth: ``(B, H, W)`` z-depth (pinhole renders).
        mask: ``(B, H, W)`` bool, pixels with ground truth.
        cfg: the ranges.
        gen: every random draw comes from it.

    Returns:
        ``(images, depth, mask)`` of the same shapes and dtypes; images stay in [0, 1].
    """
    if images.ndim != 4 or images.shape[1] != 3 or depth.shape != (images.shape[0], *images.shape[2:]):
        raise ValueError(f"augment_batch: images {tuple(images.shape)} and depth {tuple(depth.shape)}; "
                         "expected (B, 3, H, W) and (B, H, W)")
    if mask.shape != depth.shape:
        raise ValueError(f"augment_batch: mask {tuple(mask.shape)} must match depth {tuple(depth.shape)}")
    if float(torch.rand(1, generator=gen)) < cfg.p_zoom:
        images, depth, mask = _zoom(images, depth, mask, cfg, gen)
    return _photometric(images, cfg, gen), depth, mask
