"""Validation helpers shared by the camera models and warps.

Every check raises ``ValueError`` or ``TypeError`` that quotes the bad value, what was expected
and how to fix it; none uses ``assert``.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import torch

Scalar = float | int | torch.Tensor


def as_param(value: Scalar, name: str, *, dtype: torch.dtype | None = None,
             device: torch.device | str | None = None) -> torch.Tensor:
    """Convert one camera parameter to a floating tensor of shape ``()`` or ``(B,)``."""
    if isinstance(value, bool) or not isinstance(value, (float, int, torch.Tensor)):
        raise TypeError(
            f"{name}={value!r} has type {type(value).__name__}; expected a float or a torch.Tensor "
            f"of shape () or (B,)")
    # Python numbers stay float64 until broadcast_params picks the dtype, so they lose no precision
    # when the tensor parameters beside them are float64.
    t = torch.as_tensor(value, device=device,
                        dtype=torch.float64 if not isinstance(value, torch.Tensor) else None)
    if not t.is_floating_point():
        t = t.to(torch.get_default_dtype())
    if dtype is not None:
        t = t.to(dtype)
    if t.ndim > 1:
        raise ValueError(
            f"{name} has shape {tuple(t.shape)}; expected () or (B,): one value per camera. "
            f"Flatten it with .reshape(-1)")
    return t


def broadcast_params(params: dict[str, torch.Tensor], tensor_dtypes: list[torch.dtype]
                     ) -> tuple[dict[str, torch.Tensor], tuple[int, ...]]:
    """Give all parameters one shape, ``()`` or ``(B,)``, and one dtype; return them and the batch shape.

    The dtype promotes ``tensor_dtypes`` (those of the parameters given as tensors); with none, it is
    torch's default dtype.
    """
    sizes = {name: t.shape[0] for name, t in params.items() if t.ndim == 1}
    if len(set(sizes.values())) > 1:
        raise ValueError(
            f"camera parameters disagree on the batch size: {sizes}; give every batched parameter "
            f"the same length B (or a scalar, shared by the batch)")
    if not sizes:
        batch_shape: tuple[int, ...] = ()
    else:
        batch_shape = (next(iter(sizes.values())),)
    dtype = functools.reduce(torch.promote_types, tensor_dtypes) if tensor_dtypes else torch.get_default_dtype()
    devices = {t.device for t in params.values() if t.device.type != "cpu"}
    if len(devices) > 1:
        raise ValueError(f"camera parameters live on several devices {devices}; move them to one")
    device = devices.pop() if devices else torch.device("cpu")
    out = {name: t.to(device=device, dtype=dtype).expand(batch_shape).clone() if t.shape != batch_shape
           else t.to(device=device, dtype=dtype)
           for name, t in params.items()}
    return out, batch_shape


def check_size(width: int, height: int) -> None:
    """Check an image size given as two positive Python ints."""
    for name, value in (("width", width), ("height", height)):
        if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
            raise ValueError(f"{name}={value!r}; expected a positive int number of pixels")


def check_last_dim(x: torch.Tensor, size: int, name: str) -> None:
    """Check that ``x`` is a floating tensor of shape ``(..., size)``."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} has type {type(x).__name__}; expected a torch.Tensor of shape (..., {size})")
    if x.ndim == 0 or x.shape[-1] != size:
        raise ValueError(f"{name} has shape {tuple(x.shape)}; expected (..., {size})")
    if not x.is_floating_point():
        raise TypeError(f"{name} has dtype {x.dtype}; expected a floating dtype, e.g. x.float()")


def check_batch(x: torch.Tensor, batch_shape: Sequence[int], name: str) -> None:
    """Check that a batched camera's points carry the batch as their leading dimension."""
    if len(batch_shape) == 0:
        return
    b = batch_shape[0]
    if x.ndim < 2 or x.shape[0] != b:
        raise ValueError(
            f"{name} has shape {tuple(x.shape)} but the camera holds a batch of {b}; expected "
            f"({b}, ..., {x.shape[-1]}): one leading entry per camera")


def check_choice(value: str, name: str, choices: Sequence[str]) -> None:
    """Check a string option against its allowed values."""
    if value not in choices:
        raise ValueError(f"{name}={value!r}; expected one of {list(choices)}")
