"""The synthetic fisheye experiment: train on perspective renders, test on true fisheye renders.

Shared by ``examples/fisheye_demo.py`` and ``benchmarks/paper_tables.py`` so both measure the
same thing:

- training data: perspective (pinhole) renders of rooms and streets, nothing else;
- test data: ray-cast fisheye renders (never warps of perspective images) of held-out scenes,
  through Kannala-Brandt cameras drawn like the training warps, through wide equidistant
  lenses, and through the unified (Mei) model; plus perspective renders for the
  backward-compatibility check;
- variants: the base model, + calibration tokens, rectify (undistort, predict, warp back),
  full fine-tuning with the same loss; metrics AbsRel / RMSE / δ1 by the library's protocol
  (fisheye: ray distance, aligned in inverse ray distance, binned by angle from the axis), on
  valid pixels with a depth cap; the old z-disparity protocol kept as ``legacy_*`` columns.
"""

from __future__ import annotations

import copy
import math
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.utils.data import Dataset

from tokenadapt.config import DEFAULT_M
from tokenadapt.fisheye import KannalaBrandt, Pinhole, UnifiedCamera, sample_fisheye_cameras
from tokenadapt.models import GenericAdapter
from tokenadapt.recipe import DEFAULT_SOURCE_FOV, TrainConfig, mean_scores, score_batch, train_tokens
from tokenadapt.recipe.baselines import rectify
from tokenadapt.synthetic.dataset import SyntheticDepthDataset
from tokenadapt.synthetic.sandbox import SandboxDepthModel, load_sandbox_model
from tokenadapt.tokens import get_calibration_tokens

__all__ = ["ExperimentConfig", "TestSet", "make_test_sets", "make_train_set", "run_variant", "sandbox_adapter", "score"]


@dataclass(frozen=True)
class ExperimentConfig:
    """One run of the experiment (sizes chosen for a 2-core CPU)."""

    size: int = 64  # render and model size (square), a multiple of the sandbox's patch
    source_fov: float = DEFAULT_SOURCE_FOV  # horizontal FOV of the perspective training renders
    train_images: int = 512  # perspective renders, rooms and streets alternating
    test_images: int = 32  # per family and test camera
    steps: int = 300
    batch_size: int = 16
    lr: float = 1e-3  # tokens; the paper's 1e-4 is for 100k-image runs on large models
    finetune_lr: float = 1e-4
    m: int = DEFAULT_M
    depth_cap: float = 80.0
    seed: int = 0


@dataclass
class TestSet:
    """Renders of one family through one camera kind; ``cameras[i]`` took ``images[i]``."""

    name: str
    images: torch.Tensor  # (N, 3, H, W)
    depth: torch.Tensor  # (N, H, W) z-depth, 0 where invalid
    raydist: torch.Tensor  # (N, H, W) distance along each pixel's ray, 0 where invalid
    valid: torch.Tensor  # (N, H, W) bool
    cameras: list[Any]
    fisheye: bool


class _Cached(Dataset):
    """Renders computed once (rendering every epoch would dominate a CPU run)."""

    def __init__(self, source: Dataset) -> None:
        items = [source[i] for i in range(len(source))]  # type: ignore[arg-type]
        self.items = [{"image": it["image"], "depth": it["depth"], "valid": it["valid"]} for it in items]

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        return self.items[index]


def sandbox_adapter(model: SandboxDepthModel | None = None) -> GenericAdapter:
    """The sandbox model behind the depth-adapter interface (it normalizes inside)."""
    model = model if model is not None else load_sandbox_model()
    return GenericAdapter(model, blocks=list(model.blocks), patch_size=model.patch_size, mean=(0.0, 0.0, 0.0),
                          std=(1.0, 1.0, 1.0), output_kind="disparity", decoder=model.decoder_stages())


def source_camera(cfg: ExperimentConfig) -> Pinhole:
    return Pinhole.from_fov(cfg.source_fov, cfg.size, cfg.size)


def make_train_set(cfg: ExperimentConfig) -> Dataset:
    """Perspective renders only (the recipe never sees a real fisheye image)."""
    return _Cached(SyntheticDepthDataset("mixed", source_camera(cfg), cfg.train_images, seed=10_000 + cfg.seed))


def _paper_like_camera(cfg: ExperimentConfig) -> Callable[[torch.Generator], KannalaBrandt]:
    """A Kannala-Brandt camera drawn like the training warps (paper sampler, frame filled)."""
    source = source_camera(cfg).to(dtype=torch.float64)

    def draw(gen: torch.Generator) -> KannalaBrandt:
        cams = sample_fisheye_cameras(1, source, gen)
        p = {k: v[0] for k, v in cams.params().items()}
        return KannalaBrandt(p["fx"], p["fy"], p["cx"], p["cy"], p["k1"], p["k2"], p["k3"], p["k4"],
                             cfg.size, cfg.size, max_theta=p["max_theta"]).to(dtype=torch.float32)

    return draw


def test_cameras(cfg: ExperimentConfig) -> dict[str, Any]:
    """Camera kinds of the test sets: name -> a camera or a per-item camera draw."""
    s = cfg.size
    return {
        "perspective": source_camera(cfg),
        "kb-paper": _paper_like_camera(cfg),
        "kb-120": KannalaBrandt.equidistant(120.0, s, s),
        "kb-160": KannalaBrandt.equidistant(160.0, s, s),
        "unified-150": UnifiedCamera.from_fov(150.0, s, s, xi=1.0),
    }


