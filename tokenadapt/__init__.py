"""tokenadapt: adapt frozen Vision Transformers with calibration tokens.

>>> import tokenadapt as ta
>>> ta.__version__
'0.1.0'
"""

__version__ = "0.1.0"

from .backends import Backend, BlockSpec, register_backend, registered_backends  # noqa: E402
from .config import TokenSetConfig  # noqa: E402
from .io import TokenFileError, load_calibration_tokens, read_metadata, read_token_file  # noqa: E402
from .tokens import CalibrationTokens, add_calibration_tokens, get_calibration_tokens  # noqa: E402

__all__ = [
    "Backend",
    "BlockSpec",
    "CalibrationTokens",
    "TokenFileError",
    "TokenSetConfig",
    "__version__",
    "add_calibration_tokens",
    "get_calibration_tokens",
    "load_calibration_tokens",
    "read_metadata",
    "read_token_file",
    "register_backend",
    "registered_backends",
]
