"""Hugging Face backend: ViT, Dinov2, Dinov2WithRegisters, DPT (ViT, hybrid and
Dinov2 backbones) and Depth Anything.

All of these run a ModuleList of layers (``encoder.layer`` or ``layers``); the
layer classes below are known to take a plain ``(B, N, C)`` sequence. transformers >= 5 records hidden
states with forward hooks on these layer instances, which is why the core
replaces each layer's ``forward`` instead of wrapping the layer: the hooks then
see the stripped output.

Nothing here imports transformers: models are recognised by module name.
"""

from __future__ import annotations

from torch import nn

from .registry import Backend, BlockSpec, infer_dim, register_backend

_LAYER_CLASSES = {"ViTLayer", "Dinov2Layer", "Dinov2WithRegistersLayer", "DPTViTLayer"}


def _is_hf(model: nn.Module) -> bool:
    return type(model).__module__.startswith("transformers.")


def _resolve(model: nn.Module) -> BlockSpec:
    # Find the ModuleList of transformer layers by their class, not by path:
    # paths move between transformers versions (ViTModel's `encoder.layer` became `layers`).
    lists = [
        (name, module)
        for name, module in model.named_modules()
        if isinstance(module, nn.ModuleList) and len(module) and name.rsplit(".", 1)[-1] in ("layer", "layers")
    ]
    known = [(n, m) for n, m in lists if all(type(layer).__name__ in _LAYER_CLASSES for layer in m)]
    if len(known) == 1:
        items = tuple(known[0][1])
        return BlockSpec(items, infer_dim(items), "hf")
    if not known and lists:
        classes = sorted({type(layer).__name__ for _, m in lists for layer in m})
        raise NotImplementedError(
            f"Hugging Face {type(model).__name__} has layers of class {classes}, which are not known to "
            f"take a plain token sequence (known: {sorted(_LAYER_CLASSES)}); pass blocks=[...] if they do"
        )
    raise NotImplementedError(
        f"Hugging Face {type(model).__name__}: found {len(known)} transformer layer lists "
        f"({[n for n, _ in known]}); supported: ViTModel, Dinov2Model, Dinov2Backbone, "
        "Dinov2WithRegistersModel, DPTForDepthEstimation, DepthAnythingForDepthEstimation. "
        "Pass blocks=[...] to choose the blocks yourself"
    )


HF_BACKEND = register_backend(Backend("hf", _is_hf, _resolve))
