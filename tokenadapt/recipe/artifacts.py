"""What a run leaves on disk besides its checkpoint: the token file (or fine-tuned weights) with
its metadata, the loss-curve PNG, and the progress bar on rank 0."""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import Any

from torch.utils.data import Dataset

from tokenadapt.recipe.files import atomic_write, save_json
from tokenadapt.recipe.run import TrainingRun

__all__ = ["main_thread", "parameter_counts", "plot_losses", "progress_bar", "run_metadata", "save_result",
           "trained_summary"]


def run_metadata(run: TrainingRun, data: Dataset) -> dict[str, Any]:
    model = run.model
    cfg = run.cfg
    fisheye = cfg.data_kind == "fisheye"
    return {
        "base_model": f"{type(model).__module__}.{type(model).__qualname__}",
        "base_model_path": str(getattr(getattr(model, "config", None), "_name_or_path", "") or ""),
        "data": str(getattr(data, "root", type(data).__name__)),
        "data_size": len(data),  # type: ignore[arg-type]
        "data_kind": cfg.data_kind,
        # fisheye ground truth is not synthesized: no camera sampler, and its own loss
        "camera_sampler": None if fisheye else {"kind": cfg.camera_kind, "coeff_range": cfg.coeff_range,
                                                "fov_range": cfg.fov_range, "fit": cfg.fit, "source_fov": cfg.source_fov},
        "steps": run.step,
        "loss": "fisheye_depth_loss" if fisheye else cfg.loss, "loss_frame": None if fisheye else cfg.loss_frame,
        "supervised": cfg.supervised,
        "size": list(cfg.size), "lr": cfg.lr, "world_size": run.world, "seed": cfg.seed,
        **parameter_counts(run),
    }


def parameter_counts(run: TrainingRun) -> dict[str, Any]:
    """What the run trains: ``adapt``, the decoder adapter's kind and rank, and parameter counts by part."""
    cfg = run.cfg
    if run.tokens is None:
        return {"adapt": "finetune", "trained_parameters": sum(p.numel() for p in run.params)}
    tokens = run.tokens
    name = cfg.set_name
    decoder = tokens.decoder_config(name)
    token_count = tokens[name].numel() if tokens.has_tokens(name) else 0
    return {
        "adapt": cfg.adapt,
        "decoder_kind": decoder.kind if decoder is not None else None,
        "decoder_rank": decoder.rank if decoder is not None and decoder.kind == "lora" else None,
        "token_parameters": token_count,
        "decoder_parameters": decoder.num_parameters if decoder is not None else 0,
        "trained_parameters": tokens.num_parameters(name),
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

    Besides the file, ``out/trained.json`` records what was trained (`parameter_counts`) and
    the file's size in bytes (``file_bytes``); `trained_summary` reads it back.

    Returns:
        ``(tokens_path, model_path)``, one of them None.
    """
    meta = run_metadata(run, data)
    if run.tokens is not None:
        path = out / "tokens.safetensors"
        size = run.tokens.save(path, metadata=meta, names=[run.cfg.set_name])
        save_json(out / "trained.json", {**parameter_counts(run), "file_bytes": size})
        return path, None
    from safetensors.torch import save as st_save

    path = out / "model.safetensors"
    tensors = {k: v.detach().cpu().contiguous() for k, v in run.model.state_dict().items()}
    blob = st_save(tensors, metadata={"tokenadapt_finetune": json.dumps(meta)})
    atomic_write(path, lambda f: f.write(blob))
    save_json(out / "trained.json", {**parameter_counts(run), "file_bytes": len(blob)})
    return None, path


def trained_summary(out: Path) -> dict[str, Any]:
    """What `save_result` recorded in ``out/trained.json`` (parameter counts, ``file_bytes``); {} if absent."""
    path = Path(out) / "trained.json"
    return json.loads(path.read_text()) if path.is_file() else {}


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
