"""tokenadapt: adapt frozen Vision Transformers with calibration tokens.

>>> import tokenadapt as ta
>>> ta.__version__
'0.1.0'
"""

from typing import TYPE_CHECKING, Any

from ._version import __version__
from .attach import add_calibration_tokens, load_calibration_tokens
from .backends import Backend, BlockSpec, register_backend, registered_backends
from .config import TokenSetConfig
from .io import TokenFileError, read_metadata, read_token_file
from .runtime import keep_freed_memory
from .tokens import CalibrationTokens, get_calibration_tokens

if TYPE_CHECKING:  # what the lazy names below resolve to, for IDEs and type checkers
    from .models import DepthAdapter, GenericAdapter, adapter_for, load_depth_model, register_adapter
    from .recipe import TrainConfig, evaluate, predict, train_tokens

# The recipe and the depth adapters import timm / transformers only when used.
_LAZY = {
    "DepthAdapter": "tokenadapt.models",
    "GenericAdapter": "tokenadapt.models",
    "adapter_for": "tokenadapt.models",
    "load_depth_model": "tokenadapt.models",
    "register_adapter": "tokenadapt.models",
    "TrainConfig": "tokenadapt.recipe",
    "train_tokens": "tokenadapt.recipe",
    "evaluate": "tokenadapt.recipe",
    "predict": "tokenadapt.recipe",
}


def __getattr__(name: str) -> Any:  # PEP 562: lazy attributes
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'tokenadapt' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))


__all__ = [
    "Backend",
    "BlockSpec",
    "CalibrationTokens",
    "DepthAdapter",
    "GenericAdapter",
    "TokenFileError",
    "TokenSetConfig",
    "TrainConfig",
    "__version__",
    "adapter_for",
    "add_calibration_tokens",
    "evaluate",
    "get_calibration_tokens",
    "keep_freed_memory",
    "load_calibration_tokens",
    "load_depth_model",
    "predict",
    "read_metadata",
    "read_token_file",
    "register_adapter",
    "register_backend",
    "registered_backends",
    "train_tokens",
]
