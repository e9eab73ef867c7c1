r"""The unified (Mei) omnidirectional camera, the model of KITTI-360's fisheye cameras.

A point is first put on the unit sphere, then projected by a pinhole whose centre sits ``xi`` behind
the sphere's centre:

.. math::
    (m_x, m_y) = \frac{(x_s, y_s)}{z_s + \xi}, \qquad (u, v) = (f_x m_x + c_x, f_y m_y + c_y),

so ``xi = 0`` is a pinhole and ``xi = 1`` the stereographic fisheye. Projection is defined (and
one-to-one) where :math:`z_s > -w` with :math:`w = \xi` for :math:`\xi \le 1` and :math:`1/\xi`
otherwise (Usenko et al., *The Double Sphere Camera Model*, 2018); other points come back
``valid=False``. For :math:`\xi > 1` pixels beyond :math:`r^2 > 1/(\xi^2 - 1)` have no ray.

KITTI-360's calibration files also list radial-tangential distortion ``k1, k2, p1, p2`` applied to
``(m_x, m_y)``. It is not modelled here: its inverse has no closed form and needs its own branch
checks. This class covers the undistorted unified family, enough to test tokens trained on
Kannala-Brandt warps on a second fisheye family.
"""

from __future__ import annotations

import math

import torch

from tokenadapt.fisheye._checks import Scalar
from tokenadapt.fisheye.camera import Camera


class UnifiedCamera(Camera):
    """The unified camera model (Mei & Rives 2007; Geyer & Daniilidis 2000) without lens distortion.

    Args:
        fx, fy: focal lengths in pixels (of the generalized pinhole), ``()`` or ``(B,)``.
        cx, cy: principal point in pixels (OpenCV pixel-centre convention).
        xi: the mirror parameter, ``>= 0``.
        width, height: image size in pixels, shared by the batch.

    >>> cam = UnifiedCamera(100.0, 100.0, 50.0, 50.0, 1.0, 101, 101)
    >>> cam.project(torch.tensor([1.0, 0.0, 0.0]))  # 90 degrees: m_x = 1 / (0 + 1)
    (tensor([150.,  50.]), tensor(True))
    >>> cam.unproject(torch.tensor([150.0, 50.0]))[0]
    tensor([1., 0., 0.])
    """

    param_names = ("fx", "fy", "cx", "cy", "xi")
    radial = True

    def __init__(self, fx: Scalar, fy: Scalar, cx: Scalar, cy: Scalar, xi: Scalar, width: int,
                 height: int) -> None:
        self._init_params(dict(fx=fx, fy=fy, cx=cx, cy=cy, xi=xi), width, height)
        xi_ = self._params["xi"].detach()
        if not bool((torch.isfinite(xi_) & (xi_ >= 0)).all()):
            raise ValueError(f"xi={xi_.tolist()}; the unified model needs a finite xi >= 0")

    @classmethod
    def from_fov(cls, fov_deg: float, width: int, height: int, xi: float = 1.0) -> "UnifiedCamera":
        """Square pixels, centred, ``fov_deg`` spanning the image width (edge to edge)."""
        half = math.radians(fov_deg) / 2.0
        w = xi if xi <= 1.0 else 1.0 / xi
        if not (0.0 < half < math.pi and math.cos(half) > -w):
            limit = 2 * math.degrees(math.acos(-w))
            raise ValueError(f"fov_deg={fov_deg!r} is beyond what a unified camera with xi={xi} can "
                             f"image; use fov_deg < {limit:.4g} or a larger xi")
        f = (width / 2.0) * (math.cos(half) + xi) / math.sin(half)
        return cls(f, f, (width - 1) / 2.0, (height - 1) / 2.0, xi, width, height)

    def project(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Points ``(..., 3)`` to pixels ``(..., 2)``; ``valid`` where :math:`z_s > -\\min(\\xi, 1/\\xi)`."""
        points, p, out = self._inputs(points, 3, "points")
        x, y, z = points.unbind(-1)
        xi = p["xi"]
        d = torch.linalg.vector_norm(points, dim=-1)
        w = torch.where(xi <= 1, xi, 1 / xi)
        valid = (d > 0) & (z > -w * d)
        denom = torch.where(valid, z + xi * d, torch.ones_like(d))
        u = p["fx"] * x / denom + p["cx"]
        v = p["fy"] * y / denom + p["cy"]
        return torch.stack([u, v], -1).to(out), valid

    def unproject(self, pixels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Pixels ``(..., 2)`` to unit rays ``(..., 3)`` (closed form); ``valid`` where a ray exists."""
        pixels, p, out = self._inputs(pixels, 2, "pixels")
        xi = p["xi"]
        mx = (pixels[..., 0] - p["cx"]) / p["fx"]
        my = (pixels[..., 1] - p["cy"]) / p["fy"]
        r2 = mx * mx + my * my
        disc = 1 + (1 - xi * xi) * r2
        ok = disc >= 0
        factor = (xi + torch.sqrt(torch.where(ok, disc, torch.ones_like(disc)))) / (1 + r2)
        rays = torch.stack([factor * mx, factor * my, factor - xi], -1)  # on the unit sphere already
        w = torch.where(xi <= 1, xi, 1 / xi)
        valid = ok & (rays[..., 2] > -w)
        return rays.to(out), valid
