"""Shared builders for the recipe tests: an oracle model and dataset folders (tiny models: tokenadapt_lab.tiny)."""

from __future__ import annotations

import json
import socket
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from tokenadapt.models import DepthAdapter, GenericAdapter
from tokenadapt_lab.tiny import depth_anything_adapter as tiny_depth_anything  # noqa: F401  (re-exported for the tests)

A, B = 0.8, 0.2  # an "oracle" depth model reads disparity off the red channel: A * red + B


def oracle_forward(model, pixel_values: torch.Tensor) -> torch.Tensor:
    return A * pixel_values[:, 0] + B  # (B, H, W) disparity


def oracle_adapter(output_kind: str = "disparity") -> DepthAdapter:
    """A perfect model for datasets written by write_dataset: it predicts 1 / gt (or gt)."""
    forward = oracle_forward if output_kind == "disparity" else oracle_depth_forward
    return GenericAdapter(torch.nn.Identity(), forward=forward, blocks=[], patch_size=2,
                          mean=(0.0, 0.0, 0.0), std=(1.0, 1.0, 1.0), output_kind=output_kind)


def oracle_depth_forward(model, pixel_values: torch.Tensor) -> torch.Tensor:
    return 1.0 / oracle_forward(model, pixel_values)


def write_dataset(root: Path, *, n: int = 2, size: tuple[int, int] = (28, 42), meta: dict | None = None,
                  depth_format: str = "npy", transform=None, seed: int = 0) -> list[np.ndarray]:
    """Images whose red channel encodes the z-depth: z = 1 / (A * red + B); returns the z-depths."""
    rng = np.random.default_rng(seed)
    (root / "images").mkdir(parents=True)
    (root / "depth").mkdir()
    depths = []
    for i in range(n):
        red = rng.integers(0, 256, size, dtype=np.uint8)
        rgb = np.stack([red, rng.integers(0, 256, size, dtype=np.uint8), red], -1)
        Image.fromarray(rgb).save(root / "images" / f"{i:03d}.png")
        z = (1.0 / (A * red.astype(np.float64) / 255.0 + B)).astype(np.float32)
        depths.append(z)
        stored = transform(z) if transform is not None else z
        if depth_format == "npy":
            np.save(root / "depth" / f"{i:03d}.npy", stored)
        elif depth_format == "npz":
            np.savez(root / "depth" / f"{i:03d}.npz", depth=stored)
        else:
            Image.fromarray(np.round(stored * 1000).astype(np.uint16)).save(root / "depth" / f"{i:03d}.png")
    if meta is not None:
        (root / "dataset.json").write_text(json.dumps(meta))
    return depths


def free_port() -> int:
    """A free TCP port on the loopback interface (for the DDP tests' rendezvous)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
