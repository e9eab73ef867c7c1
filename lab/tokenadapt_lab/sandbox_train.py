"""Training the sandbox model: pinhole renders only, MiDaS scale-and-shift-invariant loss.

The recipe renders a fixed training set once (rendering every step would cost more than the
model), then runs AdamW with warm-up and cosine decay on random, horizontally flipped
batches (with ``augment``, also photometric jitter and zoom: ``tokenadapt_lab.augment``). Everything is seeded, so the same config reproduces the same weights on the same
machine and library versions.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from tokenadapt.recipe import mean_scores, score_batch
from tokenadapt.recipe.loss import GRADIENT_WEIGHT, gradient_matching_loss, normalized_disparity, ssi_loss
from tokenadapt.synthetic.sandbox import (
    SandboxConfig,
    SandboxDepthModel,
    default_weights_path,
    load_sandbox_checkpoint,
    save_sandbox_checkpoint,
    save_sandbox_model,
)
from tokenadapt_lab.augment import AugmentConfig, augment_batch

__all__ = ["PRECISIONS", "RECIPES", "SHIPPED_RECIPE", "TARGETS", "FitState", "ResumeError", "SandboxTrainConfig",
           "bf16_is_native", "checkpoint_path", "fit", "load_checkpoint", "renders_path", "resume_point", "save_checkpoint", "snapshot_path",
           "train_sandbox", "training_set"]

PRECISIONS = ("fp32", "bf16")
"""``SandboxTrainConfig.precision`` values: full precision, or the forward pass under bfloat16 autocast."""


def bf16_is_native(device: str | torch.device = "cpu") -> bool:
    """Whether bfloat16 autocast runs in hardware on ``device``: a CUDA device that supports it, or a CPU with
    AVX512-BF16 or AMX (oneDNN's check). Elsewhere a CPU emulates it: a training step of the zero-shot sandbox took
    21x as long as in fp32 on an AVX2-only EPYC (``benchmarks/train_precision.py``, session 14)."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    return device.type == "cpu" and bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


TARGETS = {"zdepth": "depth", "raydist": "raydist"}
"""``SandboxTrainConfig.target`` values and the render key (``SyntheticDepthDataset.stack``) each trains on. A
``"raydist"`` sandbox predicts inverse ray distance: a lab model for the zero-shot study, not a stand-in the recipe's
z-depth teachers (``RecipeConfig.loss_depth``) know how to convert."""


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
    precision: str = "fp32"  # "bf16": the model's forward under bfloat16 autocast (loss, weights, optimiser in fp32)
    target: str = "zdepth"  # what the relative disparity inverts: z-depth (as MiDaS / Depth Anything), or "raydist"

    def __post_init__(self) -> None:
        if self.target not in TARGETS:
            raise ValueError(f"target={self.target!r}; expected one of {tuple(TARGETS)} (z-depth, as the foundation "
                             "models, or ray distance, what the zero-shot and fisheye protocols compare)")
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision={self.precision!r}; expected one of {PRECISIONS} "
                             "('bf16' autocasts the forward pass, about 1.5x faster on a CPU with AVX512-BF16)")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


# every family but avenue, 40-100 deg pinholes, a stride-16 hybrid ViT with a U-Net decoder (2.89 M): the weights
# shipped in sessions 14-28 (2.2 h on two CPU threads); held out, towns fail the zero-shot bar (benchmarks/lofo.py)
# and the other six families held out pass it (benchmarks/RESULTS.md). fp32 runs at full speed on any CPU; the
# terrain, clutter and shaped-room hold-outs were trained with --precision bf16 (1.4-1.7x faster where the CPU has
# AVX512-BF16, about 20x slower where it has not)
_ZERO_SHOT = SandboxTrainConfig(
    train_images=48000, families=("room", "street", "shaped_room", "corridor", "clutter", "terrain", "town", "tabletop"),
    pinhole_fov_range=(40.0, 100.0), steps=16000,
    model=SandboxConfig(patch_size=16, embed_dim=128, num_heads=2, stem="hybrid", stem_widths=(24, 48, 96, 96),
                        decoder="unet"))

