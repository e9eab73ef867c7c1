"""A registry of model-family backends: each finds a model's transformer blocks.

A backend answers two questions about a model: "is this mine?" (`matches`) and
"where are the blocks, and how wide are their tokens?" (`resolve`). Users with
their own architecture either pass ``blocks=`` to `add_calibration_tokens` or
register a backend here.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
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
        patch_size: the encoder's patch size when the backend can read it (timm's
            ``patch_embed``, a transformers ``config.patch_size``), else None.
    """

    blocks: tuple[nn.Module, ...]
    dim: int
    family: str
    extend_args: ExtendArgs = reject_tensor_args
    check_split: Callable[[tuple[Any, ...], dict[str, Any], nn.Module], None] = reject_split
    patch_size: int | None = None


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
HOOK = "calibration_token_blocks"  # a model's own answer to "where are your blocks?"
EXPLICIT = "explicit"  # the family of blocks given by hand (`explicit_spec`): no backend vouches for the model


def library_class_name(model: nn.Module, package: str) -> str | None:
    """The name of `model`'s class from a module under `package` (e.g. ``"timm"``): its own, or the
    nearest base's for a user's subclass; None if no class in its MRO comes from there."""
    for klass in type(model).__mro__:
        if klass.__module__.startswith(package + "."):
            return klass.__name__
    return None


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
    own = getattr(model, HOOK, None)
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
        "(Prompt) Depth Anything, ZoeDepth and Depth Pro models on them; see docs/SUPPORT.md). For your own architecture pass "
        "blocks=[...] (the transformer blocks in order) or register a Backend"
    )


def find_encoder(model: nn.Module) -> tuple[nn.Module, BlockSpec] | None:
    """The first of `model` and its submodules (in module order) whose blocks a backend (or
    its own ``calibration_token_blocks()``) knows, with their `BlockSpec`; None if there is none.

    A submodule a backend refuses (a Swin, a text tower) is skipped with its children.

    >>> import timm
    >>> class Wrapper(nn.Module):
    ...     def __init__(self):
    ...         super().__init__()
    ...         self.head = nn.Linear(4, 1)
    ...         self.encoder = timm.create_model("vit_tiny_patch16_224", pretrained=False, depth=2, img_size=32)
    >>> module, spec = find_encoder(Wrapper())
    >>> type(module).__name__, spec.family, len(spec.blocks), spec.patch_size
    ('VisionTransformer', 'timm', 2, 16)
    """
    try:
        return model, resolve_blocks(model)
    except NotImplementedError:
        return None  # a family the backend refuses: its children are its own parts
    except TypeError:
        pass  # no backend knows it: look inside
    for child in model.children():
        found = find_encoder(child)
        if found is not None:
            return found
    return None


class EncoderBlocks:
    """A ``calibration_token_blocks()`` hook: the blocks are the ones a backend finds on ``encoder``.

    `record_blocks` sets it on a model that wraps a known encoder (a timm ViT or Eva inside a
    user's depth model), so the backend's spec, with its extensions (rotary tables, biases),
    serves the whole model. A plain class, so the model still deep-copies and pickles.
    """

    def __init__(self, encoder: nn.Module) -> None:
        self.encoder = encoder

    def __call__(self) -> BlockSpec:
        return resolve_blocks(self.encoder)


class ExplicitBlocks:
    """A ``calibration_token_blocks()`` hook for blocks no backend knows: `explicit_spec` of them."""

    def __init__(self, blocks: Sequence[nn.Module], dim: int | None = None) -> None:
        self.blocks = tuple(blocks)
        self.dim = dim

    def __call__(self) -> BlockSpec:
        return explicit_spec(self.blocks, self.dim)


def record_blocks(model: nn.Module, hook: EncoderBlocks | ExplicitBlocks) -> None:
    """Tell `model` where its blocks are: ``resolve_blocks(model)`` then calls `hook`, so
    ``add_calibration_tokens(model)`` and ``load_calibration_tokens(model, path)`` need no ``blocks=``.

    Raises:
        ValueError: the model's class defines its own ``calibration_token_blocks``; it already
            says where its blocks are.
    """
    own = getattr(type(model), HOOK, None)
    if own is not None:
        raise ValueError(
            f"{type(model).__name__} defines its own {HOOK}(); it already says where its blocks are, "
            "so pass no blocks= for it"
        )
    object.__setattr__(model, HOOK, hook)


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
    return BlockSpec(items, int(dim), EXPLICIT)
