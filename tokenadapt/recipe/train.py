"""Self-supervised calibration-token training (paper Sec. 3.2), and the full fine-tuning baseline:
the loop. The step is `tokenadapt.recipe.run.TrainingRun`, the options `TrainConfig`.

Long runs: a JSONL log, a loss-curve PNG, atomic checkpoints every N steps, exact resume
(same step, optimizer state and random streams), NaN guard, Ctrl-C leaves a resumable
checkpoint.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
import signal
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import torch.distributed as dist
from torch import nn
from torch.utils.data import Dataset

from tokenadapt.config import normalize_layers
from tokenadapt.models.base import DepthAdapter
from tokenadapt.models.lookup import as_adapter
from tokenadapt.recipe.artifacts import main_thread, plot_losses, progress_bar, save_result
from tokenadapt.recipe.config import TrainConfig
from tokenadapt.recipe.data import as_image_dataset
from tokenadapt.recipe.errors import unreadable
from tokenadapt.recipe.files import save_json
from tokenadapt.recipe.fisheye_data import fisheye_training_data
from tokenadapt.recipe.run import TrainingError, TrainingRun
from tokenadapt.tokens import get_calibration_tokens

__all__ = ["TrainConfig", "TrainResult", "TrainingError", "TrainingRun", "train_tokens"]


@dataclass
class TrainResult:
    """What a run produced."""

    out_dir: Path
    tokens_path: Path | None  # the final token file (method="tokens")
    model_path: Path | None  # the fine-tuned weights (method="finetune")
    history: list[dict[str, float]] = field(default_factory=list)
    steps: int = 0
    interrupted: bool = False


def train_tokens(
    model: DepthAdapter | nn.Module,
    data: Dataset | str | Path,
    out_dir: str | Path,
    config: TrainConfig | None = None,
    *,
    resume: bool = False,
    progress: bool = True,
    **overrides: Any,
) -> TrainResult:
    """Train calibration tokens (or, with ``method="finetune"``, the whole model) on perspective images,
    or, with ``data_kind="fisheye"``, on fisheye images with ground truth.

    Args:
        model: a `DepthAdapter` or a model `as_adapter` knows.
        data: a torch Dataset of ``(3, H, W)`` images in [0, 1] at ``config.size``, or dicts
            with ``"image"`` (and ``"depth"`` for ``supervised``), or a folder of images; see
            `as_image_dataset`.
            With ``data_kind="fisheye"``: an evaluation folder path or dataset (items with
            ``"image"`` and ``"depth"``, and a ``meta`` saying what the depth is), wrapped in a
            `FisheyeDepthSet` at ``config.size`` (or such a set).
        out_dir: where the checkpoint, ``log.jsonl``, ``loss.png`` and the result go.
        config: a `TrainConfig`; keyword `overrides` replace its fields.
        resume: continue from ``out_dir/checkpoint.pt`` exactly where it stopped.
        progress: show a progress bar with loss and images/s (rank 0).

    Returns:
        A `TrainResult`; the tokens land in ``out_dir/tokens.safetensors`` (or the fine-tuned
        weights in ``out_dir/model.safetensors``).

    Raises:
        FileExistsError: ``out_dir`` is a file, or holds a checkpoint and ``resume`` is False.
        FileNotFoundError: ``resume`` without a checkpoint in ``out_dir``.
        ValueError: options the model or the data cannot take (size, layers, batch size), or a
            resume that does not fit the checkpoint (fewer ``steps`` than done, other options);
            with ``data_kind="fisheye"``, ground truth stored as z-depth without a camera.
        UnreadableFileError: the checkpoint is truncated, corrupt or not a tokenadapt checkpoint.

    A run that fails before its first checkpoint removes the ``out_dir`` it created (a folder that
    existed before is left as it was) and takes off the token set it added to the model.
    """
    cfg = replace(config or TrainConfig(), **overrides)
    adapter = as_adapter(model)
    out = Path(out_dir)
    if cfg.data_kind == "fisheye":
        data = fisheye_training_data(data, cfg.size)
    elif isinstance(data, (str, os.PathLike)):  # the signature takes a folder for either kind of data
        data = as_image_dataset(data, cfg.size)
    _check_start(adapter, data, cfg, out, resume)  # validate, then act: nothing created or attached yet
    created = _first_missing(out)
    before = _attach_state(adapter.model)
    run, start = None, None
    try:
        run = TrainingRun(adapter, data, cfg, out)
        out.mkdir(parents=True, exist_ok=True)
        if resume:
            _resume(run, cfg, out)
        start = run.step
        return _train(run, data, cfg, out, progress)
    except BaseException:
        if run is None or start is None or run.step == start:  # failed before a step was taken
            _restore_attach(adapter.model, before)
        if created is not None and not (out / "checkpoint.pt").exists():
            shutil.rmtree(created, ignore_errors=True)  # only what this call made
        raise
    finally:
        if run is not None:
            run.close()


def _check_start(adapter: DepthAdapter, data: Dataset, cfg: TrainConfig, out: Path, resume: bool) -> None:
    """Everything that would stop the run before its first step, checked before anything is made."""
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"out_dir {str(out)!r} is a file; give a folder (a new one, or a previous run's "
                              "with --resume)")
    checkpoint = out / "checkpoint.pt"
    if resume and not checkpoint.is_file():
        raise FileNotFoundError(f"--resume: no checkpoint at {checkpoint}; start without --resume")
    if not resume and checkpoint.exists():
        raise FileExistsError(f"{checkpoint} exists; pass resume=True (--resume) to continue it or use a new out_dir")
    adapter.check_size(*cfg.size)
    if cfg.method == "tokens":
        normalize_layers(cfg.layers, len(adapter.blocks))
    world = dist.get_world_size() if dist.is_initialized() else 1
    count = len(data)  # type: ignore[arg-type]
    if count // world < cfg.batch_size:
        raise ValueError(
            f"{count} training images for {world} process(es) at batch_size={cfg.batch_size}: each process needs "
            "at least one full batch; add images or lower batch_size (--batch-size)"
        )


def _first_missing(out: Path) -> Path | None:
    """The outermost folder of ``out``'s path that does not exist yet (what ``mkdir(parents=True)`` creates)."""
    missing = None
    for folder in (out, *out.parents):
        if folder.exists():
            break
        missing = folder
    return missing