RECIPES: dict[str, SandboxTrainConfig] = {
    # rooms and streets, 50-80 deg pinholes, a patch-projection ViT + DPT (4.8 M): the first sandbox. It learned its
    # generator: on rooms of an independent renderer it scores no better than an image-independent prior.
    "first": SandboxTrainConfig(),
    "zero-shot": _ZERO_SHOT,
    # zero-shot with a ninth family, avenue: straight streets with the newer families' variety of texture, light and
    # sky, seen from 1-2.2 m or raised 3-12 m. Towns held out failed the bar under zero-shot (session 18), and street,
    # their nearest family, has a fixed look and eye-level cameras only; this recipe tests that account of the failure.
    # Held out under it, every family passes (sessions 20-28; corridors at their step-12,000 snapshot); held out
    # together with avenue, towns train the model of town held out under zero-shot, which fails (sessions 18 and 21).
    # The shipped weights' recipe since session 28 (about 2.6 h on two CPU threads)
    "zero-shot-9": dataclasses.replace(_ZERO_SHOT, families=(*_ZERO_SHOT.families, "avenue")),
}
"""Named training recipes; ``scripts/train_sandbox.py --recipe NAME`` starts from one (its flags replace options)."""
SHIPPED_RECIPE = "zero-shot-9"
"""The recipe of the shipped weights (``default_weights_path()``): what ``train_sandbox()`` trains without a config."""


@dataclass
class FitState:
    """Where ``fit`` stands after ``step`` steps: with the model's weights, all it needs to go on bit for bit."""

    step: int
    running: float  # the running loss
    optimizer: dict[str, Any]  # ``torch.optim.AdamW.state_dict()``
    generator: torch.Tensor  # the batch generator's state (``torch.Generator.get_state()``)
    seconds: float = 0.0  # wall time of the run so far, rendering included


