"""Hugging Face backend: the transformers vision encoders whose layers take a token sequence.

ViT, DeiT, ViTMAE, Dinov2 (+ registers), DINOv3 ViT, CLIP / SigLIP / SigLIP2
vision towers, BEiT and Data2Vec-vision, and everything built on them (DPT,
Depth Anything, ZoeDepth and DPT with a BEiT or DINOv2 backbone). Each layer
class has a `_Layer` rule: which of its arguments are sized by the sequence and
how they are extended for the tokens (see `extend`), and which submodules
return an attention map that must lose the tokens' rows and columns.

transformers >= 5 records hidden states and attention maps with forward hooks
on the layer and attention instances, which is why the core replaces each
layer's ``forward`` instead of wrapping the layer, and why attention maps are
stripped inside the attention module's own call: the hooks see the original N.

Notes per family:
- ViTMAE: its embeddings shuffle the patches with random noise and, with
  ``mask_ratio > 0``, keep only a random subset. The tokens are appended after
  the kept patches and stripped again, so it runs, but every forward sees other
  patches. As an encoder, build it with ``mask_ratio=0.0`` and pass
  ``noise=torch.arange(num_patches).expand(B, -1)`` to keep the patch order.
- SigLIP2: the per-sample padding mask is extended (the tokens attend to the
  valid patches and the tokens, and every patch attends to them); mixed-camera
  batches are refused, as the mask cannot be split by camera.
- Depth Pro: one token set covers its encoders, stored in this layer order: the patch
  encoder's layers, then the image encoder's, then the FOV encoder's (when the model has
  one). The patch encoder runs every image as many overlapping tiles (a batch of tiles), so
  its layers see the tokens once per tile.
- BEiT / Data2Vec-vision: shared or per-layer relative-position bias gets zero
  rows and columns for the tokens. A user ``attention_mask`` given to
  `BeitModel` is folded into the bias by transformers; its token rows are zero
  too, so the tokens then also see padded keys.

Nothing here imports transformers: models are recognised by class name.
"""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import torch
from torch import nn

from ..patch import INNER, install
from .extend import (
    modules_named,
    pad_bias,
    pad_key_mask,
    pad_rotary,
    strip_attention,
)
from .registry import (
    Backend,
    BlockSpec,
    infer_dim,
    library_class_name,
    register_backend,
    reject_split,
    reject_tensor_args,
)

Kind = Literal["key_mask", "bias", "rotary"]


@dataclass(frozen=True)
class _Layer:
    """What one transformers layer class needs.

    Attributes:
        attention: submodule classes returning ``(output, attention_map)``.
        args: the layer's sequence-sized arguments, by name, and how to extend them.
        bias: per-layer relative-position-bias submodules (called with ``dim_size=``).
    """

    attention: frozenset[str]
    args: dict[str, Kind] = field(default_factory=lambda: {"attention_mask": "key_mask"})
    bias: frozenset[str] = frozenset()


def _rule(*attention: str, **kw: object) -> _Layer:
    return _Layer(frozenset(attention), **kw)  # type: ignore[arg-type]


_LAYERS: dict[str, _Layer] = {
    "ViTLayer": _rule("ViTAttention"),
    "DeiTLayer": _rule("DeiTAttention"),
    "ViTMAELayer": _rule("ViTMAEAttention"),
    "Dinov2Layer": _rule("Dinov2Attention"),
    "Dinov2WithRegistersLayer": _rule("Dinov2WithRegistersAttention"),
    "DPTViTLayer": _rule("DPTSelfAttention"),
    "CLIPEncoderLayer": _rule("CLIPAttention"),
    "SiglipEncoderLayer": _rule("SiglipAttention"),
    "Siglip2EncoderLayer": _rule("Siglip2Attention"),
    "DINOv3ViTLayer": _rule("DINOv3ViTAttention", args={"attention_mask": "key_mask", "position_embeddings": "rotary"}),
    "BeitLayer": _rule("BeitAttention", args={"attention_mask": "bias"}, bias=frozenset({"BeitRelativePositionBias"})),
    "Data2VecVisionLayer": _rule(
        "Data2VecVisionSelfAttention",
        "Data2VecVisionSdpaSelfAttention",
        args={"relative_position_bias": "bias"},
        bias=frozenset({"Data2VecVisionRelativePositionBias"}),
    ),
}
_WINDOWED = {"SwinLayer", "Swinv2Layer", "DonutSwinLayer", "MaskFormerSwinLayer", "HieraLayer"}


def _library_name(model: nn.Module) -> str | None:
    """The name of the model's transformers model class (its own, or a user's subclass's base)."""
    return library_class_name(model, "transformers.models")