def _attach_state(model: nn.Module) -> tuple[list[str] | None, dict[int, bool]]:
    tokens = get_calibration_tokens(model)
    return (None if tokens is None else list(tokens.names)), {id(p): p.requires_grad for p in model.parameters()}


def _restore_attach(model: nn.Module, before: tuple[list[str] | None, dict[int, bool]]) -> None:
    """Take off what a run that never stepped attached: its token set (or the whole manager) and the freeze."""
    names, flags = before
    tokens = get_calibration_tokens(model)
    if tokens is not None and names is None:
        tokens.remove()
    elif tokens is not None:
        for name in [n for n in tokens.names if n not in names]:
            tokens.delete_set(name)
    for param in model.parameters():
        if id(param) in flags:
            param.requires_grad_(flags[id(param)])


def _resume(run: TrainingRun, cfg: TrainConfig, out: Path) -> None:
    try:
        run.load_checkpoint()
    except (RuntimeError, EOFError, OSError, KeyError, pickle.UnpicklingError) as err:
        raise unreadable(run.checkpoint_path, "checkpoint", err, "restore a good copy, or delete it (and "
                         "tokens.safetensors) to start the run over without --resume") from err
    if run.step > cfg.steps:
        raise ValueError(
            f"--resume --steps {cfg.steps}: the run in {str(out)!r} already did {run.step} steps; --steps is the "
            f"total, so pass --steps {run.step + 1} or more to train further (its tokens are in {out}/tokens.safetensors)"
        )


def _train(run: TrainingRun, data: Dataset, cfg: TrainConfig, out: Path, progress: bool) -> TrainResult:
    stop = {"now": False}
    previous_handler = None
    if main_thread():
        previous_handler = signal.signal(signal.SIGINT, lambda *_: stop.update(now=True))
    bar = progress_bar(cfg.steps, run.step, progress and run.rank == 0)
    log = (out / "log.jsonl").open("a") if run.rank == 0 else None
    started, seen = time.perf_counter(), 0
    try:
        batches = run.batches()
        while run.step < cfg.steps and not stop["now"]:
            loss = run.train_step(next(batches))
            seen += cfg.batch_size * run.world
            rate = seen / max(time.perf_counter() - started, 1e-9)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{loss:.4f}", img_s=f"{rate:.1f}")
            if run.step % cfg.log_every == 0 or run.step == cfg.steps:
                record = {"step": run.step, "loss": loss, "images_per_s": rate, "lr": cfg.lr}
                run.history.append(record)
                if log is not None:
                    log.write(json.dumps(record) + "\n")
                    log.flush()
            if run.step % cfg.checkpoint_every == 0 and run.step < cfg.steps:
                run.save_checkpoint()
        run.save_checkpoint()  # the final state, or where Ctrl-C stopped
    finally:
        if previous_handler is not None:
            signal.signal(signal.SIGINT, previous_handler)
        if bar is not None:
            bar.close()
        if log is not None:
            log.close()

    result = TrainResult(out, None, None, run.history, run.step, interrupted=stop["now"])
    if run.rank == 0:
        plot_losses(run.history, out / "loss.png")
        result.tokens_path, result.model_path = save_result(run, data, out)
        save_json(out / "train_config.json", cfg.to_dict())
    if cfg.method == "finetune":
        run.model.eval()
    return result