class ResumeError(ValueError):
    """A checkpoint that cannot be resumed (another recipe's, or not a checkpoint); raised before anything renders."""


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
    snapshot_every: int = 0,
    resume: bool = False,
) -> tuple[SandboxDepthModel, dict[str, Any]]:
    """Train a sandbox model from scratch with recipe ``cfg`` and save it (atomically).

    Args:
        cfg: the recipe; ``None``: the shipped weights' (``RECIPES[SHIPPED_RECIPE]``).
        log: where progress lines go.
        progress: show a progress bar while rendering the training set.
        out: weights file to write; ``None`` means ``default_weights_path()``, so a first use
            without shipped weights trains once and caches the result where
            ``load_sandbox_model()`` looks.
        device: where the model trains; renders stay on the CPU and each batch moves there
            (the weights file is written from CPU tensors either way).
        snapshot_every: also write the model after every this many steps (0: never), beside ``out`` as
            ``NAME.stepN.safetensors`` with the same metadata plus ``snapshot_step``: a long run keeps what it
            learned if stopped, and one run shows the scores along its schedule (mid-schedule weights are not
            those of a shorter run: the learning rate has not decayed yet). Each snapshot also replaces the run's
            checkpoint ``NAME.resume.safetensors`` (``checkpoint_path``: full-precision weights, optimiser and batch
            generator), which is removed once ``out`` is written; so are the training renders such a run keeps in
            ``NAME.renders.safetensors`` (``renders_path``; 50 kB an image at 64 px) for a resume to load.
        resume: go on from ``checkpoint_path(out)`` when it exists (else start at step 0, and say so): the
            training set is loaded from ``renders_path(out)`` when that file holds it (else rendered again), and
            the run continues exactly as if it had never stopped. The
            checkpoint must come from the same recipe ``cfg``; a different one raises ``ResumeError`` before
            anything renders.

    Returns:
        ``(model, summary)``: the model in eval mode and the JSON-serialisable summary (final
        loss, held-out AbsRel / delta1, wall time, recipe) also stored in the file's metadata.
    """
    cfg = cfg if cfg is not None else RECIPES[SHIPPED_RECIPE]
    if snapshot_every < 0:
        raise ValueError(f"snapshot_every={snapshot_every}; expected 0 (no snapshots) or a positive step count")
    if cfg.precision == "bf16" and not bf16_is_native(device):
        log(f"warning: precision='bf16' on {device}, which has no bfloat16 hardware (CPU capability "
            f"{torch.backends.cpu.get_cpu_capability()}): it is emulated, about 20x slower than fp32 a step. Train "
            "with precision='fp32' (--precision fp32) unless the run must match a bf16 one")
    path = Path(out if out is not None else default_weights_path())
    ckpt = checkpoint_path(path)
    found = resume_point(cfg, path) if resume else None
    weights, start = found if found is not None else ({}, None)
    if start is not None:
        log(f"resuming {ckpt} at step {start.step} of {cfg.steps}")
    elif resume:
        log(f"no checkpoint at {ckpt}; starting at step 0")
    torch.manual_seed(cfg.seed)
    t0 = time.time() - (start.seconds if start is not None else 0.0)
    clock = time.time()
    if snapshot_every:  # a run that can be resumed keeps its renders until it ends, so a resume need not redo them
        train, loaded = training_set(cfg).stack_cached(renders_path(path), progress=progress)
    else:
        train, loaded = training_set(cfg).stack(progress=progress), False
    val = training_set(cfg, "val").stack()
    how = f"loaded {cfg.train_images} training renders from {renders_path(path)}" if loaded else (
        f"rendered {cfg.train_images}")
    log(f"{how} + {cfg.val_images} pinhole images of {cfg.families or ('room', 'street')} in {time.time() - clock:.0f} s")

    def summary_of(model: SandboxDepthModel, running: float | None) -> dict[str, Any]:
        scores = evaluate(model, val, target=cfg.target)
        return {"final_loss": running, "val_abs_rel": scores["abs_rel"], "val_delta1": scores["delta1"],
                "train_seconds": time.time() - t0, "threads": torch.get_num_threads(), "device": str(device),
                "recipe": cfg.to_dict()}

    def snapshot(step: int, model: torch.nn.Module) -> None:
        assert isinstance(model, SandboxDepthModel)
        written = save_sandbox_model(model, snapshot_path(path, step), extra={**summary_of(model, None), "snapshot_step": step})
        log(f"wrote snapshot {written}")

    def checkpoint(model: torch.nn.Module, state: FitState) -> None:
        state.seconds = time.time() - t0
        save_checkpoint(ckpt, model, state, cfg)

    model = SandboxDepthModel(cfg.model).to(device)
    if start is not None:
        model.load_state_dict(weights)
    running = fit(model, train, val, cfg, log, device, snapshot_every, snapshot, checkpoint=checkpoint, resume=start)
    model.eval()
    summary = summary_of(model, running)
    model = model.cpu()
    path = save_sandbox_model(model, path, extra=summary)
    log(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB)")
    if ckpt.is_file():
        ckpt.unlink()  # the run is complete: its checkpoint (3x the model's size) has served
    renders_path(path).unlink(missing_ok=True)  # and its renders (50 kB an image at 64 px)
    return model, summary


def resume_point(cfg: SandboxTrainConfig, out: str | Path) -> tuple[dict[str, torch.Tensor], FitState] | None:
    """The weights and ``FitState`` to resume recipe ``cfg`` writing ``out`` from; ``None`` without a checkpoint.

    Raises:
        ResumeError: the checkpoint was written by another recipe (the message names the options that differ),
            or it is not a checkpoint.
    """
    ckpt = checkpoint_path(out)
    if not ckpt.is_file():
        return None
    try:
        saved_recipe, weights, state = load_checkpoint(ckpt)
    except ValueError as err:
        raise ResumeError(str(err)) from None
    ours = json.loads(json.dumps(cfg.to_dict()))
    saved_recipe = _with_later_defaults(saved_recipe)
    if saved_recipe != ours:
        diff = {k: (saved_recipe.get(k), ours.get(k)) for k in sorted(set(saved_recipe) | set(ours))
                if saved_recipe.get(k) != ours.get(k)}
        raise ResumeError(f"resume: {ckpt} was written by another recipe, {diff} (saved, now); resume with the "
                         "options it started with, or write to another out")
    return weights, state


