"""The camera base class shared by the pinhole, Kannala-Brandt and unified models.

Conventions, for every camera in this package:

- Pixel coordinates follow OpenCV: pixel ``(u, v)`` with integer indices has its centre at the
  coordinate ``(u, v)``, so an image of width ``W`` spans ``[-0.5, W - 0.5]``; ``u`` grows to the
  right (columns), ``v`` down (rows).
- Camera coordinates: ``x`` right, ``y`` down, ``z`` forward along the optical axis.
- Parameters are tensors of shape ``()`` (one camera) or ``(B,)`` (one camera per sample). With a
  batch, points and pixels carry it as their leading dimension: ``(B, ..., 3)`` and ``(B, ..., 2)``.
- Cameras are immutable: ``.to()`` returns a new camera, which is what makes warp grids cacheable.
"""

from __future__ import annotations

import abc
import math
from typing import ClassVar

import torch

from tokenadapt.fisheye._checks import as_param, broadcast_params, check_batch, check_last_dim, check_size


class Camera(abc.ABC):
    """A central camera: ``project`` maps 3-D points to pixels, ``unproject`` maps pixels to rays.

    Subclasses list their parameters in ``param_names`` and implement ``project`` and ``unproject``.
    """

    param_names: ClassVar[tuple[str, ...]] = ()
    # True where the model is radially symmetric about (cx, cy) in ((u - cx) / fx, (v - cy) / fy), and
    # its validity ends at one angle: warp grids then come from a 1-D table (see ``radial``).
    radial: ClassVar[bool] = False

    def _init_params(self, values: dict[str, object], width: int, height: int) -> None:
        check_size(width, height)
        params = {name: as_param(v, name) for name, v in values.items()}  # type: ignore[arg-type]
        dtypes = [v.dtype for v in values.values() if isinstance(v, torch.Tensor) and v.is_floating_point()]
        self._params, self.batch_shape = broadcast_params(params, dtypes)
        self.width, self.height = width, height
        for name, p in self._params.items():
            if not bool(torch.isfinite(p.detach()).all()):
                raise ValueError(f"{name}={p.detach().tolist()}; expected finite camera parameters (no NaN or inf)")
        for name in ("fx", "fy"):
            p = self._params[name].detach()
            if not bool((p > 0).all()):  # finite: checked above for every parameter
                raise ValueError(f"{name}={p.tolist()}; expected finite focal lengths > 0 in pixels")

    def __getattr__(self, name: str) -> torch.Tensor:
        params = self.__dict__.get("_params", {})
        if name in params:
            return params[name]
        raise AttributeError(f"{type(self).__name__} has no attribute {name!r}")

    @property
    def dtype(self) -> torch.dtype:
        return self._params["fx"].dtype

    @property
    def device(self) -> torch.device:
        return self._params["fx"].device

    def params(self) -> dict[str, torch.Tensor]:
        """The parameters by name, each of shape ``batch_shape``."""
        return dict(self._params)

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> Camera:
        """A new camera with every parameter moved to ``device`` and cast to ``dtype``."""
        moved = {n: p.to(device=device, dtype=dtype) for n, p in self._params.items()}
        return type(self)(**moved, width=self.width, height=self.height)

    def _bcast(self, ndim: int, dtype: torch.dtype | None = None) -> dict[str, torch.Tensor]:
        """Parameters reshaped to broadcast against a tensor with ``ndim`` dims whose first is the batch."""
        params = self._params if dtype is None else {n: p.to(dtype) for n, p in self._params.items()}
        if not self.batch_shape:
            return params
        shape = self.batch_shape + (1,) * (ndim - 1)
        return {n: p.reshape(shape) for n, p in params.items()}

    def _inputs(self, x: torch.Tensor, ndim_last: int, name: str
                ) -> tuple[torch.Tensor, dict[str, torch.Tensor], torch.dtype]:
        """Check ``x`` ``(..., ndim_last)``; return it and the parameters in the working dtype, and the output dtype.

        float32 is computed in float64 (except on MPS, which has none) and rounded once at the end:
        in float32 a chain of a dozen operations on ~500 px coordinates already loses 1e-4 px.
        """
        check_last_dim(x, ndim_last, name)
        check_batch(x, self.batch_shape, name)
        out_dtype = torch.promote_types(x.dtype, self.dtype)
        work = torch.float64 if out_dtype == torch.float32 and x.device.type != "mps" else out_dtype
        return x.to(work), self._bcast(x.ndim - 1, work), out_dtype

    @abc.abstractmethod
    def project(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Map camera-frame points ``(..., 3)`` to pixels ``(..., 2)`` and a validity mask ``(...)``.

        ``valid`` says the model is defined for the point (e.g. in front of a pinhole, within a
        fisheye's angle range); it does not check the image bounds, see ``in_image``.
        """

    @abc.abstractmethod
    def unproject(self, pixels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Map pixels ``(..., 2)`` to unit rays ``(..., 3)`` and a validity mask ``(...)``."""

    def in_image(self, pixels: torch.Tensor) -> torch.Tensor:
        """``(...)`` bool: the pixel coordinate lies on the image, ``[-0.5, W - 0.5] x [-0.5, H - 0.5]``."""
        u, v = pixels[..., 0], pixels[..., 1]
        return (u >= -0.5) & (u <= self.width - 0.5) & (v >= -0.5) & (v <= self.height - 0.5)

    def fov_deg(self) -> torch.Tensor:
        """Horizontal field of view in degrees, edge to edge through the principal point, shape ``batch_shape``.

        NaN where an edge pixel has no valid ray (e.g. outside a fisheye's image circle).
        """
        p = self._bcast(2)
        cy = p["cy"].expand(self.batch_shape + (1,)) if self.batch_shape else p["cy"].reshape(1)
        left = torch.stack([torch.full_like(cy, -0.5), cy], -1)
        right = torch.stack([torch.full_like(cy, self.width - 0.5), cy], -1)
        rays, valid = self.unproject(torch.cat([left, right], -2))  # (..., 2, 3)
        angles = torch.acos(rays[..., 2].clamp(-1.0, 1.0)).sum(-1)
        fov = torch.where(valid.all(-1), angles * (180.0 / math.pi), torch.full_like(angles, math.nan))
        return fov if self.batch_shape else fov.reshape(())

    def __repr__(self) -> str:
        def fmt(t: torch.Tensor) -> str:
            return f"{t.item():.6g}" if t.ndim == 0 else f"<{tuple(t.shape)}>"
        body = ", ".join(f"{n}={fmt(p)}" for n, p in self._params.items())
        return f"{type(self).__name__}({body}, width={self.width}, height={self.height})"


def pixel_grid(width: int, height: int, *, dtype: torch.dtype | None = None,
               device: torch.device | str | None = None) -> torch.Tensor:
    """Pixel-centre coordinates ``(H, W, 2)`` as ``(u, v)``: entry ``[v, u]`` holds ``(u, v)``.

    >>> pixel_grid(3, 2)[1, 2]
    tensor([2., 1.])
    """
    check_size(width, height)
    dtype = dtype or torch.get_default_dtype()
    v, u = torch.meshgrid(torch.arange(height, dtype=dtype, device=device),
                          torch.arange(width, dtype=dtype, device=device), indexing="ij")
    return torch.stack([u, v], -1)
