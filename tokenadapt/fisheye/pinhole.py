"""The pinhole (perspective) camera: the frame training images come from."""

from __future__ import annotations

import math

import torch

from tokenadapt.fisheye._checks import Scalar
from tokenadapt.fisheye.camera import Camera


class Pinhole(Camera):
    """Perspective camera: ``u = fx * x / z + cx``, ``v = fy * y / z + cy``.

    Args:
        fx, fy: focal lengths in pixels, ``()`` or ``(B,)``.
        cx, cy: principal point in pixels (OpenCV pixel-centre convention, see ``camera``).
        width, height: image size in pixels, shared by the batch.

    >>> cam = Pinhole.from_fov(90.0, 640, 480)
    >>> cam.project(torch.tensor([0.0, 0.0, 2.0]))[0]
    tensor([319.5000, 239.5000])
    >>> round(float(cam.fov_deg()), 4)
    90.0
    """

    param_names = ("fx", "fy", "cx", "cy")
    radial = True

    def __init__(self, fx: Scalar, fy: Scalar, cx: Scalar, cy: Scalar, width: int, height: int) -> None:
        self._init_params(dict(fx=fx, fy=fy, cx=cx, cy=cy), width, height)

    @classmethod
    def from_fov(cls, fov_deg: float, width: int, height: int) -> Pinhole:
        """Square pixels, centred principal point, ``fov_deg`` the horizontal field of view (edge to edge)."""
        if not 0.0 < fov_deg < 180.0:
            raise ValueError(f"fov_deg={fov_deg!r}; a pinhole needs a field of view in (0, 180) degrees")
        f = (width / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
        return cls(f, f, (width - 1) / 2.0, (height - 1) / 2.0, width, height)

    def max_angle(self) -> torch.Tensor:
        """The largest angle (radians) between the optical axis and a ray through the image: a corner's."""
        p = self._params
        dx = torch.maximum(p["cx"] + 0.5, self.width - 0.5 - p["cx"]) / p["fx"]
        dy = torch.maximum(p["cy"] + 0.5, self.height - 0.5 - p["cy"]) / p["fy"]
        return torch.atan(torch.sqrt(dx * dx + dy * dy))

    def project(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Points ``(..., 3)`` to pixels ``(..., 2)``; ``valid`` where ``z > 0``."""
        points, p, out = self._inputs(points, 3, "points")
        x, y, z = points.unbind(-1)
        valid = z > 0
        z_safe = torch.where(valid, z, torch.ones_like(z))
        u = p["fx"] * x / z_safe + p["cx"]
        v = p["fy"] * y / z_safe + p["cy"]
        return torch.stack([u, v], -1).to(out), valid

    def unproject(self, pixels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Pixels ``(..., 2)`` to unit rays ``(..., 3)`` with ``z > 0``; every pixel is valid."""
        pixels, p, out = self._inputs(pixels, 2, "pixels")
        mx = (pixels[..., 0] - p["cx"]) / p["fx"]
        my = (pixels[..., 1] - p["cy"]) / p["fy"]
        rays = torch.stack([mx, my, torch.ones_like(mx)], -1)
        rays = (rays / torch.linalg.vector_norm(rays, dim=-1, keepdim=True)).to(out)
        return rays, torch.ones(rays.shape[:-1], dtype=torch.bool, device=rays.device)
