"""How the things a block receives or computes are extended for M appended tokens.

The calibration tokens have no position (paper Sec. 3.1). So wherever a block
uses something sized by the sequence, the tokens get the neutral entry and the
original sequence keeps exactly what it had:

- an additive relative-position bias ``(..., N, N)`` gets zero rows and columns
  (`pad_bias`): patches see the bias they had, tokens get none;
- a key-padding attention mask gets "attend" columns for the tokens and, for
  the tokens' rows, the mask every query already has (`pad_key_mask`);
- a rotary table gets the identity rotation, cos = 1 and sin = 0 (`pad_rotary`);
- an attention map a block returns, ``(B, H, N+M, N+M)``, loses the tokens' rows
  and columns (`strip_attention`), so callers see the map over the original N.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from ..patch import Swap


def pad_bias(bias: torch.Tensor, m: int) -> torch.Tensor:
    """Additive bias ``(..., N, N)`` -> ``(..., N+m, N+m)``, zeros for the tokens."""
    return F.pad(bias, (0, m, 0, m))


def pad_key_mask(mask: Any, m: int, owner: str) -> Any:
    """A Hugging Face attention mask, extended so every query may attend to the tokens.

    Args:
        mask: None; a 2D keep-mask ``(B, N)`` (flash attention); or a 4D mask
            ``(B, 1, N, N)``, boolean (True = attend) or additive float (0 = attend).
        owner: the block's class name, for the error message.
    Returns:
        The mask for ``N+m`` tokens. The tokens' rows repeat the last row: a
        padding mask is the same for every query, so the tokens see exactly the
        keys the patches see (never the padding).
    """
    if mask is None:
        return None
    if not isinstance(mask, torch.Tensor) or mask.dim() not in (2, 4):
        raise NotImplementedError(
            f"{owner} was called with an attention mask of type {type(mask).__name__}"
            f"{'' if not isinstance(mask, torch.Tensor) else f' and shape {tuple(mask.shape)}'}; calibration "
            "tokens extend only 2D keep-masks and 4D eager/sdpa masks. Use attn_implementation='eager' or 'sdpa'"
        )
    if mask.dtype == torch.bool:
        attend: bool | int = True
    else:  # a 2D keep-mask holds 1 for "attend"; a 4D float mask is additive (0 = attend)
        attend = 0 if mask.dim() == 4 and mask.dtype.is_floating_point else 1
    if mask.dim() == 2:  # (B, N)
        return torch.cat([mask, mask.new_full((mask.shape[0], m), attend)], dim=1)
    mask = torch.cat([mask, mask.new_full((*mask.shape[:-1], m), attend)], dim=-1)  # (B, 1, N, N+m)
    return torch.cat([mask, mask[..., -1:, :].expand(*mask.shape[:-2], m, mask.shape[-1])], dim=-2)


def pad_rotary(cos: torch.Tensor, sin: torch.Tensor, m: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotary tables ``(..., P, D)`` -> ``(..., P+m, D)`` with the identity rotation for the tokens."""
    pad = (*cos.shape[:-2], m, cos.shape[-1])
    return torch.cat([cos, cos.new_ones(pad)], dim=-2), torch.cat([sin, sin.new_zeros(pad)], dim=-2)


def strip_attention(modules: Iterable[nn.Module], m: int, index: int = 1) -> list[Swap]:
    """Swaps that cut the tokens out of the attention map each module returns at `index`.

    Hugging Face records ``output_attentions`` with hooks on these modules, so
    the hooks (and the layer) see ``(B, H, N, N)``; with SDPA the map is None
    and passes through.
    """

    def wrap(method: Callable[..., Any]) -> Callable[..., Any]:
        def forward(*args: Any, **kwargs: Any) -> Any:
            out = method(*args, **kwargs)
            if isinstance(out, tuple) and len(out) > index and isinstance(out[index], torch.Tensor):
                weights = out[index][..., :-m, :-m]  # (B, H, N, N)
                return (*out[:index], weights, *out[index + 1 :])
            return out

        return forward

    return [Swap(module, "forward", wrap) for module in modules]


def pad_bias_method(modules: Iterable[nn.Module], name: str, m: int, dim_size: bool = False) -> list[Swap]:
    """Swaps that pad the bias returned by ``module.<name>()`` with zeros for the tokens.

    Args:
        dim_size: the method takes ``dim_size=`` (the sequence length it
            interpolates the bias to, Hugging Face BEiT); it is given the
            original length, not the one with the tokens.
    """

    def wrap(method: Callable[..., Any]) -> Callable[..., Any]:
        def padded(*args: Any, **kwargs: Any) -> torch.Tensor:
            if dim_size and kwargs.get("dim_size") is not None:
                kwargs = {**kwargs, "dim_size": kwargs["dim_size"] - m}
            return pad_bias(method(*args, **kwargs), m)

        return padded

    return [Swap(module, name, wrap) for module in modules]


def modules_named(block: nn.Module, names: frozenset[str]) -> list[nn.Module]:
    """The submodules of `block` whose class name is in `names`."""
    return [module for module in block.modules() if type(module).__name__ in names]
