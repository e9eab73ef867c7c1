"""The fisheye recipe: data, evaluation, inference and baselines built on the depth adapters.

Each entry point is a function with keyword arguments that a thin CLI can call:
:func:`train_tokens`, :func:`evaluate`, :func:`predict`.
"""

from tokenadapt.recipe.align import align, default_alignment
from tokenadapt.recipe.data import DatasetMeta, DepthDataset, ImageFolder, as_image_dataset, resize_crop
from tokenadapt.recipe.evaluate import EvalReport, evaluate, evaluate_adapter
from tokenadapt.recipe.metrics import METRIC_NAMES, batch_metrics, depth_metrics, mean_metrics, valid_mask
from tokenadapt.recipe.predict import colorize, infer, predict
from tokenadapt.recipe.train import TrainConfig, TrainResult, TrainingError, train_tokens

__all__ = [
    "METRIC_NAMES",
    "DatasetMeta",
    "DepthDataset",
    "EvalReport",
    "ImageFolder",
    "TrainConfig",
    "TrainResult",
    "TrainingError",
    "align",
    "as_image_dataset",
    "batch_metrics",
    "colorize",
    "default_alignment",
    "depth_metrics",
    "evaluate",
    "evaluate_adapter",
    "infer",
    "mean_metrics",
    "predict",
    "resize_crop",
    "train_tokens",
    "valid_mask",
]