def _is_hf(model: nn.Module) -> bool:
    return _library_name(model) is not None


_ARG_NAMES: dict[type[nn.Module], tuple[str, ...]] = {}


def _arg_names(cls: type[nn.Module]) -> tuple[str, ...]:
    """Names of a layer's positional parameters after ``(self, hidden_states)``.

    Cached in a plain dict that `_spec` fills, so a compiled forward only reads it
    (Dynamo would trace through a ``functools.cache`` and warn of silent incorrectness).
    """
    names = _ARG_NAMES.get(cls)
    if names is None:
        params = list(inspect.signature(cls.forward).parameters.values())[2:]
        names = _ARG_NAMES[cls] = tuple(p.name for p in params if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD))
    return names


def _spec(items: tuple[nn.Module, ...], dim: int, patch: int | None = None) -> BlockSpec:
    """The spec of these Hugging Face layers, their argument names cached first (`_arg_names`)."""
    for layer in items:
        _arg_names(type(layer))
    return BlockSpec(items, dim, "hf", _extend, _check_split, patch)


def _as_kwargs(block: nn.Module, args: tuple[Any, ...], kwargs: dict[str, Any]) -> dict[str, Any]:
    names = _arg_names(type(block))
    if len(args) > len(names):
        raise NotImplementedError(f"{type(block).__name__} got {len(args)} positional arguments; expected at most {names}")
    return {**dict(zip(names, args)), **kwargs}


def _extend(args: tuple[Any, ...], kwargs: dict[str, Any], m: int, block: nn.Module) -> tuple[tuple[Any, ...], dict[str, Any]]:
    """`ExtendArgs` for the layers in `_LAYERS`: extend each sequence-sized argument, and
    pass the `Swap`s that pad per-layer biases and strip returned attention maps."""
    rule = _LAYERS[type(block).__name__]
    owner = type(block).__name__
    kwargs = _as_kwargs(block, args, kwargs)
    extended = dict(kwargs)
    for name, kind in rule.args.items():
        value = kwargs.get(name)
        if value is None:
            continue
        if kind == "key_mask":
            extended[name] = pad_key_mask(value, m, owner)
        elif kind == "bias":
            extended[name] = pad_bias(value, m)
        else:  # (cos, sin) rotary tables of the patches
            cos, sin = value
            extended[name] = pad_rotary(cos, sin, m)
    reject_tensor_args((), {k: v for k, v in kwargs.items() if k not in rule.args}, m, block)
    for module in modules_named(block, rule.bias):  # kept: checkpointed layers replay after our call
        install(block, module, "forward", functools.partial(_bias_to_length, module))
    return (), {**extended, INNER: strip_attention(modules_named(block, rule.attention), m)}


def _bias_to_length(module: nn.Module, own: Callable[..., torch.Tensor] | None) -> _BiasToLength:
    return _BiasToLength(module, own)


class _BiasToLength:
    """Forward of a BEiT / Data2Vec relative-position-bias module while the model has tokens.

    The layer asks for the bias at its sequence length, ``dim_size``: with M
    tokens that is ``window area + 1 + M``. The bias is computed for the grid
    plus class token and padded with zeros for the M tokens; without tokens
    the call passes through unchanged.
    """

    def __init__(self, module: nn.Module, own: Callable[..., torch.Tensor] | None) -> None:
        self.module = module
        self.own = own

    def __call__(self, window_size: tuple[int, int], interpolate_pos_encoding: bool = False, dim_size: int | None = None) -> torch.Tensor:
        forward: Callable[..., torch.Tensor] = (
            self.own if self.own is not None else type(self.module).forward.__get__(self.module))
        length = window_size[0] * window_size[1] + 1  # (B, H, length, length) without tokens
        if dim_size is None or dim_size <= length:
            return forward(window_size, interpolate_pos_encoding, dim_size=dim_size)
        return pad_bias(forward(window_size, interpolate_pos_encoding, dim_size=length), dim_size - length)


def _check_split(args: tuple[Any, ...], kwargs: dict[str, Any], block: nn.Module) -> None:
    """Mixed-camera batches share the layer's arguments across camera groups: only
    arguments without a per-sample entry (biases ``(1, H, N, N)``, rotary tables) can be shared."""
    rule = _LAYERS[type(block).__name__]
    kwargs = _as_kwargs(block, args, kwargs)
    for name, kind in rule.args.items():
        value = kwargs.get(name)
        if kind == "rotary" or not isinstance(value, torch.Tensor):
            continue
        if value.dim() == 2 or value.shape[0] > 1:  # (B, N) keep-mask or (B, 1, N, N) mask
            raise NotImplementedError(
                f"{type(block).__name__}: its {name} has one entry per sample (shape {tuple(value.shape)}) and "
                "cannot be split by camera; run one camera per batch (tokens.use(name))"
            )
    reject_split((), {k: v for k, v in kwargs.items() if k not in rule.args}, block)


