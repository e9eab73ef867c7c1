"""Training the sandbox model: pinhole renders only, MiDaS scale-and-shift-invariant loss.

The recipe renders a fixed training set once (rendering every step would cost more than the
model), then runs AdamW with warm-up and cosine decay on random, horizontally flipped
batches (with ``augment``, also photometric jitter and zoom: ``tokenadapt_lab.augment``). Everything is seeded, so the same config reproduces the same weights on the same
machine and library versions.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from tokenadapt.recipe import mean_scores, score_batch
from tokenadapt.recipe.loss import GRADIENT_WEIGHT, gradient_matching_loss, normalized_disparity, ssi_loss
from tokenadapt.synthetic.sandbox import SandboxConfig, SandboxDepthModel, default_weights_path, save_sandbox_model
from tokenadapt_lab.augment import AugmentConfig, augment_batch

__all__ = ["SandboxTrainConfig", "fit", "train_sandbox", "training_set"]


@dataclass(frozen=True)
class SandboxTrainConfig:
    """The training recipe; ``to_dict`` is recorded in the weights file's metadata."""

    seed: int = 0
    image_size: int = 64  # 64 px keeps a step at 0.4-0.8 s on one shared CPU core
    train_images: int = 10000  # rendered once, the families in turn
    families: tuple[str, ...] | None = None  # scene families to train on; None: rooms and streets (the first recipe)
    val_images: int = 128  # held-out pinhole renders scored during training
    pinhole_fov_range: tuple[float, float] = (50.0, 80.0)  # pinhole horizontal FOV range
    steps: int = 4000
    batch_size: int = 16
    lr: float = 4e-4
    weight_decay: float = 0.05
    warmup: int = 150
    grad_weight: float = GRADIENT_WEIGHT  # weight of the multi-scale gradient-matching term (0.5)
    log_every: int = 250
    augment: AugmentConfig | None = None  # photometric jitter + zoom (tokenadapt_lab.augment); None: flips only
    model: SandboxConfig = SandboxConfig()

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


TRAIN_SEED, VAL_SEED = 1000, 2000  # dataset seeds of the training and validation renders, plus the recipe's seed


def training_set(recipe: SandboxTrainConfig | dict[str, Any], split: str = "train"):
    """The ``SyntheticDepthDataset`` a recipe trains (``split="train"``) or validates (``"val"``) on.

    ``recipe`` is a config or its ``to_dict()`` (the ``recipe`` a weights file records), so a trained model's
    own training renders can be re-rendered item by item without rendering the whole set.
    """
    from tokenadapt.synthetic.dataset import SyntheticDepthDataset, random_pinhole

    r = recipe.to_dict() if isinstance(recipe, SandboxTrainConfig) else recipe
    if split not in ("train", "val"):
        raise ValueError(f"split={split!r}; expected 'train' or 'val'")
    size = r["image_size"]
    camera = random_pinhole(size, size, tuple(r["pinhole_fov_range"]))
    n, base = (r["train_images"], TRAIN_SEED) if split == "train" else (r["val_images"], VAL_SEED)
    families = tuple(r["families"]) if r["families"] else None
    return SyntheticDepthDataset("mixed", camera, n, seed=base + r["seed"], families=families)


def train_sandbox(
    cfg: SandboxTrainConfig | None = None,
    log: Callable[[str], None] = print,
    progress: bool = True,
    out: str | Path | None = None,
    device: str | torch.device = "cpu",
) -> tuple[SandboxDepthModel, dict[str, Any]]:
    """Train a sandbox model from scratch with recipe ``cfg`` and save it (atomically).

    Args:
        cfg: the recipe.
        log: where progress lines go.
        progress: show a progress bar while rendering the training set.
        out: weights file to write; ``None`` means ``default_weights_path()``, so a first use
            without shipped weights trains once and caches the result where
            ``load_sandbox_model()`` looks.
        device: where the model trains; renders stay on the CPU and each batch moves there
            (the weights file is written from CPU tensors either way).

    Returns:
        ``(model, summary)``: the model in eval mode and the JSON-serialisable summary (final
        loss, held-out AbsRel / delta1, wall time, recipe) also stored in the file's metadata.
    """
    cfg = cfg if cfg is not None else SandboxTrainConfig()
    torch.manual_seed(cfg.seed)
    t0 = time.time()
    train = training_set(cfg).stack(progress=progress)
    val = training_set(cfg, "val").stack()
    log(f"rendered {cfg.train_images} + {cfg.val_images} pinhole images of {cfg.families or ('room', 'street')} "
        f"in {time.time() - t0:.0f} s")

    model = SandboxDepthModel(cfg.model).to(device)
    running = fit(model, train, val, cfg, log, device)
    model.eval()
    scores = evaluate(model, val)
    model = model.cpu()
    summary = {"final_loss": running, "val_abs_rel": scores["abs_rel"], "val_delta1": scores["delta1"],
               "train_seconds": time.time() - t0, "threads": torch.get_num_threads(), "device": str(device), "recipe": cfg.to_dict()}
    path = save_sandbox_model(model, out if out is not None else default_weights_path(), extra=summary)
    log(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB)")
    return model, summary


