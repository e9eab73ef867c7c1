"""Model-family backends: where the transformer blocks are, and their quirks."""

from . import hf, timm  # noqa: F401  (registers the built-in backends)
from .registry import (
    Backend,
    BlockSpec,
    EncoderBlocks,
    ExplicitBlocks,
    explicit_spec,
    find_encoder,
    record_blocks,
    register_backend,
    registered_backends,
    reject_tensor_args,
    resolve_blocks,
)

__all__ = [
    "Backend",
    "BlockSpec",
    "EncoderBlocks",
    "ExplicitBlocks",
    "explicit_spec",
    "find_encoder",
    "record_blocks",
    "register_backend",
    "registered_backends",
    "reject_tensor_args",
    "resolve_blocks",
]
