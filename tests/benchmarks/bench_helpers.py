"""Helpers of the benchmark tests: tiny model specs, CPU stand-ins for the two GPU calls, and readers of the
committed zero-shot scores."""

import time

import pytest

TINY = {
    "da": dict(family="da", hidden=32, depth=2, heads=2, out=[1, 2], neck=[16, 32], fusion=16),
    "dpt": dict(family="dpt", hidden=32, depth=2, heads=2, out=[0, 1], neck=[16, 32], fusion=16),
}


def fake_cuda(monkeypatch: pytest.MonkeyPatch) -> None:
    """Replace `devices.cuda_time_ms`, `cuda_peak_bytes` and `cuda_memory` with CPU measurements.

    Times come from perf_counter, peaks from the CPU profiler's allocation events (a window peak,
    so "allocated before" is 0): the code around them runs as on a GPU, with CPU tensors.
    """
    import devices
    import overhead

    def time_ms(fn):
        t = time.perf_counter()
        fn()
        return (time.perf_counter() - t) * 1e3

    monkeypatch.setattr(devices, "cuda_time_ms", time_ms)
    monkeypatch.setattr(devices, "cuda_peak_bytes", lambda fn: (0, overhead.profile_forward(fn)[0]))
    monkeypatch.setattr(devices, "cuda_memory", lambda: (0, 0))


def prior_ratios(row: dict, digits: int | None = 2) -> list[float]:
    """Model / prior (a) and model / prior (b) of a zero-shot or lofo row, rounded as RESULTS.md writes them
    (``digits=None``: unrounded, for comparing with the bar)."""
    ratios = [row["model"]["abs_rel"] / row[p]["abs_rel"] for p in ("ramp", "mean map")]
    return ratios if digits is None else [round(r, digits) for r in ratios]


def images_worse_than_mean_map(row: dict) -> int:
    """How many test images the model scores worse on than prior (b), the mean map."""
    return sum(m > b for m, b in zip(row["model"]["per_image"], row["mean map"]["per_image"]))
