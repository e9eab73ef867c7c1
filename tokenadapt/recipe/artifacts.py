"""What a run leaves on disk besides its checkpoint: the token file (or fine-tuned weights) with
its metadata, the loss-curve PNG, and the progress bar on rank 0."""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import Any

from torch.utils.data import Dataset

from tokenadapt.recipe.files import atomic_write
from tokenadapt.recipe.run import TrainingRun

__all__ = ["main_thread", "plot_losses", "progress_bar", "run_metadata", "save_result"]


def run_metadata(run: TrainingRun, data: Dataset) -> dict[str, Any]:
    model = run.model
    cfg = run.cfg
    return {
        "base_model": f"{type(model).__module__}.{type(model).__qualname__}",
        "base_model_path": str(getattr(getattr(model, "config", None), "_name_or_path", "") or ""),
        "data": str(getattr(data, "root", type(data).__name__)),
        "data_size": len(data),  # type: ignore[arg-type]
        "camera_sampler": {"kind": cfg.camera_kind, "coeff_range": cfg.coeff_range, "fov_range": cfg.fov_range,
                           "fit": cfg.fit, "source_fov": cfg.source_fov},
        "steps": run.step,
        "loss": cfg.loss, "loss_frame": cfg.loss_frame, "supervised": cfg.supervised,
        "size": list(cfg.size), "lr": cfg.lr, "world_size": run.world, "seed": cfg.seed,
    }


def plot_losses(history: list[dict[str, float]], path: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # the plot is a convenience; the JSONL log has the numbers
        return
    fig, ax = plt.subplots(figsize=(5, 3))
    ax.plot([h["step"] for h in history], [h["loss"] for h in history])
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    fig.tight_layout()
    atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=100))
    plt.close(fig)


def save_result(run: TrainingRun, data: Dataset, out: Path) -> tuple[Path | None, Path | None]:
    """Write the tokens (or the fine-tuned weights) with the run's metadata; rank 0 only.

    Returns:
        ``(tokens_path, model_path)``, one of them None.
    """
    meta = run_metadata(run, data)
    if run.tokens is not None:
        path = out / "tokens.safetensors"
        run.tokens.save(path, metadata=meta, names=[run.cfg.set_name])
        return path, None
    from safetensors.torch import save as st_save

    path = out / "model.safetensors"
    tensors = {k: v.detach().cpu().contiguous() for k, v in run.model.state_dict().items()}
    blob = st_save(tensors, metadata={"tokenadapt_finetune": json.dumps(meta)})
    atomic_write(path, lambda f: f.write(blob))
    return None, path


def main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


def progress_bar(total: int, start: int, enabled: bool) -> Any:
    if not enabled:
        return None
    try:
        from tqdm.auto import tqdm
    except ImportError:
        return None
    return tqdm(total=total, initial=start, desc="train", unit="step", dynamic_ncols=True)
