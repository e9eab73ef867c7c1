"""timm backend: VisionTransformer (ViT, DeiT, DINOv2, SigLIP, ...) and Eva.

Eva-family models (eva02, ``*_rope_*``, DINOv3) rotate queries and keys of every
token after the prefix with a rotary table sized for the patch grid. The
calibration tokens are positionless (paper Sec. 3.1), so we extend that table
with the identity rotation (sin = 0, cos = 1) for the appended tokens: the
patches rotate exactly as before and the tokens are not rotated at all.

BEiT adds a relative-position bias of fixed size (patch grid + class token) to
its attention logits; there is no position for a token without a place on the
grid, so BEiT (and the relpos ViTs) raise `NotImplementedError`.
"""

from __future__ import annotations

import torch
from torch import nn

from .registry import Backend, BlockSpec, infer_dim, register_backend, reject_split, reject_tensor_args

# Classes whose blocks take (x) or (x, attn_mask=None) and nothing sized by N.
_PLAIN = {"VisionTransformer", "VisionTransformerDistilled"}
_ROPE = {"Eva"}
_REFUSED = {
    "Beit": "its relative-position bias is sized for the patch grid plus class token",
    "VisionTransformerRelPos": "its relative-position bias is sized for the patch grid",
}


def _is_timm(model: nn.Module) -> bool:
    return type(model).__module__.startswith("timm.")


def _extend_rope(args: tuple, kwargs: dict, m: int, block: nn.Module) -> tuple[tuple, dict]:
    """Pad Eva's rotary table ``(..., N_patch, 2·D)`` with m identity rotations."""
    rope = kwargs.get("rope")
    if rope is None and args:
        rope, args = args[0], args[1:]
    rest = {k: v for k, v in kwargs.items() if k != "rope"}
    reject_tensor_args(args, rest, m, block)
    if rope is None:
        return args, rest
    sin, cos = rope.chunk(2, dim=-1)
    pad_shape = (*sin.shape[:-2], m, sin.shape[-1])
    sin = torch.cat([sin, sin.new_zeros(pad_shape)], dim=-2)
    cos = torch.cat([cos, cos.new_ones(pad_shape)], dim=-2)
    return args, {**rest, "rope": torch.cat([sin, cos], dim=-1)}


def _check_rope_split(args: tuple, kwargs: dict, block: nn.Module) -> None:
    """The rotary table ``(N, 2D)`` or ``(H, N, 2D)`` is the same for every sample."""
    rope = kwargs.get("rope", args[0] if args else None)
    if rope is not None and rope.dim() > 3:
        raise NotImplementedError(f"{type(block).__name__}: a per-sample rotary table cannot be split by camera")
    reject_split(args[1:] if "rope" not in kwargs else args, {k: v for k, v in kwargs.items() if k != "rope"}, block)


def _resolve(model: nn.Module) -> BlockSpec:
    name = type(model).__name__
    if name in _REFUSED:
        raise NotImplementedError(
            f"timm {name} cannot take calibration tokens: {_REFUSED[name]}, so an appended "
            "token has no bias entry. Use a ViT, DeiT, DINOv2, SigLIP or Eva model"
        )
    blocks = getattr(model, "blocks", None)
    if name not in _PLAIN | _ROPE or not isinstance(blocks, (nn.ModuleList, nn.Sequential)):
        raise NotImplementedError(
            f"timm {name} is not a supported family (supported: {sorted(_PLAIN | _ROPE)}); "
            "pass blocks=[...] to add_calibration_tokens if its blocks take a plain (B, N, C) sequence"
        )
    items = tuple(blocks)
    dim = int(getattr(model, "embed_dim", 0)) or infer_dim(items)
    if name in _ROPE:
        return BlockSpec(items, dim, "timm", _extend_rope, _check_rope_split)
    return BlockSpec(items, dim, "timm")


TIMM_BACKEND = register_backend(Backend("timm", _is_timm, _resolve))