def fit(model: torch.nn.Module, train: dict[str, torch.Tensor], val: dict[str, torch.Tensor], cfg: SandboxTrainConfig,
        log: Callable[[str], None] = print, device: str | torch.device = "cpu") -> float:
    """The recipe's optimisation of ``model`` (any module mapping images to relative disparity, already on
    ``device``) on stacked renders ``train``, scored on ``val`` every ``cfg.log_every`` steps; the running loss.

    ``train_sandbox`` calls it on a ``SandboxDepthModel``; ``benchmarks/conv_probe.py`` on a convolutional probe.
    """
    log(f"model: {sum(p.numel() for p in model.parameters()) / 1e6:.2f} M parameters")
    decay = [p for n, p in model.named_parameters() if p.ndim >= 2 and "pos_embed" not in n]
    rest = [p for n, p in model.named_parameters() if p.ndim < 2 or "pos_embed" in n]
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay}, {"params": rest, "weight_decay": 0.0}], lr=cfg.lr)

    def lr_at(step: int) -> float:
        if step < cfg.warmup:
            return cfg.lr * (step + 1) / cfg.warmup
        return cfg.lr * 0.5 * (1 + math.cos(math.pi * (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)))

    gen = torch.Generator().manual_seed(cfg.seed)
    n = train["image"].shape[0]
    running, t_train = 0.0, time.time()
    model.train()
    for step in range(cfg.steps):
        idx = torch.randint(n, (cfg.batch_size,), generator=gen)
        images = train["image"][idx].float() / 255
        depth, mask = train["depth"][idx], train["valid"][idx]
        flip = torch.rand(cfg.batch_size, generator=gen) < 0.5
        images = torch.where(flip[:, None, None, None], images.flip(-1), images)
        depth = torch.where(flip[:, None, None], depth.flip(-1), depth)
        mask = torch.where(flip[:, None, None], mask.flip(-1), mask)
        if cfg.augment is not None:
            images, depth, mask = augment_batch(images, depth, mask, cfg.augment, gen)
        images, depth, mask = images.to(device), depth.to(device), mask.to(device)
        gt = normalized_disparity(depth, mask)
        for group in opt.param_groups:
            group["lr"] = lr_at(step)
        pred = model(images)
        loss, aligned = ssi_loss(pred, gt, mask)
        loss = loss + cfg.grad_weight * gradient_matching_loss(aligned, gt, mask)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        running = loss.item() if step == 0 else 0.98 * running + 0.02 * loss.item()
        if (step + 1) % cfg.log_every == 0 or step + 1 == cfg.steps:
            scores = evaluate(model, val)
            model.train()
            log(f"step {step + 1}/{cfg.steps} loss {running:.4f} val AbsRel {scores['abs_rel']:.3f} "
                f"d1 {scores['delta1']:.3f} ({time.time() - t_train:.0f} s)")
    return running


@torch.no_grad()
def evaluate(model: SandboxDepthModel, data: dict[str, torch.Tensor], batch_size: int = 32) -> dict[str, float]:
    """AbsRel / delta1 of ``model`` on stacked renders (``SyntheticDepthDataset.stack`` output)."""
    model.eval()
    device = next(model.parameters()).device
    preds = [model(data["image"][i : i + batch_size].to(device).float() / 255).cpu()
             for i in range(0, data["image"].shape[0], batch_size)]
    # The library's protocol; pinhole renders, so z-depth, aligned by scale and shift in disparity.
    rows = score_batch(torch.cat(preds), data["depth"], data["valid"], output_kind="disparity", depth="zdepth",
                       angle_bins=())
    return mean_scores(rows)
