"""An adapter for your own depth model: give it a forward function, and the encoder's blocks if
no backend knows them.

The backends find the blocks (`tokenadapt.backends.find_encoder`): on the model itself, or on
the first submodule they know (a timm ViT / Eva / Beit, a transformers ViT-like encoder), with
that family's extensions (rotary tables, relative-position biases). The adapter records the
answer on the model (its ``calibration_token_blocks`` hook, `tokenadapt.backends.record_blocks`),
so ``add_calibration_tokens(adapter.model)`` and ``load_calibration_tokens(adapter.model, path)``
find the same blocks without ``blocks=``. Blocks no backend knows are passed as ``blocks=`` and
recorded as family ``explicit``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch import nn

from tokenadapt.backends import BlockSpec, EncoderBlocks, ExplicitBlocks, find_encoder, record_blocks
from tokenadapt.models.base import IMAGENET_MEAN, IMAGENET_STD, DepthAdapter, OutputKind

__all__ = ["GenericAdapter"]

ForwardFn = Callable[[nn.Module, torch.Tensor], torch.Tensor]


def _call_model(model: nn.Module, pixel_values: torch.Tensor) -> torch.Tensor:
    return model(pixel_values)


def _where(model: nn.Module, blocks: Sequence[nn.Module] | None) -> tuple[BlockSpec | None, Any]:
    """The spec of the model's blocks (None: blocks no backend knows, or none found) and the hook
    to record on the model (None: it needs none)."""
    found = find_encoder(model)
    if blocks is None:
        if found is None:
            return None, None
        encoder, spec = found
        return spec, None if encoder is model else EncoderBlocks(encoder)
    blocks = list(blocks)
    if not all(isinstance(b, nn.Module) for b in blocks):
        raise TypeError("blocks must be a sequence of torch.nn.Module, one per transformer block")
    if found is not None and tuple(blocks) == found[1].blocks:
        encoder, spec = found
        return spec, None if encoder is model else EncoderBlocks(encoder)
    if found is not None and {id(b) for b in blocks} < {id(b) for b in found[1].blocks}:
        raise ValueError(
            f"blocks= lists {len(blocks)} of the {len(found[1].blocks)} blocks the {found[1].family} backend finds on "
            f"{type(found[0]).__name__}; pass all of them (or no blocks=) and choose with layers= when adding tokens"
        )
    return None, ExplicitBlocks(blocks) if blocks else None


class GenericAdapter(DepthAdapter):
    """Any depth model: ``forward(model, pixel_values) -> (B, h, w)`` or ``(B, 1, h, w)``.

    Args:
        model: the depth model.
        forward: a function ``(model, normalized images (B, 3, H, W)) -> depth``; ``None`` calls
            ``model(pixel_values)``. Use a module-level function (not a lambda) to keep the adapter
            picklable.
        blocks: the encoder's transformer blocks in order, for models no backend knows; ``None``:
            the blocks a backend finds on the model or the first submodule it knows.
        patch_size: the encoder's patch size; ``None`` takes the one the backend reads (timm's
            ``patch_embed``, a transformers ``config.patch_size``).
        mean: per-channel input mean.
        std: per-channel input standard deviation.
        output_kind: ``"disparity"`` or ``"depth"``.
        decoder: the decoder's stages in the order they run (each returning ``(B, C, h, w)``),
            for a decoder adapter; ``None``: the model offers none. For the sandbox model:
            ``model.decoder_stages()``.

    >>> import timm
    >>> class TinyDepth(nn.Module):
    ...     def __init__(self):
    ...         super().__init__()
    ...         self.encoder = timm.create_model("vit_tiny_patch16_224", pretrained=False,
    ...             img_size=32, embed_dim=32, depth=2, num_heads=2, num_classes=0,
    ...             dynamic_img_size=True)
    ...         self.head = nn.Linear(32, 1)
    ...     def forward(self, x):
    ...         tokens = self.encoder.forward_features(x)[:, 1:]           # (B, N, C)
    ...         h, w = x.shape[-2] // 16, x.shape[-1] // 16
    ...         return self.head(tokens).view(-1, h, w).relu()              # (B, h, w)
    >>> adapter = GenericAdapter(TinyDepth().eval())
    >>> adapter(torch.rand(2, 3, 32, 48)).shape, adapter.patch_size, len(adapter.blocks)
    (torch.Size([2, 32, 48]), 16, 2)
    """

    def __init__(
        self,
        model: nn.Module,
        forward: ForwardFn | None = None,
        blocks: Sequence[nn.Module] | None = None,
        patch_size: int | None = None,
        *,
        mean: tuple[float, float, float] = IMAGENET_MEAN,
        std: tuple[float, float, float] = IMAGENET_STD,
        output_kind: OutputKind = "disparity",
        decoder: Sequence[nn.Module] | None = None,
    ) -> None:
        if not isinstance(model, nn.Module):
            raise TypeError(f"model must be a torch.nn.Module, got {type(model).__name__}")
        spec, hook = _where(model, blocks)
        if patch_size is None:
            patch_size = spec.patch_size if spec is not None else None
            if patch_size is None:
                raise ValueError(
                    f"patch_size is needed for {type(model).__name__}: no backend reads a patch size off it; "
                    "pass patch_size=<int>"
                )
        if blocks is None and spec is None:
            raise ValueError(
                f"blocks is needed for {type(model).__name__}: no backend knows the model or any of its submodules "
                "(timm ViT/Eva/Beit, transformers ViT-like encoders); pass blocks=list_of_transformer_blocks"
            )
        super().__init__(model, patch_size=patch_size, mean=mean, std=std, output_kind=output_kind)
        if forward is not None and not callable(forward):
            raise TypeError(f"forward must be callable (model, pixel_values) -> depth, got {forward!r}")
        decoder = list(decoder) if decoder is not None else []
        if not all(isinstance(m, nn.Module) for m in decoder):
            raise TypeError("decoder must be a sequence of torch.nn.Module, one per decoder stage, in the order they run")
        if hook is not None:  # last: a failed call changes nothing
            record_blocks(model, hook)
        self._blocks = list(spec.blocks) if spec is not None else list(blocks or [])
        self._decoder = decoder
        self._forward = forward or _call_model

    def decoder_stages(self) -> list[nn.Module]:
        return list(self._decoder)

    @property
    def blocks(self) -> list[nn.Module]:
        return list(self._blocks)

    def forward_normalized(self, pixel_values: torch.Tensor) -> torch.Tensor:
        return self._forward(self.model, pixel_values)
