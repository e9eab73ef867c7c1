"""An adapter for your own depth model: give it a forward function and the encoder's blocks.

For a timm Vision Transformer encoder the blocks and patch size are found on their own
(``model.blocks``, ``model.patch_embed.patch_size``); otherwise pass them.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import nn

from tokenadapt.models.base import IMAGENET_MEAN, IMAGENET_STD, DepthAdapter, OutputKind

__all__ = ["GenericAdapter"]

ForwardFn = Callable[[nn.Module, torch.Tensor], torch.Tensor]


def _call_model(model: nn.Module, pixel_values: torch.Tensor) -> torch.Tensor:
    return model(pixel_values)


def _find_encoder(model: nn.Module) -> nn.Module | None:
    # The model itself, or a child, that carries timm's ViT layout (blocks + patch_embed).
    for module in (model, *model.children()):
        if isinstance(getattr(module, "blocks", None), nn.Sequential | nn.ModuleList) and hasattr(
            module, "patch_embed"
        ):
            return module
    return None


class GenericAdapter(DepthAdapter):
    """Any depth model: ``forward(model, pixel_values) -> (B, h, w)`` or ``(B, 1, h, w)``.

    Args:
        model: the depth model.
        forward: a function ``(model, normalized images (B, 3, H, W)) -> depth``; ``None`` calls
            ``model(pixel_values)``. Use a module-level function (not a lambda) to keep the adapter
            picklable.
        blocks: the encoder's transformer blocks in order; ``None`` finds a timm ViT's
            ``blocks`` on the model or one of its children.
        patch_size: the encoder's patch size; ``None`` reads timm's ``patch_embed.patch_size``.
        mean: per-channel input mean.
        std: per-channel input standard deviation.
        output_kind: ``"disparity"`` or ``"depth"``.
        decoder: the decoder's stages in the order they run (each returning ``(B, C, h, w)``),
            for a decoder adapter; ``None``: the model offers none. For the sandbox model:
            ``[*model.fusion, model.head]``.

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
        encoder = _find_encoder(model) if isinstance(model, nn.Module) else None
        if patch_size is None:
            if encoder is None:
                raise ValueError(
                    f"patch_size is needed for {type(model).__name__}: no timm patch_embed was found; "
                    "pass patch_size=<int>"
                )
            patch_size = int(encoder.patch_embed.patch_size[0])
        super().__init__(model, patch_size=patch_size, mean=mean, std=std, output_kind=output_kind)
        if blocks is None:
            if encoder is None:
                raise ValueError(
                    f"blocks is needed for {type(model).__name__}: no timm ViT `blocks` was found on the "
                    "model or its children; pass blocks=list_of_transformer_blocks"
                )
            blocks = list(encoder.blocks)
        blocks = list(blocks)
        if not all(isinstance(b, nn.Module) for b in blocks):
            raise TypeError("blocks must be a sequence of torch.nn.Module, one per transformer block")
        if forward is not None and not callable(forward):
            raise TypeError(f"forward must be callable (model, pixel_values) -> depth, got {forward!r}")
        decoder = list(decoder) if decoder is not None else []
        if not all(isinstance(m, nn.Module) for m in decoder):
            raise TypeError("decoder must be a sequence of torch.nn.Module, one per decoder stage, in the order they run")
        self._blocks = blocks
        self._decoder = decoder
        self._forward = forward or _call_model

    def decoder_stages(self) -> list[nn.Module]:
        return list(self._decoder)

    @property
    def blocks(self) -> list[nn.Module]:
        return list(self._blocks)

    def forward_normalized(self, pixel_values: torch.Tensor) -> torch.Tensor:
        return self._forward(self.model, pixel_values)
