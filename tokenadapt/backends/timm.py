"""timm backend: VisionTransformer (ViT, DeiT, DINOv2, SigLIP, ...), Eva, Beit and
VisionTransformerRelPos.

Eva-family models (eva02, ``*_rope_*``, DINOv3) rotate queries and keys of every
token after the prefix with a rotary table sized for the patch grid. The
calibration tokens are positionless (paper Sec. 3.1), so we extend that table
with the identity rotation (sin = 0, cos = 1) for the appended tokens: the
patches rotate exactly as before and the tokens are not rotated at all.

Beit and VisionTransformerRelPos add a relative-position bias ``(..., N, N)`` to
the attention logits, shared by all blocks (a block argument) or per block (a
method of the attention). A token has no place on the grid, so the bias is
extended with zero rows and columns: patches see exactly the bias they had and
the tokens get none. The per-block bias methods are swapped for the call only
(see `tokenadapt.patch.Swap`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from ..patch import INNER
from .extend import pad_bias, pad_bias_method
from .registry import (
    Backend,
    BlockSpec,
    infer_dim,
    library_class_name,
    register_backend,
    reject_split,
    reject_tensor_args,
)

# Classes whose blocks take (x) or (x, attn_mask=None) and nothing sized by N.
_PLAIN = {"VisionTransformer", "VisionTransformerDistilled"}
_ROPE = {"Eva"}


@dataclass(frozen=True)
class _RelPos:
    """A relative-position-bias family: the block argument carrying the shared bias
    ``(1?, H, N, N)``, and the attention's method returning a block's own bias
    (on ``block.attn``, or on ``block.attn.<owner>`` when `owner` is set)."""

    shared: str
    method: str
    owner: str | None = None

    def extend(self, args: tuple[Any, ...], kwargs: dict[str, Any], m: int, block: nn.Module) -> tuple[tuple[Any, ...], dict[str, Any]]:
        """`ExtendArgs`: pad the shared bias, and the block's own bias for this call, with zeros."""
        bias = kwargs.get(self.shared)
        if bias is None and args:
            bias, args = args[0], args[1:]
        rest = {k: v for k, v in kwargs.items() if k != self.shared}
        reject_tensor_args(args, rest, m, block)
        attn = getattr(block, "attn", None)
        owner = getattr(attn, self.owner, None) if self.owner else attn
        # Only swapped for the call; a block without its own bias never calls the method.
        swaps = pad_bias_method([owner], self.method, m) if isinstance(owner, nn.Module) else []
        if bias is not None:
            rest[self.shared] = pad_bias(bias, m)
        return args, {**rest, INNER: swaps}

    def check_split(self, args: tuple[Any, ...], kwargs: dict[str, Any], block: nn.Module) -> None:
        """The biases have no batch dimension; any other tensor argument is refused."""
        rest = {k: v for k, v in kwargs.items() if k != self.shared}
        reject_split(args[1:] if self.shared not in kwargs else args, rest, block)


_RELPOS = {
    "Beit": _RelPos("shared_rel_pos_bias", "_get_rel_pos_bias"),
    "VisionTransformerRelPos": _RelPos("shared_rel_pos", "get_bias", owner="rel_pos"),
}
_WINDOWED = {"SwinTransformer", "SwinTransformerV2", "SwinTransformerV2Cr", "Hiera", "MaxxVit", "MvitV2"}


def _library_name(model: nn.Module) -> str | None:
    """The name of the model's timm class (its own, or a user's subclass's base)."""
    return library_class_name(model, "timm")


def _is_timm(model: nn.Module) -> bool:
    return _library_name(model) is not None


def _extend_rope(args: tuple[Any, ...], kwargs: dict[str, Any], m: int, block: nn.Module) -> tuple[tuple[Any, ...], dict[str, Any]]:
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


def _check_rope_split(args: tuple[Any, ...], kwargs: dict[str, Any], block: nn.Module) -> None:
    """The rotary table ``(N, 2D)`` or ``(H, N, 2D)`` is the same for every sample."""
    rope = kwargs.get("rope", args[0] if args else None)
    if rope is not None and rope.dim() > 3:
        raise NotImplementedError(f"{type(block).__name__}: a per-sample rotary table cannot be split by camera")
    reject_split(args[1:] if "rope" not in kwargs else args, {k: v for k, v in kwargs.items() if k != "rope"}, block)


def _resolve(model: nn.Module) -> BlockSpec:
    name = _library_name(model) or type(model).__name__
    if name in _WINDOWED:
        raise NotImplementedError(
            f"timm {name} has windowed or pooled attention over the patch grid; a calibration token has no "
            "place on the grid. Use a ViT, DeiT, DINOv2, SigLIP, Eva, Beit or VisionTransformerRelPos model"
        )
    blocks = getattr(model, "blocks", None)
    supported = _PLAIN | _ROPE | set(_RELPOS)
    if name not in supported or not isinstance(blocks, (nn.ModuleList, nn.Sequential)):
        raise NotImplementedError(
            f"timm {name} is not a supported family (supported: {sorted(supported)}); "
            "pass blocks=[...] to add_calibration_tokens if its blocks take a plain (B, N, C) sequence"
        )
    items = tuple(blocks)
    dim = int(getattr(model, "embed_dim", 0)) or infer_dim(items)
    patch = getattr(getattr(model, "patch_embed", None), "patch_size", None)
    patch_size = int(patch[0]) if isinstance(patch, (tuple, list)) else None
    if name in _ROPE:
        return BlockSpec(items, dim, "timm", _extend_rope, _check_rope_split, patch_size)
    if name in _RELPOS:
        rule = _RELPOS[name]
        return BlockSpec(items, dim, "timm", rule.extend, rule.check_split, patch_size)
    return BlockSpec(items, dim, "timm", patch_size=patch_size)


TIMM_BACKEND = register_backend(Backend("timm", _is_timm, _resolve))