def _layer_lists(model: nn.Module) -> list[tuple[str, nn.ModuleList]]:
    """ModuleLists named ``layer``/``layers``, outside text towers (CLIP/SigLIP text encoders)."""
    found = []
    for name, module in model.named_modules():
        if not (isinstance(module, nn.ModuleList) and len(module) and name.rsplit(".", 1)[-1] in ("layer", "layers")):
            continue
        if any(part.startswith("text") for part in name.split(".")):
            continue
        found.append((name, module))
    return found


# Models with several encoders that one token set covers: the encoders, by a submodule name on
# their path, in the order their layers are stored (token index i is the i-th layer of this order).
_SEVERAL = {
    "DepthProForDepthEstimation": ("patch_encoder", "image_encoder", "fov_encoder"),
    "DepthProModel": ("patch_encoder", "image_encoder"),
}


def _patch_size(model: nn.Module) -> int | None:
    config = getattr(model, "config", None)
    for source in (config, getattr(config, "backbone_config", None)):
        size = getattr(source, "patch_size", None)
        if isinstance(size, int):
            return size
        if isinstance(size, (list, tuple)) and size and isinstance(size[0], int):
            return int(size[0])
    return None


def _several(model: nn.Module, known: list[tuple[str, nn.ModuleList]], order: tuple[str, ...]) -> BlockSpec:
    """One spec over the layers of several encoders, concatenated in `order`."""
    name = _library_name(model)
    ranked = []
    for path, layers in known:
        rank = [i for i, part in enumerate(order) if part in path.split(".")]
        if not rank:
            raise NotImplementedError(f"Hugging Face {name}: the layer list {path!r} belongs to no encoder of {list(order)}")
        ranked.append((rank[0], path, layers))
    ranked.sort()
    dims = {path: infer_dim(tuple(layers)) for _, path, layers in ranked}
    if len(set(dims.values())) > 1:
        raise NotImplementedError(
            f"Hugging Face {name}: its encoders have different widths {dims}; one token set needs one width. "
            "Add a token set per encoder with blocks=[...] on each encoder instead"
        )
    items = tuple(layer for _, _, layers in ranked for layer in layers)
    return _spec(items, next(iter(dims.values())))


def _resolve(model: nn.Module) -> BlockSpec:
    # Find the ModuleList of transformer layers by their class, not by path:
    # paths move between transformers versions (ViTModel's `encoder.layer` became `layers`).
    name = _library_name(model) or type(model).__name__
    if "TextModel" in name:
        raise NotImplementedError(
            f"Hugging Face {name} is a text encoder; calibration tokens adapt vision towers. "
            "Pass the vision model (e.g. CLIPVisionModel) instead"
        )
    lists = _layer_lists(model)
    known = [(n, m) for n, m in lists if all(type(layer).__name__ in _LAYERS for layer in m)]
    if len(known) == 1:
        items = tuple(known[0][1])
        return _spec(items, infer_dim(items), _patch_size(model))
    if len(known) > 1 and name in _SEVERAL:
        return _several(model, known, _SEVERAL[name])
    classes = sorted({type(layer).__name__ for _, m in lists for layer in m})
    windowed = sorted({type(module).__name__ for module in model.modules()} & _WINDOWED)
    if not known and windowed:
        raise NotImplementedError(
            f"Hugging Face {name} has windowed attention ({windowed}): each layer attends "
            "within windows of the patch grid, and a calibration token has no place on the grid. Use a "
            "plain-ViT backbone instead (DPT with a DINOv2 or BEiT backbone, Depth Anything)"
        )
    if not known and lists:
        raise NotImplementedError(
            f"Hugging Face {name} has layers of class {classes}, which are not known to "
            f"take a plain token sequence (known: {sorted(_LAYERS)}); pass blocks=[...] if they do"
        )
    if len(known) > 1:
        raise NotImplementedError(
            f"Hugging Face {name} has {len(known)} separate transformer encoders ({[n for n, _ in known]}); one "
            "token manager patches one encoder's layers. Pass blocks=[...] listing the layers of the encoders "
            "to adapt, in a fixed order (layerwise or shared mode), or use its depth adapter"
        )
    raise NotImplementedError(
        f"Hugging Face {name}: found no transformer layer list; supported layer classes: {sorted(_LAYERS)}. "
        "Pass blocks=[...] to choose the blocks yourself"
    )


HF_BACKEND = register_backend(Backend("hf", _is_hf, _resolve))
