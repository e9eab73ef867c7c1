"""One training run's state: the model with its tokens (or the fine-tuned weights), the
optimizer, the random streams, the position in the data, and its checkpoint.

The step (paper Sec. 3.2), for a batch of perspective images ``I`` ``(B, 3, H, W)``:

1. teacher: ``d~ = h(I)`` with the tokens off (the same model: no second copy in memory);
2. a random Kannala-Brandt camera per sample, and ``T∘I``, the synthesized fisheye image;
3. student: ``d^ = h(T∘I; Φ)`` with the tokens on;
4. ``T⁻¹∘d^`` back in the perspective frame, loss = mean over valid pixels of
   ``log(|d~ - T⁻¹∘d^| + 1)`` (Eq. 3). Ablations: ``loss="l1"``; ``loss_frame="fisheye"``
   (warp the teacher instead, supplement Sec. A); ``supervised=True`` (ground-truth depth
   as the target, supplement).

With ``data_kind="fisheye"`` the batch holds fisheye images with ground truth
(`tokenadapt.recipe.fisheye_data`): no teacher and no warps, the student's prediction is compared
with the inverse ray distance by `tokenadapt.recipe.loss.fisheye_depth_loss`.

Under ``torchrun`` each rank trains on its own shard; token gradients are all-reduced so every
rank holds identical tokens after every step; only rank 0 writes.
"""

from __future__ import annotations

import contextlib
import copy
import json
import math
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Dataset

from tokenadapt.attach import add_calibration_tokens
from tokenadapt.fisheye import (
    Pinhole,
    fisheye_to_perspective,
    perspective_to_fisheye,
    pixel_rays,
    sample_fisheye_cameras,
)
from tokenadapt.models.base import DepthAdapter
from tokenadapt.recipe.align import fit_scale_shift
from tokenadapt.recipe.config import TrainConfig
from tokenadapt.recipe.files import atomic_write
from tokenadapt.recipe.fingerprint import describe_difference, run_fingerprint
from tokenadapt.recipe.lean import lean_frozen_convs, restore_convs
from tokenadapt.recipe.loss import fisheye_depth_loss, masked_loss
from tokenadapt.recipe.teacher_cache import TeacherCache
from tokenadapt.tokens import get_calibration_tokens

__all__ = ["TrainingError", "TrainingRun"]


class TrainingError(RuntimeError):
    """Training stopped (NaN loss); the last good checkpoint is kept."""


