"""The fisheye recipe: data, evaluation, inference and baselines built on the depth adapters.

Each entry point is a function with keyword arguments that a thin CLI can call:
:func:`train_tokens`, :func:`evaluate`, :func:`predict`.
"""

from tokenadapt.recipe.align import align, align_fit, default_alignment, fit_scale, fit_scale_shift
from tokenadapt.recipe.config import DEFAULT_SOURCE_FOV, TrainConfig
from tokenadapt.recipe.data import DatasetMeta, DepthDataset, ImageFolder, as_image_dataset, resize_crop
from tokenadapt.recipe.evaluate import EvalReport, evaluate, evaluate_adapter
from tokenadapt.recipe.fisheye_data import FisheyeDepthSet
from tokenadapt.recipe.loss import fisheye_depth_loss
from tokenadapt.recipe.metrics import METRIC_NAMES, batch_metrics, depth_metrics, mean_metrics, valid_mask
from tokenadapt.recipe.predict import colorize, infer, predict
from tokenadapt.recipe.protocol import DEFAULT_ANGLE_BINS, ScoreOptions, pixel_angles, to_depth
from tokenadapt.recipe.run import TrainingError, TrainingRun
from tokenadapt.recipe.score import compare, is_scored, mean_scores, score, score_batch
from tokenadapt.recipe.train import TrainResult, train_tokens

__all__ = [
    "DEFAULT_ANGLE_BINS",
    "DEFAULT_SOURCE_FOV",
    "METRIC_NAMES",
    "DatasetMeta",
    "DepthDataset",
    "EvalReport",
    "FisheyeDepthSet",
    "ImageFolder",
    "ScoreOptions",
    "TrainConfig",
    "TrainResult",
    "TrainingError",
    "TrainingRun",
    "align",
    "align_fit",
    "as_image_dataset",
    "batch_metrics",
    "colorize",
    "compare",
    "default_alignment",
    "depth_metrics",
    "evaluate",
    "evaluate_adapter",
    "fisheye_depth_loss",
    "fit_scale",
    "fit_scale_shift",
    "infer",
    "is_scored",
    "mean_metrics",
    "mean_scores",
    "pixel_angles",
    "predict",
    "resize_crop",
    "score",
    "score_batch",
    "to_depth",
    "train_tokens",
    "valid_mask",
]
