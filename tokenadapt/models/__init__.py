"""Depth-model adapters: one interface over Depth Anything, Prompt Depth Anything, DPT/MiDaS,
ZoeDepth, Depth Pro and your own model.

>>> from tokenadapt.models import adapter_for, registered_adapters
>>> sorted(registered_adapters())
['DPTForDepthEstimation', 'DepthAnythingForDepthEstimation', 'DepthProForDepthEstimation', 'PromptDepthAnythingForDepthEstimation', 'ZoeDepthForDepthEstimation']
"""

from tokenadapt.models.base import DepthAdapter, OutputKind, nearest_valid_sizes, register_adapter
from tokenadapt.models.depth_pro import DepthProAdapter
from tokenadapt.models.generic import GenericAdapter
from tokenadapt.models.hf import DepthAnythingAdapter, DPTAdapter, PromptDepthAnythingAdapter, ZoeDepthAdapter
from tokenadapt.models.lookup import adapter_for, as_adapter, load_depth_model, registered_adapters

__all__ = [
    "DPTAdapter",
    "DepthAdapter",
    "DepthAnythingAdapter",
    "DepthProAdapter",
    "GenericAdapter",
    "OutputKind",
    "PromptDepthAnythingAdapter",
    "ZoeDepthAdapter",
    "adapter_for",
    "as_adapter",
    "load_depth_model",
    "nearest_valid_sizes",
    "register_adapter",
    "registered_adapters",
]
