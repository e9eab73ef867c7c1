"""Self-supervised calibration-token training (paper Sec. 3.2), and the full fine-tuning baseline.

One step, for a batch of perspective images ``I`` ``(B, 3, H, W)``:

1. teacher: ``d~ = h(I)`` with the tokens off (the same model: no second copy in memory);
2. a random Kannala-Brandt camera per sample, and ``T∘I``, the synthesized fisheye image;
3. student: ``d^ = h(T∘I; Φ)`` with the tokens on;
4. ``T⁻¹∘d^`` back in the perspective frame, loss = mean over valid pixels of
   ``log(|d~ - T⁻¹∘d^| + 1)`` (Eq. 3). Ablations: ``loss="l1"``; ``loss_frame="fisheye"``
   (warp the teacher instead, supplement Sec. A); ``supervised=True`` (ground-truth depth
   as the target, supplement).

Long runs: a JSONL log, a loss-curve PNG, atomic checkpoints every N steps, exact resume
(same step, optimizer state and random streams), NaN guard, Ctrl-C leaves a resumable
checkpoint. Under ``torchrun`` each rank trains on its own shard; token gradients are
all-reduced so every rank holds identical tokens after every step; only rank 0 writes.
"""

from __future__ import annotations

import contextlib
import copy
import json
import math
import signal
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader, Dataset

from tokenadapt.fisheye import Pinhole, fisheye_to_perspective, perspective_to_fisheye, sample_fisheye_cameras
from tokenadapt.models.base import DepthAdapter
from tokenadapt.models.lookup import as_adapter
from tokenadapt.recipe._io import atomic_write, save_json
from tokenadapt.recipe._lean import lean_frozen_convs, restore_convs
from tokenadapt.recipe._teacher_cache import TeacherCache
from tokenadapt.recipe.loss import LOSSES, masked_loss
from tokenadapt.attach import add_calibration_tokens
from tokenadapt.tokens import get_calibration_tokens

__all__ = ["TrainConfig", "TrainResult", "TrainingError", "train_tokens"]


class TrainingError(RuntimeError):
    """Training stopped (NaN loss); the last good checkpoint is kept."""


@dataclass(frozen=True)
class TrainConfig:
    """Everything a run depends on; saved in checkpoints and in the token file's metadata."""

    steps: int = 1000  # optimizer steps in total (a resumed run continues up to this)
    batch_size: int = 8  # per process
    lr: float = 1e-4  # paper: Adam, lr 1e-4, betas (0.9, 0.999)
    betas: tuple[float, float] = (0.9, 0.999)
    size: tuple[int, int] = (518, 518)  # training (height, width); paper: 518x518
    m: int = 8  # tokens per block (paper: 8)
    layers: tuple[int, ...] | None = None  # None: every block
    mode: Literal["layerwise", "single", "shared"] = "layerwise"
    init_std: float = 0.02
    loss: Literal["log_l1", "l1"] = "log_l1"
    loss_frame: Literal["perspective", "fisheye"] = "perspective"
    supervised: bool = False  # ground-truth depth (item["depth"]) as the target
    method: Literal["tokens", "finetune"] = "tokens"  # finetune: the full fine-tuning baseline
    source_fov: float = 60.0  # horizontal FOV (degrees) of the perspective training images
    camera_kind: Literal["paper", "fov"] = "paper"  # see sample_fisheye_cameras
    coeff_range: tuple[float, float] = (-1.0, -0.01)
    fov_range: tuple[float, float] = (120.0, 200.0)
    fit: Literal["fill", "fit"] = "fill"
    amp: Literal["none", "bf16", "fp16"] = "none"
    lean_convs: bool = True  # tokens: frozen convolutions save only their weight (same gradients, less memory)
    teacher_cache_gb: float = 0.0  # > 0: keep teacher predictions between epochs, up to this many GiB
    num_workers: int = 0
    log_every: int = 10
    checkpoint_every: int = 200
    seed: int = 0
    set_name: str = "default"

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "m", "log_every", "checkpoint_every"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}={value!r}; expected an int >= 1")
        if self.loss not in LOSSES:
            raise ValueError(f"loss={self.loss!r}; use one of {list(LOSSES)}")
        choices = {"loss_frame": ("perspective", "fisheye"), "method": ("tokens", "finetune"), "amp": ("none", "bf16", "fp16")}
        for name, options in choices.items():
            if getattr(self, name) not in options:
                raise ValueError(f"{name}={getattr(self, name)!r}; use one of {list(options)}")
        if not (isinstance(self.teacher_cache_gb, (int, float)) and self.teacher_cache_gb >= 0):
            raise ValueError(f"teacher_cache_gb={self.teacher_cache_gb!r}; expected GiB >= 0 (0 turns the cache off)")
        if not (self.lr > 0 and 0 < self.source_fov < 180):
            raise ValueError(f"lr={self.lr} must be > 0 and source_fov={self.source_fov} in (0, 180) degrees")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        fields = set(cls.__dataclass_fields__)
        unknown = set(data) - fields
        if unknown:
            raise ValueError(f"unknown training options {sorted(unknown)}; known: {sorted(fields)}")
        tuples = ("betas", "size", "layers", "coeff_range", "fov_range")
        return cls(**{k: (tuple(v) if k in tuples and v is not None else v) for k, v in data.items()})


