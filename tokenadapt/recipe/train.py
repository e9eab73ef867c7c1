"""Self-supervised calibration-token training (paper Sec. 3.2), and the full fine-tuning baseline:
the loop. The step is `tokenadapt.recipe.run.TrainingRun`, the options `TrainConfig`.

Long runs: a JSONL log, a loss-curve PNG, atomic checkpoints every N steps, exact resume
(same step, optimizer state and random streams), NaN guard, Ctrl-C leaves a resumable
checkpoint.
"""

from __future__ import annotations

import json
import signal
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from torch import nn
from torch.utils.data import Dataset

from tokenadapt.models.base import DepthAdapter
from tokenadapt.models.lookup import as_adapter
from tokenadapt.recipe.artifacts import main_thread, plot_losses, progress_bar, save_result
from tokenadapt.recipe.config import TrainConfig
from tokenadapt.recipe.files import save_json
from tokenadapt.recipe.run import TrainingError, TrainingRun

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
    data: Dataset,
    out_dir: str | Path,
    config: TrainConfig | None = None,
    *,
    resume: bool = False,
    progress: bool = True,
    **overrides: Any,
) -> TrainResult:
    """Train calibration tokens (or, with ``method="finetune"``, the whole model) on perspective images.

    Args:
        model: a `DepthAdapter` or a model `as_adapter` knows.
        data: a torch Dataset of ``(3, H, W)`` images in [0, 1] at ``config.size``, or dicts
            with ``"image"`` (and ``"depth"`` for ``supervised``); see `as_image_dataset`.
        out_dir: where the checkpoint, ``log.jsonl``, ``loss.png`` and the result go.
        config: a `TrainConfig`; keyword `overrides` replace its fields.
        resume: continue from ``out_dir/checkpoint.pt`` exactly where it stopped.
        progress: show a progress bar with loss and images/s (rank 0).

    Returns:
        A `TrainResult`; the tokens land in ``out_dir/tokens.safetensors`` (or the fine-tuned
        weights in ``out_dir/model.safetensors``).
    """
    cfg = replace(config or TrainConfig(), **overrides)
    adapter = as_adapter(model)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    run = TrainingRun(adapter, data, cfg, out)
    try:
        return _train(run, data, cfg, out, resume, progress)
    finally:
        run.close()


def _train(run: TrainingRun, data: Dataset, cfg: TrainConfig, out: Path, resume: bool, progress: bool) -> TrainResult:
    if resume:
        if not run.checkpoint_path.is_file():
            raise FileNotFoundError(f"--resume: no checkpoint at {run.checkpoint_path}; start without --resume")
        run.load_checkpoint()
    elif run.checkpoint_path.exists():
        raise FileExistsError(f"{run.checkpoint_path} exists; pass resume=True to continue it or use a new out_dir")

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
