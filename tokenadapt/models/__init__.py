"""Depth-model adapters: one interface over Depth Anything, DPT/MiDaS and your own model.

>>> from tokenadapt.models import adapter_for, registered_adapters
>>> sorted(registered_adapters())
['DPTForDepthEstimation', 'DepthAnythingForDepthEstimation']
"""

from tokenadapt.models.base import (
    DepthAdapter,
    OutputKind,
    adapter_for,
    as_adapter,
    nearest_valid_sizes,
    register_adapter,
    registered_adapters,
)
from tokenadapt.models.generic import GenericAdapter
from tokenadapt.models.hf import DepthAnythingAdapter, DPTAdapter, load_depth_model

__all__ = [
    "DPTAdapter",
    "DepthAdapter",
    "DepthAnythingAdapter",
    "GenericAdapter",
    "OutputKind",
    "adapter_for",
    "as_adapter",
    "load_depth_model",
    "nearest_valid_sizes",
    "register_adapter",
    "registered_adapters",
]
