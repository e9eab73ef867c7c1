"""tokenadapt: adapt frozen Vision Transformers with calibration tokens.

>>> import tokenadapt as ta
>>> ta.__version__
'0.1.0'
"""

__version__ = "0.1.0"

from .backends import Backend, BlockSpec, register_backend, registered_backends  # noqa: E402
from .config import TokenSetConfig  # noqa: E402
from .io import TokenFileError, load_calibration_tokens, read_metadata, read_token_file  # noqa: E402
from .runtime import keep_freed_memory  # noqa: E402
from .tokens import CalibrationTokens, add_calibration_tokens, get_calibration_tokens  # noqa: E402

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


def __getattr__(name: str):  # PEP 562: lazy attributes
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'tokenadapt' has no attribute {name!r}")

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
