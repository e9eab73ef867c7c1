"""A registry of model-family backends: each finds a model's transformer blocks.

A backend answers two questions about a model: "is this mine?" (`matches`) and
"where are the blocks, and how wide are their tokens?" (`resolve`). Users with
their own architecture either pass ``blocks=`` to `add_calibration_tokens` or
register a backend here.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

# extend_args(args, kwargs, m, block) -> (args, kwargs): adapt a block's extra call
# arguments (everything after the token sequence) to a sequence that is m longer.
ExtendArgs = Callable[[tuple[Any, ...], dict[str, Any], int, nn.Module], "tuple[tuple[Any, ...], dict[str, Any]]"]


def reject_tensor_args(args: tuple[Any, ...], kwargs: dict[str, Any], m: int, block: nn.Module) -> tuple[tuple[Any, ...], dict[str, Any]]:
    """Default `ExtendArgs`: pass non-tensor arguments through, refuse tensors.

    A tensor argument (an attention mask, a position bias) is sized for the
    original sequence; appending tokens would silently misalign it.
    """
    for key, value in [*enumerate(args), *kwargs.items()]:
        if isinstance(value, torch.Tensor):
            raise NotImplementedError(
                f"{type(block).__name__} was called with a tensor argument {key!r} of shape "
                f"{tuple(value.shape)} (e.g. an attention mask sized for the original sequence); "
                "calibration tokens cannot extend it. Call the model without it, or register a "
                "Backend whose extend_args pads it for the m extra tokens"
            )
    return args, kwargs


def reject_split(args: tuple[Any, ...], kwargs: dict[str, Any], block: nn.Module) -> None:
    """Default check before a mixed-camera batch is split into per-camera groups:
    a tensor argument may be sized by the batch, and we cannot know how to split it."""
    for key, value in [*enumerate(args), *kwargs.items()]:
        if isinstance(value, torch.Tensor):
            raise NotImplementedError(
                f"mixed-camera batches cannot split the tensor argument {key!r} of "
                f"{type(block).__name__}; run one camera per batch"
            )


@dataclass(frozen=True)
class BlockSpec:
    """Where a model's transformer blocks are.

    Attributes:
        blocks: the blocks in execution order; each takes and returns a
            ``(B, N, F)`` token sequence as its first argument / output.
        dim: the token width F.
        family: the backend name that found them (recorded in token files).
        extend_args: adapts the block's extra call arguments to the longer
            sequence (see `ExtendArgs`); it may add `tokenadapt.patch.Swap`s
            under the keyword `tokenadapt.patch.INNER` for what the block
            computes inside itself (a per-block bias, a returned attention map).
        check_split: raises if the block's extra arguments cannot be shared by
            the per-camera groups of a mixed batch.
    """

    blocks: tuple[nn.Module, ...]
    dim: int
    family: str
    extend_args: ExtendArgs = reject_tensor_args
    check_split: Callable[[tuple[Any, ...], dict[str, Any], nn.Module], None] = reject_split


@dataclass(frozen=True)
class Backend:
    """A model family.

    Attributes:
        name: unique backend name, e.g. ``"timm"``.
        matches: ``matches(model) -> bool``.
        resolve: ``resolve(model) -> BlockSpec``; raises `NotImplementedError`
            naming the class for members of the family that cannot take tokens.
    """

    name: str
    matches: Callable[[nn.Module], bool]
    resolve: Callable[[nn.Module], BlockSpec]


_BACKENDS: dict[str, Backend] = {}


def register_backend(backend: Backend) -> Backend:
    """Add a backend; later registrations are tried first.

    Raises:
        ValueError: a backend of that name is already registered.
    """
    if backend.name in _BACKENDS:
        raise ValueError(
            f"a backend named {backend.name!r} is already registered; pick another name "
            f"(registered: {sorted(_BACKENDS)})"
        )
    _BACKENDS[backend.name] = backend
    return backend


def registered_backends() -> list[str]:
    """Names of the registered backends, newest first."""
    return list(reversed(_BACKENDS))


def resolve_blocks(model: nn.Module) -> BlockSpec:
    """Find `model`'s blocks: the model's own ``calibration_token_blocks()`` if it defines one
    (a `BlockSpec`; no registration needed), else the first backend that claims it.

    Raises:
        TypeError: no backend claims the model.
    """
    own = getattr(model, "calibration_token_blocks", None)
    if callable(own):
        spec = own()
        if not isinstance(spec, BlockSpec):
            raise TypeError(
                f"{type(model).__name__}.calibration_token_blocks() returned {type(spec).__name__}; "
                "it must return a tokenadapt.BlockSpec(blocks, dim, family)"
            )
        return spec
    for backend in reversed(list(_BACKENDS.values())):
        if backend.matches(model):
            return backend.resolve(model)
    raise TypeError(
        f"no backend knows {type(model).__module__}.{type(model).__qualname__}; supported families: "
        f"{registered_backends()} (timm VisionTransformer, Eva, Beit, VisionTransformerRelPos; Hugging Face "
        "ViT, DeiT, ViTMAE, Dinov2, DINOv3, CLIP/SigLIP/SigLIP2 vision, BEiT, Data2Vec-vision and the DPT, "
        "Depth Anything and ZoeDepth models on them; see docs/SUPPORT.md). For your own architecture pass "
        "blocks=[...] (the transformer blocks in order) or register a Backend"
    )


def infer_dim(blocks: tuple[nn.Module, ...]) -> int:
    """Token width from the first LayerNorm-like module of the first block.

    Raises:
        ValueError: no normalization layer reveals the width; pass ``dim=``.
    """
    for module in blocks[0].modules():
        shape = getattr(module, "normalized_shape", None)
        if (isinstance(module, nn.LayerNorm) or shape is not None) and shape:
            return int(shape[-1] if isinstance(shape, (tuple, list)) else shape)
    raise ValueError(
        f"cannot infer the token width of {type(blocks[0]).__name__}: it has no LayerNorm; pass dim=<embedding size>"
    )


def explicit_spec(blocks: object, dim: int | None) -> BlockSpec:
    """A `BlockSpec` from a user's own list of blocks."""
    if isinstance(blocks, nn.Module) and not isinstance(blocks, (nn.ModuleList, nn.Sequential)):
        raise TypeError(
            f"blocks={type(blocks).__name__} is a single module; pass the list of transformer blocks, "
            "e.g. blocks=model.blocks"
        )
    try:
        items: tuple[nn.Module, ...] = tuple(blocks)  # type: ignore[arg-type]
    except TypeError:
        raise TypeError(f"blocks={blocks!r} is not a list of modules") from None
    if not items or not all(isinstance(b, nn.Module) for b in items):
        raise TypeError(f"blocks must be a non-empty list of nn.Module, got {[type(b).__name__ for b in items]}")
    if len({id(b) for b in items}) != len(items):
        raise ValueError("blocks lists the same module twice; list each transformer block once")
    if dim is None:
        dim = infer_dim(items)
    return BlockSpec(items, int(dim), "explicit")