@dataclass
class TrainResult:
    """What a run produced."""

    out_dir: Path
    tokens_path: Path | None  # the final token file (method="tokens")
    model_path: Path | None  # the fine-tuned weights (method="finetune")
    history: list[dict[str, float]] = field(default_factory=list)
    steps: int = 0
    interrupted: bool = False


class _Run:
    """The state of one run: model, optimizer, random streams, position in the data."""

    def __init__(self, adapter: DepthAdapter, data: Dataset, cfg: TrainConfig, out_dir: Path) -> None:
        self.adapter, self.data, self.cfg, self.out_dir = adapter, data, cfg, out_dir
        self.rank, self.world = (dist.get_rank(), dist.get_world_size()) if dist.is_initialized() else (0, 1)
        height, width = cfg.size
        adapter.check_size(height, width)
        self.source = Pinhole.from_fov(cfg.source_fov, width, height).to(adapter.device)
        self.model = adapter.model
        if cfg.method == "tokens":
            tokens = get_calibration_tokens(self.model)
            if tokens is None or cfg.set_name not in tokens.names:
                gen = torch.Generator().manual_seed(cfg.seed)
                tokens = add_calibration_tokens(
                    self.model, layers=list(cfg.layers) if cfg.layers else None, m=cfg.m, mode=cfg.mode,
                    name=cfg.set_name, blocks=adapter.blocks, init_std=cfg.init_std, generator=gen,
                )
            tokens.use(cfg.set_name)
            # Removed again by close(): the user's model leaves training as it came, plus tokens.
            self.lean = lean_frozen_convs(self.model) if cfg.lean_convs else []
            self.tokens = tokens
            self.params = tokens.parameters_of(cfg.set_name)
            self.teacher = None
        else:
            self.tokens, self.lean = None, []
            # The teacher must stay the original model while the student's weights move.
            self.teacher = copy.deepcopy(adapter)
            self.teacher.model.requires_grad_(False).eval()
            self.params = [p for p in self.model.parameters()]
            for p in self.params:
                p.requires_grad_(True)
        self.teacher_cache = TeacherCache(int(cfg.teacher_cache_gb * 2**30)) if cfg.teacher_cache_gb > 0 else None
        self._broadcast_params()
        self.optimizer = torch.optim.Adam(self.params, lr=cfg.lr, betas=cfg.betas)
        self.step = 0
        self.epoch, self.position = 0, 0  # position: batches of this epoch already used
        self.history: list[dict[str, float]] = []
        self.order = self._epoch_order()

    def close(self) -> None:
        """Undo what the run installed on the model (lean convolutions); the tokens stay."""
        restore_convs(self.lean)
        self.lean = []

    # ---------------------------------------------------------------- data
    def _epoch_order(self) -> list[int]:
        """This rank's share of a fresh permutation, identical on every rank."""
        gen = torch.Generator().manual_seed(self.cfg.seed * 7919 + self.epoch)
        perm = torch.randperm(len(self.data), generator=gen).tolist()  # type: ignore[arg-type]
        per_rank = len(perm) // self.world
        if per_rank < self.cfg.batch_size:
            raise ValueError(
                f"{len(perm)} training images for {self.world} process(es) at batch_size={self.cfg.batch_size}: "
                "each process needs at least one full batch; add images or lower batch_size"
            )
        return perm[self.rank * per_rank : (self.rank + 1) * per_rank]

    def batches(self):
        """Batches from the current position on, epoch after epoch (resumable)."""
        bs = self.cfg.batch_size
        while True:
            chunks = [self.order[i : i + bs] for i in range(0, len(self.order) - bs + 1, bs)]
            loader = DataLoader(self.data, batch_sampler=chunks[self.position :], num_workers=self.cfg.num_workers)
            for batch in loader:
                self.position += 1
                yield batch
            self.epoch, self.position = self.epoch + 1, 0
            self.order = self._epoch_order()

    # ---------------------------------------------------------------- step
    def _autocast(self):
        if self.cfg.amp == "none":
            return contextlib.nullcontext()
        device = self.adapter.device.type
        if self.cfg.amp == "fp16" and device != "cuda":
            raise ValueError("amp='fp16' needs a CUDA device; use amp='bf16' on CPU")
        return torch.autocast(device, dtype=torch.bfloat16 if self.cfg.amp == "bf16" else torch.float16)

    def _target(self, batch: Any, images: torch.Tensor, teacher_pred: torch.Tensor) -> torch.Tensor:
        if not self.cfg.supervised:
            return teacher_pred
        if not isinstance(batch, dict) or "depth" not in batch:
            raise ValueError("supervised=True needs dataset items with a 'depth' entry (z-depth in metres)")
        depth = batch["depth"].to(images)
        if self.adapter.output_kind == "depth":
            return depth
        # Ground truth in the model's own units: 1/depth, scale-and-shift fitted to the teacher.
        valid = depth > 0
        disparity = torch.where(valid, 1.0 / depth.clamp_min(1e-6), torch.zeros_like(depth))
        return _fit_scale_shift(disparity, teacher_pred, valid)

    def _teacher_predict(self, images: torch.Tensor) -> torch.Tensor:
        """The frozen model on perspective images ``(B, 3, H, W)`` -> ``(B, H, W)`` float32, no grad."""
        if self.tokens is not None:
            with self.tokens.disabled():
                return self.adapter(images).float()
        return self.teacher(images).float()

    def loss(self, batch: Any) -> torch.Tensor:
        raw = batch["image"] if isinstance(batch, dict) else batch
        images = raw.to(self.adapter.device, self.adapter.dtype)  # (B, 3, H, W)
        # The camera stream is a pure function of (seed, rank, step): resume is exact on every rank.
        gen = torch.Generator().manual_seed(self.cfg.seed * 1_000_003 + self.rank * 10_007 + self.step)
        cameras = sample_fisheye_cameras(
            images.shape[0], self.source.to(device="cpu", dtype=torch.float64), gen,
            kind=self.cfg.camera_kind, coeff_range=self.cfg.coeff_range, fov_range=self.cfg.fov_range, fit=self.cfg.fit,
        ).to(images.device, torch.float32)
        source = self.source.to(images.device, torch.float32)
        fisheye, fish_valid = perspective_to_fisheye(images, source, cameras)  # (B, 3, H, W), (B, H, W)
        with torch.no_grad(), self._autocast():
            if self.teacher_cache is None:
                teacher = self._teacher_predict(images)  # (B, H, W)
            else:  # keyed by the loader's tensor, so a CUDA run hashes no device copy
                teacher = self.teacher_cache.predict(images, self._teacher_predict, key_images=raw)
        target = self._target(batch, images, teacher)
        with self._autocast():
            student = self.adapter(fisheye).float()  # (B, H, W), fisheye frame
        if self.cfg.loss_frame == "perspective":
            pred, valid = fisheye_to_perspective(student, cameras, source, valid=fish_valid)
        else:
            target, t_valid = perspective_to_fisheye(target[:, None], source, cameras, mode="nearest")
            target, pred, valid = target[:, 0], student, fish_valid & t_valid
        return masked_loss(pred, target, valid, self.cfg.loss)

    def train_step(self, batch: Any) -> float:
        if self.cfg.method == "finetune":
            self.model.train()
        # Free last step's gradients before the forward: fine-tuning would otherwise hold a
        # second copy of the weights' size through it (+5% peak memory, benchmarks/train_cost.py).
        self.optimizer.zero_grad(set_to_none=True)
        loss = self.loss(batch)
        loss.backward()
        self._all_reduce_grads()
        value = float(loss.detach())
        if self.world > 1:
            t = torch.tensor([value], device=loss.device)
            dist.all_reduce(t)
            value = float(t) / self.world
        if not math.isfinite(value):
            raise TrainingError(
                f"loss is {value} at step {self.step + 1}; stopped without updating. The last good "
                f"checkpoint is in {self.out_dir}. Lower lr (now {self.cfg.lr}) or use amp='none'"
            )
        self.optimizer.step()
        self.step += 1
        return value

    def _all_reduce_grads(self) -> None:
        if self.world == 1:
            return
        grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in self.params]
        flat = torch.cat([g.reshape(-1) for g in grads])  # one collective for all tokens
        dist.all_reduce(flat)
        flat /= self.world
        offset = 0
        for p, g in zip(self.params, grads):
            p.grad = flat[offset : offset + g.numel()].view_as(g).clone()
            offset += g.numel()

    def _broadcast_params(self) -> None:
        if self.world > 1:
            for p in self.params:
                dist.broadcast(p.data, src=0)

    # ---------------------------------------------------------- checkpoints
    @property
    def checkpoint_path(self) -> Path:
        return self.out_dir / "checkpoint.pt"

    def state(self) -> dict[str, Any]:
        return {
            "step": self.step, "epoch": self.epoch, "position": self.position,
            "config": json.dumps(self.cfg.to_dict()),
            "params": [p.detach().cpu() for p in self.params],
            "optimizer": self.optimizer.state_dict(),
            "history": json.dumps(self.history),
            "world": self.world,
        }

    def save_checkpoint(self) -> None:
        if self.rank == 0:
            atomic_write(self.checkpoint_path, lambda f: torch.save(self.state(), f))

    def load_checkpoint(self) -> None:
        # weights_only=True: tensors and plain containers only, never code.
        state = torch.load(self.checkpoint_path, map_location="cpu", weights_only=True)
        saved = TrainConfig.from_dict(json.loads(state["config"]))
        if replace(saved, steps=self.cfg.steps, num_workers=self.cfg.num_workers) != self.cfg:
            diff = {k: (v, getattr(self.cfg, k)) for k, v in saved.to_dict().items() if getattr(self.cfg, k) != v}
            raise ValueError(f"--resume with different options {diff} (saved, now); resume with the saved ones")
        if state["world"] != self.world:
            raise ValueError(f"checkpoint was written by {state['world']} process(es); resume with the same count")
        with torch.no_grad():
            for p, saved_p in zip(self.params, state["params"]):
                p.copy_(saved_p)
        self.optimizer.load_state_dict(state["optimizer"])
        self.step, self.epoch, self.position = state["step"], state["epoch"], state["position"]
        self.order = self._epoch_order()
        self.history = json.loads(state["history"])


