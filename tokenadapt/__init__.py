"""tokenadapt: adapt frozen Vision Transformers with calibration tokens."""

__version__ = "0.1.0"

__all__ = ["__version__"]