class TrainingRun:
    """The state of one run: model, optimizer, random streams, position in the data.

    `train_tokens` drives it; benchmarks and tests may drive it step by step::

        run = TrainingRun(adapter, data, TrainConfig(steps=10), out_dir)
        loss = run.train_step(next(run.batches()))
        run.close()  # undoes what the run installed (lean convolutions); the tokens stay

    Args:
        adapter: the depth model.
        data: the training images (see `train_tokens`).
        cfg: the run's options.
        out_dir: where checkpoints go (the folder must exist).
    """

    def __init__(self, adapter: DepthAdapter, data: Dataset, cfg: TrainConfig, out_dir: Path) -> None:
        self.adapter, self.data, self.cfg, self.out_dir = adapter, data, cfg, out_dir
        self.rank, self.world = (dist.get_rank(), dist.get_world_size()) if dist.is_initialized() else (0, 1)
        height, width = cfg.size
        adapter.check_size(height, width)
        # The source camera in the two forms a step needs: float64 on the CPU for the camera
        # sampler, float32 on the model's device for the warps (built once, not per step).
        self.source_cpu = Pinhole.from_fov(cfg.source_fov, width, height).to(device="cpu", dtype=torch.float64)
        self.source = self.source_cpu.to(adapter.device, torch.float32)
        # cos of each source pixel's angle from the axis: z = r cos(angle), so 1/r = cos(angle) / z.
        self.source_cos = pixel_rays(self.source_cpu)[0][..., 2].to(adapter.device, torch.float32)  # (H, W)
        self.model = adapter.model
        # What the run starts from, taken before tokens or training touch the model; resume compares it.
        self.fingerprint = run_fingerprint(adapter.model, data)
        if cfg.method == "tokens":
            tokens = get_calibration_tokens(self.model)
            if tokens is None or cfg.set_name not in tokens.names:
                tokens = self._new_set(adapter, cfg)
            tokens.use(cfg.set_name)
            # Removed again by close(): the user's model leaves training as it came, plus tokens.
            self.lean = lean_frozen_convs(self.model) if cfg.lean_convs else []
            self.tokens = tokens
            self.params = tokens.parameters_of(cfg.set_name)
            self.teacher = None
        else:
            self.tokens, self.lean = None, []
            # The teacher must stay the original model while the student's weights move
            # (ground-truth fisheye training has no teacher: no second copy in memory).
            self.teacher = None
            if cfg.data_kind == "perspective":
                self.teacher = copy.deepcopy(adapter)
                self.teacher.model.requires_grad_(False).eval()
            self.params = list(self.model.parameters())
            for p in self.params:
                p.requires_grad_(True)
        self.teacher_cache = TeacherCache(int(cfg.teacher_cache_gb * 2**30)) if cfg.teacher_cache_gb > 0 else None
        self._broadcast_params()
        self.optimizer = torch.optim.Adam(self.params, lr=cfg.lr, betas=cfg.betas)
        self.step = 0
        self.epoch, self.position = 0, 0  # position: batches of this epoch already used
        self.history: list[dict[str, float]] = []
        self.order = self._epoch_order()

    @staticmethod
    def _new_set(adapter: DepthAdapter, cfg: TrainConfig) -> Any:
        """Add the run's set: tokens, a decoder adapter (``adapt``), or both; seeded by ``cfg.seed``."""
        decoder = {}
        if cfg.adapt != "tokens":
            stages = adapter.decoder_stages()
            if not stages:
                raise ValueError(
                    f"adapt={cfg.adapt!r}: {type(adapter).__name__} names no decoder stages; use a depth adapter "
                    "with decoder_stages() (Depth Anything, DPT, GenericAdapter(decoder=...)) or adapt='tokens'")
            decoder = dict(decoder=stages, decoder_kind=cfg.decoder_kind, decoder_rank=cfg.decoder_rank,
                           with_tokens=cfg.adapt == "tokens+decoder")
        gen = torch.Generator().manual_seed(cfg.seed)
        # No blocks=: the backends find them on the model (the token file records which family).
        # PEFT draws LoRA's A from the global generator: fork it so the init is a function of the seed.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.seed)
            return add_calibration_tokens(
                adapter.model, layers=list(cfg.layers) if cfg.layers is not None else None, m=cfg.m, mode=cfg.mode,
                name=cfg.set_name, init_std=cfg.init_std, generator=gen, **decoder,
            )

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

    def batches(self) -> Iterator[Any]:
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
    def _autocast(self) -> contextlib.AbstractContextManager[Any]:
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
        scale, shift = fit_scale_shift(disparity, teacher_pred, valid)  # (B,), (B,)
        return scale[:, None, None] * disparity + shift[:, None, None]

    def _teacher_predict(self, images: torch.Tensor) -> torch.Tensor:
        """The frozen model on perspective images ``(B, 3, H, W)`` -> ``(B, H, W)`` float32, no grad."""
        if self.tokens is not None:
            with self.tokens.disabled():
                return self.adapter(images).float()
        return self.teacher(images).float()

    def loss(self, batch: Any) -> torch.Tensor:
        if self.cfg.data_kind == "fisheye":
            return self._fisheye_loss(batch)
        raw = batch["image"] if isinstance(batch, dict) else batch
        images = raw.to(self.adapter.device, self.adapter.dtype)  # (B, 3, H, W)
        # The camera stream is a pure function of (seed, rank, step): resume is exact on every rank.
        gen = torch.Generator().manual_seed(self.cfg.seed * 1_000_003 + self.rank * 10_007 + self.step)
        cameras = sample_fisheye_cameras(
            images.shape[0], self.source_cpu, gen,
            kind=self.cfg.camera_kind, coeff_range=self.cfg.coeff_range, fov_range=self.cfg.fov_range, fit=self.cfg.fit,
        ).to(images.device, torch.float32)
        source = self.source
        # fisheye-frame rays into the source's frame (None: one shared axis, the paper's synthesis)
        turn = self.axis_rotations(images.shape[0], gen)
        back = None if turn is None else turn.transpose(-1, -2)
        fisheye, fish_valid = perspective_to_fisheye(images, source, cameras, rotation=turn)  # (B, 3, H, W), (B, H, W)
        with torch.no_grad(), self._autocast():
            if self.teacher_cache is None:
                teacher = self._teacher_predict(images)  # (B, H, W)
            else:  # keyed by the loader's tensor, so a CUDA run hashes no device copy
                teacher = self.teacher_cache.predict(images, self._teacher_predict, key_images=raw)
        target = self._target(batch, images, teacher)
        if self.cfg.loss_depth == "raydist":  # inverse z-depth -> inverse ray distance, invariant to the turn
            target = target * self.source_cos
        with self._autocast():
            student = self.adapter(fisheye).float()  # (B, H, W), fisheye frame
        if self.cfg.loss_frame == "perspective":
            pred, valid = fisheye_to_perspective(student, cameras, source, valid=fish_valid, rotation=back)
        else:
            target, t_valid = perspective_to_fisheye(target[:, None], source, cameras, mode="nearest", rotation=turn)
            target, pred, valid = target[:, 0], student, fish_valid & t_valid
        return masked_loss(pred, target, valid, self.cfg.loss)

    def _fisheye_loss(self, batch: Any) -> torch.Tensor:
        """The student on fisheye images against their ground truth (tokens on, nothing warped)."""
        if not isinstance(batch, dict) or "inv_raydist" not in batch or "valid" not in batch:
            raise ValueError("data_kind='fisheye' needs batches of tokenadapt.recipe.FisheyeDepthSet items "
                             "(image, inv_raydist, valid); train_tokens wraps an evaluation dataset in one")
        images = batch["image"].to(self.adapter.device, self.adapter.dtype)  # (B, 3, H, W)
        target = batch["inv_raydist"].to(self.adapter.device, torch.float32)  # (B, H, W)
        valid = batch["valid"].to(self.adapter.device)
        with self._autocast():
            pred = self.adapter(images).float()  # (B, H, W)
        return fisheye_depth_loss(pred, target, valid, self.adapter.output_kind)

    def axis_rotations(self, n: int, gen: torch.Generator) -> torch.Tensor | None:
        """``(n, 3, 3)`` rotations taking fisheye-frame rays into the source's frame, or None (no turn).

        The source's axis lands at an angle uniform in ``axis_tilt`` from the fisheye's, in a uniformly
        random direction: ``R.T @ e_z = (sin t cos p, sin t sin p, cos t)`` (Rodrigues about ``(-sin p, cos p, 0)``).
        Drawn after the cameras from the same stream, only when a turn is asked for (default runs unchanged).
        """
        lo, hi = self.cfg.axis_tilt
        if hi <= 0:
            return None
        t = torch.deg2rad(lo + (hi - lo) * torch.rand(n, generator=gen, dtype=torch.float64))
        p = 2 * math.pi * torch.rand(n, generator=gen, dtype=torch.float64)
        k = torch.stack([-torch.sin(p), torch.cos(p), torch.zeros_like(p)], -1)  # (n, 3) unit axes
        kx = torch.zeros(n, 3, 3, dtype=torch.float64)
        kx[:, 0, 1], kx[:, 0, 2], kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
        kx = kx - kx.transpose(1, 2)  # the cross-product matrix [k]x
        eye = torch.eye(3, dtype=torch.float64).expand(n, 3, 3)
        r_t = eye + torch.sin(t)[:, None, None] * kx + (1 - torch.cos(t))[:, None, None] * (kx @ kx)
        return r_t.transpose(1, 2).to(self.source.device, torch.float32)

    def train_step(self, batch: Any) -> float:
        if self.cfg.method == "finetune":
            self.model.train()
        # Free last step's gradients before the forward: fine-tuning would otherwise hold a
        # second copy of the weights' size through it (peak memory; benchmarks/train_cost.py).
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
            "fingerprint": json.dumps(self.fingerprint),
        }

    def save_checkpoint(self) -> None:
        if self.rank == 0:
            atomic_write(self.checkpoint_path, lambda f: torch.save(self.state(), f))

    def load_checkpoint(self) -> None:
        # weights_only=True: tensors and plain containers only, never code.
        state = torch.load(self.checkpoint_path, map_location="cpu", weights_only=True)
        saved_print = json.loads(state.get("fingerprint", "null"))  # null: written before fingerprints
        differences = describe_difference(saved_print, self.fingerprint) if saved_print else []
        if differences:
            raise ValueError(f"--resume: {self.checkpoint_path} was written by another run: {'; '.join(differences)}; "
                             "resume with the data and model it started with, or start a new --out")
        if state["step"] > self.cfg.steps:
            raise ValueError(f"--resume --steps {self.cfg.steps}: the run in '{self.out_dir}' already did {state['step']} "
                             f"steps; --steps is the total, so pass --steps {state['step'] + 1} or more")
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
