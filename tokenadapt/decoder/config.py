"""What a decoder adapter is: `DecoderConfig` (it rides in the token file's header), the tensor shapes
it stores, and how its stages' channels and LoRA targets are found (by stage index, never by module path)."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal, get_args

import torch
from torch import nn

from .._dataclass import strict_from_dict

__all__ = ["DECODER_KINDS", "DecoderConfig", "DecoderKind", "decoder_shapes", "lora_targets", "stage_channels",
           "weight_shape"]

DecoderKind = Literal["affine", "lora"]
DECODER_KINDS: tuple[str, ...] = get_args(DecoderKind)
LORA_TYPES = (nn.Conv2d, nn.Linear)  # what PEFT's LoRA wraps here (it has no ConvTranspose2d)


@dataclass(frozen=True)
class DecoderConfig:
    """What one set's decoder adapter is (rides in the token file's header).

    Attributes:
        kind: ``affine`` or ``lora``.
        channels: output channels of each stage, in stage order (checked on load).
        rank: LoRA rank (``lora`` only; 0 for ``affine``).
        alpha: LoRA alpha (scaling ``alpha / rank``; ``lora`` only).
        targets: for ``lora``, each adapted layer as ``(stage index, position of the layer among the
            stage's Conv2d/Linear modules, its weight shape)``; empty for ``affine``.
    """

    kind: DecoderKind
    channels: tuple[int, ...]
    rank: int = 0
    alpha: float = 0.0
    targets: tuple[tuple[int, int, tuple[int, ...]], ...] = ()

    def __post_init__(self) -> None:
        if self.kind not in DECODER_KINDS:
            raise ValueError(f"decoder kind={self.kind!r}; use one of {list(DECODER_KINDS)}")
        if not self.channels or not all(type(c) is int and c >= 1 for c in self.channels):
            raise ValueError(f"decoder channels={self.channels!r}; expected one int >= 1 per stage")
        if self.kind == "lora":
            if isinstance(self.rank, bool) or not isinstance(self.rank, int) or self.rank < 1:
                raise ValueError(f"decoder rank={self.rank!r}; expected an int >= 1 (e.g. 4)")
            if not self.targets:
                raise ValueError("a lora decoder adapter needs at least one Conv2d or Linear in its stages")
        targets = tuple((int(s), int(k), tuple(int(d) for d in shape)) for s, k, shape in self.targets)
        object.__setattr__(self, "channels", tuple(self.channels))
        object.__setattr__(self, "targets", targets)
        object.__setattr__(self, "alpha", float(self.alpha))

    @property
    def num_parameters(self) -> int:
        """Trainable parameters: ``2 sum(C)`` (affine) or ``r (in k_h k_w + out)`` per LoRA layer."""
        if self.kind == "affine":
            return 2 * sum(self.channels)
        total = 0
        for _, _, shape in self.targets:
            out, fan_in = shape[0], int(torch.Size(shape[1:]).numel())
            total += self.rank * (fan_in + out)
        return total

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["channels"] = list(self.channels)
        out["targets"] = [[s, k, list(shape)] for s, k, shape in self.targets]
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DecoderConfig:
        """Build from `to_dict` output, rejecting unknown keys.

        >>> c = DecoderConfig("affine", (4, 2))
        >>> DecoderConfig.from_dict(c.to_dict()) == c
        True
        """
        return strict_from_dict(cls, data, what="decoder-adapter configs", tuples=("channels", "targets"))


def decoder_shapes(cfg: DecoderConfig) -> dict[str, tuple[int, ...]]:
    """The tensor shapes a decoder adapter stores, by key (``affine``, ``lora.<i>.A``, ``lora.<i>.B``).

    >>> decoder_shapes(DecoderConfig("lora", (8,), 2, 2.0, ((0, 0, (8, 3, 3, 3)),)))
    {'lora.0.A': (2, 3, 3, 3), 'lora.0.B': (8, 2, 1, 1)}
    """
    if cfg.kind == "affine":
        return {"affine": (2, sum(cfg.channels))}
    out: dict[str, tuple[int, ...]] = {}
    for i, (_, _, shape) in enumerate(cfg.targets):
        if len(shape) == 4:  # Conv2d (out, in, kh, kw): PEFT's A is a conv of the same kernel, B a 1x1 conv
            out[f"lora.{i}.A"], out[f"lora.{i}.B"] = (cfg.rank, *shape[1:]), (shape[0], cfg.rank, 1, 1)
        else:  # Linear (out, in)
            out[f"lora.{i}.A"], out[f"lora.{i}.B"] = (cfg.rank, shape[1]), (shape[0], cfg.rank)
    return out


def stage_channels(stage: nn.Module) -> int:
    """Output channels of a stage: its own width if it is a Conv/Linear, else its last such layer's.

    >>> stage_channels(nn.Sequential(nn.Conv2d(3, 8, 1), nn.ReLU(), nn.Conv2d(8, 5, 1)))
    5
    """
    for module in reversed([stage, *stage.modules()] if isinstance(stage, (nn.Conv2d, nn.ConvTranspose2d, nn.Linear))
                           else list(stage.modules())):
        if isinstance(module, (nn.Conv2d, nn.ConvTranspose2d)):
            return module.out_channels
        if isinstance(module, nn.Linear):
            return module.out_features
    raise ValueError(
        f"cannot tell the output channels of decoder stage {type(stage).__name__}: it has no Conv2d, "
        "ConvTranspose2d or Linear; pass decoder_channels= with one int per stage"
    )


def lora_targets(stages: Sequence[nn.Module]) -> list[tuple[int, int, nn.Module]]:
    """``(stage index, position among the stage's Conv2d/Linear layers, layer)`` for every LoRA target.

    A layer shared by two stages is listed once, under the first.
    """
    seen: set[int] = set()
    out: list[tuple[int, int, nn.Module]] = []
    for s, stage in enumerate(stages):
        layers = [m for m in stage.modules() if isinstance(m, LORA_TYPES)]
        for k, layer in enumerate(layers):
            if id(layer) not in seen:
                seen.add(id(layer))
                out.append((s, k, layer))
    return out


def weight_shape(layer: nn.Module) -> tuple[int, ...]:
    """The weight shape of a LoRA target (e.g. ``(out, in, kh, kw)``)."""
    weight = layer.weight
    if not isinstance(weight, torch.Tensor):
        raise TypeError(f"{type(layer).__name__} has no weight tensor; it cannot take LoRA")
    return tuple(weight.shape)