def make_test_sets(cfg: ExperimentConfig, kinds: list[str] | None = None) -> dict[str, TestSet]:
    """Held-out renders (other seeds than training) of both families through each camera kind."""
    out = {}
    for kind, camera in test_cameras(cfg).items():
        if kinds is not None and kind not in kinds:
            continue
        for f, family in enumerate(("room", "street")):
            data = SyntheticDepthDataset(family, camera, cfg.test_images, seed=50_000 + 97 * cfg.seed + f)
            items = [data[i] for i in range(len(data))]
            gen_cams = [data.camera_for(i) for i in range(len(data))]
            out[f"{family}/{kind}"] = TestSet(
                f"{family}/{kind}", torch.stack([it["image"] for it in items]), torch.stack([it["depth"] for it in items]),
                torch.stack([it["raydist"] for it in items]), torch.stack([it["valid"] for it in items]), gen_cams,
                kind != "perspective",
            )
    return out


def score(pred_disparity: torch.Tensor, test: TestSet, cfg: ExperimentConfig, covered: torch.Tensor | None = None) -> dict[str, Any]:
    """Mean metrics by the library's protocol (`tokenadapt.recipe.score_batch`), per image.

    Fisheye sets compare ray distance, aligned by scale and shift in inverse ray distance, with
    metrics also binned by angle from the axis; perspective sets compare z-depth. ``legacy_*``
    keys hold the old whole-frame z-disparity protocol for comparison. ``covered`` is the mean
    share of scorable pixels a method predicted (rectify covers less than the frame).
    """
    rows = score_batch(pred_disparity, test.raydist, test.valid, output_kind="disparity", gt_kind="raydist",
                       camera=test.cameras, covered=covered, depth_cap=cfg.depth_cap)
    summary: dict[str, Any] = mean_scores(rows)
    legacy = mean_scores(score_batch(pred_disparity, test.depth, test.valid, output_kind="disparity", gt_kind="zdepth",
                                     camera=test.cameras, covered=covered, depth_cap=cfg.depth_cap,
                                     protocol="legacy-zdisparity", angle_bins=()))
    summary.update({f"legacy_{k}": legacy[k] for k in ("abs_rel", "rmse", "delta1")})
    summary["covered"] = 1.0 - summary.get("uncovered", 0.0)
    return summary


@torch.no_grad()
def _predict(adapter: GenericAdapter, images: torch.Tensor, batch: int = 32) -> torch.Tensor:
    return torch.cat([adapter(images[i : i + batch]) for i in range(0, len(images), batch)])


def predict_rectify(adapter: GenericAdapter, test: TestSet) -> tuple[torch.Tensor, torch.Tensor]:
    """Undistort each fisheye image with its known camera, predict, warp back."""
    preds, covered = [], []
    with torch.no_grad():
        for image, camera in zip(test.images, test.cameras):
            # A pinhole view as wide as the lens, up to 120 degrees (wider stretches the edges badly).
            fov = float(camera.fov_deg())
            p, c = rectify(adapter, image[None], camera, fov_deg=120.0 if math.isnan(fov) else min(max(fov, 40.0), 120.0))
            preds.append(p)
            covered.append(c)
    return torch.cat(preds), torch.cat(covered)


def run_variant(
    variant: str,
    base: SandboxDepthModel,
    train_set: Dataset,
    tests: dict[str, TestSet],
    cfg: ExperimentConfig,
    *,
    out_dir: str | Path | None = None,
    progress: bool = False,
    **train_overrides: Any,
) -> dict[str, dict[str, float]]:
    """Train (if needed) and score one variant on every test set.

    Args:
        variant: ``base``, ``tokens``, ``rectify`` or ``finetune``.
        base: the sandbox model (not modified: each variant works on a copy).
        train_overrides: `TrainConfig` fields for the training variants (loss, mode, ...).

    Returns:
        ``{test name: metrics}``.
    """
    model = copy.deepcopy(base).eval()
    adapter = sandbox_adapter(model)
    if variant in ("tokens", "finetune"):
        train_cfg = TrainConfig(
            steps=cfg.steps, batch_size=cfg.batch_size, lr=cfg.lr if variant == "tokens" else cfg.finetune_lr,
            size=(cfg.size, cfg.size), m=cfg.m, source_fov=cfg.source_fov, seed=cfg.seed, log_every=10,
            checkpoint_every=cfg.steps, method="tokens" if variant == "tokens" else "finetune",
        )
        train_cfg = replace(train_cfg, **train_overrides)
        with tempfile.TemporaryDirectory() as tmp:
            train_tokens(adapter, train_set, Path(out_dir) / variant if out_dir else tmp, train_cfg, progress=progress)
        model.eval()
    elif variant not in ("base", "rectify"):
        raise ValueError(f"variant={variant!r}; use base, tokens, rectify or finetune")
    results = {}
    for name, test in tests.items():
        if variant == "rectify" and test.fisheye:
            pred, covered = predict_rectify(adapter, test)
            results[name] = score(pred, test, cfg, covered)
            continue
        tokens = get_calibration_tokens(model)
        use_tokens = variant == "tokens" and test.fisheye
        if tokens is not None and not use_tokens:
            with tokens.disabled():
                results[name] = score(_predict(adapter, test.images), test, cfg)
        else:
            results[name] = score(_predict(adapter, test.images), test, cfg)
    return results


def parameter_share(base: nn.Module, cfg: ExperimentConfig) -> float:
    """Token parameters as a share of the model's: L·M·F / params."""
    n = sum(p.numel() for p in base.parameters())
    return len(base.blocks) * cfg.m * base.embed_dim / n