def _with_later_defaults(recipe: dict[str, Any]) -> dict[str, Any]:
    """``recipe`` (a checkpoint's) with the options added since it was written at their defaults.

    Every option added to ``SandboxTrainConfig`` or ``SandboxConfig`` defaults to what the code did before it
    existed (``stem_stride`` 1, ``target`` z-depth, ...), so a checkpoint without it was written by that recipe.
    """
    filled = {**json.loads(json.dumps(SandboxTrainConfig().to_dict())), **recipe}
    if isinstance(recipe.get("model"), dict):
        filled["model"] = {**json.loads(json.dumps(SandboxConfig().to_dict())), **recipe["model"]}
    return filled


def checkpoint_path(out: str | Path) -> Path:
    """The checkpoint ``train_sandbox(out=out, snapshot_every=...)`` keeps while it runs: ``NAME.resume.safetensors``."""
    out = Path(out)
    return out.with_name(f"{out.stem}.resume{out.suffix}")


def save_checkpoint(path: str | Path, model: torch.nn.Module, state: FitState, cfg: SandboxTrainConfig) -> Path:
    """Write ``model``'s weights (full precision), ``state`` and the recipe to a checkpoint, atomically (no pickle)."""
    meta = {"recipe": json.dumps(cfg.to_dict()), "step": str(state.step), "running": json.dumps(state.running),
            "seconds": json.dumps(state.seconds)}
    return save_sandbox_checkpoint(path, model, state.optimizer, state.generator, meta)


def load_checkpoint(path: str | Path) -> tuple[dict[str, Any], dict[str, torch.Tensor], FitState]:
    """``(recipe, model state dict, FitState)`` from a ``save_checkpoint`` file; refuses any other file."""
    model, optimizer, generator, meta = load_sandbox_checkpoint(path)
    state = FitState(int(meta["step"]), json.loads(meta["running"]), optimizer, generator, json.loads(meta["seconds"]))
    return json.loads(meta["recipe"]), model, state


def renders_path(out: str | Path) -> Path:
    """The training renders ``train_sandbox(out=out, snapshot_every=...)`` keeps while it runs:
    ``NAME.renders.safetensors`` (``SyntheticDepthDataset.stack_cached``)."""
    out = Path(out)
    return out.with_name(f"{out.stem}.renders{out.suffix}")


def snapshot_path(out: str | Path, step: int) -> Path:
    """Where ``train_sandbox(out=out, snapshot_every=...)`` writes the model after ``step`` steps."""
    out = Path(out)
    return out.with_name(f"{out.stem}.step{step}{out.suffix}")


