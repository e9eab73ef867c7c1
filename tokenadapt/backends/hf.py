"""Hugging Face backend: ViT, Dinov2, Dinov2WithRegisters, DPT (ViT, hybrid and
Dinov2 backbones) and Depth Anything.

All of these run an ``encoder.layer`` ModuleList; the layer classes below are
known to take a plain ``(B, N, C)`` sequence. transformers >= 5 records hidden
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
    found = [
        (name, module)
        for name, module in model.named_modules()
        if isinstance(module, nn.ModuleList) and (name == "encoder.layer" or name.endswith(".encoder.layer"))
    ]
    if len(found) != 1:
        raise NotImplementedError(
            f"Hugging Face {type(model).__name__} has {len(found)} 'encoder.layer' lists "
            f"({[n for n, _ in found]}); supported: ViTModel, Dinov2Model, Dinov2Backbone, "
            "Dinov2WithRegistersModel, DPTForDepthEstimation, DepthAnythingForDepthEstimation. "
            "Pass blocks=[...] to choose the blocks yourself"
        )
    _, layers = found[0]
    classes = {type(layer).__name__ for layer in layers}
    unknown = classes - _LAYER_CLASSES
    if unknown:
        raise NotImplementedError(
            f"Hugging Face {type(model).__name__} has layers of class {sorted(unknown)}, which are not "
            f"known to take a plain token sequence (known: {sorted(_LAYER_CLASSES)}); pass blocks=[...] "
            "if they do"
        )
    items = tuple(layers)
    return BlockSpec(items, infer_dim(items), "hf")


HF_BACKEND = register_backend(Backend("hf", _is_hf, _resolve))