def _fit_scale_shift(x: torch.Tensor, y: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Per image, ``a·x + b`` least-squares closest to ``y`` on valid pixels. ``(B, H, W)``."""
    w = valid.to(x.dtype)
    n = w.sum((1, 2)).clamp_min(1)
    mx, my = (x * w).sum((1, 2)) / n, (y * w).sum((1, 2)) / n
    cov = ((x - mx[:, None, None]) * (y - my[:, None, None]) * w).sum((1, 2))
    var = ((x - mx[:, None, None]) ** 2 * w).sum((1, 2)).clamp_min(1e-12)
    a = cov / var
    return a[:, None, None] * x + (my - a * mx)[:, None, None]


def _metadata(run: _Run, data: Dataset) -> dict[str, Any]:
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


def _plot_losses(history: list[dict[str, float]], path: Path) -> None:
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
    run = _Run(adapter, data, cfg, out)
    try:
        return _train(run, data, cfg, out, resume, progress)
    finally:
        run.close()


def _train(run: _Run, data: Dataset, cfg: TrainConfig, out: Path, resume: bool, progress: bool) -> TrainResult:
    if resume:
        if not run.checkpoint_path.is_file():
            raise FileNotFoundError(f"--resume: no checkpoint at {run.checkpoint_path}; start without --resume")
        run.load_checkpoint()
    elif run.checkpoint_path.exists():
        raise FileExistsError(f"{run.checkpoint_path} exists; pass resume=True to continue it or use a new out_dir")

    stop = {"now": False}
    previous_handler = None
    if _main_thread():
        previous_handler = signal.signal(signal.SIGINT, lambda *_: stop.update(now=True))
    bar = _progress(cfg.steps, run.step, progress and run.rank == 0)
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
        _plot_losses(run.history, out / "loss.png")
        meta = _metadata(run, data)
        if run.tokens is not None:
            result.tokens_path = out / "tokens.safetensors"
            run.tokens.save(result.tokens_path, metadata=meta, names=[cfg.set_name])
        else:
            from safetensors.torch import save as st_save

            result.model_path = out / "model.safetensors"
            tensors = {k: v.detach().cpu().contiguous() for k, v in run.model.state_dict().items()}
            blob = st_save(tensors, metadata={"tokenadapt_finetune": json.dumps(meta)})
            atomic_write(result.model_path, lambda f: f.write(blob))
        save_json(out / "train_config.json", cfg.to_dict())
    if cfg.method == "finetune":
        run.model.eval()
    return result


def _main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def _progress(total: int, start: int, enabled: bool):
    if not enabled:
        return None
    try:
        from tqdm.auto import tqdm
    except ImportError:
        return None
    return tqdm(total=total, initial=start, desc="train", unit="step", dynamic_ncols=True)