def fit(model: torch.nn.Module, train: dict[str, torch.Tensor], val: dict[str, torch.Tensor], cfg: SandboxTrainConfig,
        log: Callable[[str], None] = print, device: str | torch.device = "cpu", snapshot_every: int = 0,
        snapshot: Callable[[int, torch.nn.Module], None] | None = None,
        checkpoint: Callable[[torch.nn.Module, FitState], None] | None = None, resume: FitState | None = None) -> float:
    """The recipe's optimisation of ``model`` (any module mapping images to relative disparity, already on
    ``device``) on stacked renders ``train``, scored on ``val`` every ``cfg.log_every`` steps; the running loss.

    ``snapshot(step, model)`` runs after every ``snapshot_every`` steps (not after the last: the caller has the
    model then), with the model in eval mode; training resumes unchanged after it (it must not alter the model).
    ``train_sandbox`` calls it on a ``SandboxDepthModel``; ``benchmarks/conv_probe.py`` on a convolutional probe.
    ``checkpoint(model, state)`` runs at the same steps, after ``snapshot``; ``fit(..., resume=state)`` on a model
    holding the weights it was given then goes on from there exactly (same batches, optimiser and loss).
    """
    if snapshot_every < 0 or (snapshot_every and snapshot is None):
        raise ValueError(f"snapshot_every={snapshot_every} with snapshot={snapshot!r}; expected 0, or a positive "
                         "step count together with a snapshot callable")
    device_type = torch.device(device).type
    log(f"model: {sum(p.numel() for p in model.parameters()) / 1e6:.2f} M parameters")
    decay = [p for n, p in model.named_parameters() if p.ndim >= 2 and "pos_embed" not in n]
    rest = [p for n, p in model.named_parameters() if p.ndim < 2 or "pos_embed" in n]
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay}, {"params": rest, "weight_decay": 0.0}], lr=cfg.lr)

    def lr_at(step: int) -> float:
        if step < cfg.warmup:
            return cfg.lr * (step + 1) / cfg.warmup
        return cfg.lr * 0.5 * (1 + math.cos(math.pi * (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)))

    gen = torch.Generator().manual_seed(cfg.seed)
    first, running = 0, 0.0
    if resume is not None:
        if not 0 < resume.step < cfg.steps:
            raise ValueError(f"resume at step {resume.step}; expected a step in (0, {cfg.steps}) of this recipe")
        opt.load_state_dict(resume.optimizer)
        gen.set_state(resume.generator)
        first, running = resume.step, resume.running
    n = train["image"].shape[0]
    t_train = time.time()
    model.train()
    for step in range(first, cfg.steps):
        idx = torch.randint(n, (cfg.batch_size,), generator=gen)
        images = train["image"][idx].float() / 255
        depth, mask = train[TARGETS[cfg.target]][idx], train["valid"][idx]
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
        with torch.autocast(device_type, dtype=torch.bfloat16, enabled=cfg.precision == "bf16"):
            pred = model(images)
        loss, aligned = ssi_loss(pred.float(), gt, mask)
        loss = loss + cfg.grad_weight * gradient_matching_loss(aligned, gt, mask)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        running = loss.item() if step == 0 else 0.98 * running + 0.02 * loss.item()
        if (step + 1) % cfg.log_every == 0 or step + 1 == cfg.steps:
            scores = evaluate(model, val, target=cfg.target)
            model.train()
            log(f"step {step + 1}/{cfg.steps} loss {running:.4f} val AbsRel {scores['abs_rel']:.3f} "
                f"d1 {scores['delta1']:.3f} ({time.time() - t_train:.0f} s)")
        if snapshot is not None and snapshot_every and (step + 1) % snapshot_every == 0 and step + 1 < cfg.steps:
            model.eval()
            snapshot(step + 1, model)
            if checkpoint is not None:
                checkpoint(model, FitState(step + 1, running, opt.state_dict(), gen.get_state()))
            model.train()
    return running


@torch.no_grad()
def evaluate(model: SandboxDepthModel, data: dict[str, torch.Tensor], batch_size: int = 32,
             target: str = "zdepth") -> dict[str, float]:
    """AbsRel / delta1 of ``model`` on stacked renders (``SyntheticDepthDataset.stack`` output), against the
    ``target`` it trained on (``SandboxTrainConfig.target``)."""
    model.eval()
    device = next(model.parameters()).device
    preds = [model(data["image"][i : i + batch_size].to(device).float() / 255).cpu()
             for i in range(0, data["image"].shape[0], batch_size)]
    # The library's protocol on pinhole renders: the target depth, aligned by scale and shift in its inverse.
    rows = score_batch(torch.cat(preds), data[TARGETS[target]], data["valid"], output_kind="disparity", depth=target,
                       gt_kind=target, angle_bins=())
    return mean_scores(rows)
