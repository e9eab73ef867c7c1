r"""The pinhole camera with radial-tangential (Brown-Conrady) distortion: OpenCV's ``cv2.projectPoints``
model and COLMAP's ``OPENCV``, ``SIMPLE_RADIAL`` and ``RADIAL`` cameras.

.. math::
    (m_x, m_y) = (x / z, y / z), \qquad (d_x, d_y) = D_{k_1 k_2 k_3 p_1 p_2}(m_x, m_y), \qquad
    (u, v) = (f_x d_x + c_x, f_y d_y + c_y),

with :math:`D` the distortion of ``_radtan`` (OpenCV's five-coefficient form ``k1, k2, p1, p2, k3``).
Defined for points in front of the camera (``z > 0``) whose normalized radius lies before the
distortion's turning radius, where it is one-to-one; ``unproject`` inverts it iteratively with a
convergence test. With every coefficient 0 it is :class:`~tokenadapt.fisheye.Pinhole`.
"""

from __future__ import annotations

import torch

from tokenadapt.fisheye import _radtan
from tokenadapt.fisheye._checks import Scalar
from tokenadapt.fisheye.camera import Camera

_DISTORTION = ("k1", "k2", "k3", "p1", "p2")


class BrownConrady(Camera):
    """Pinhole camera with OpenCV's radial-tangential lens distortion (``k1, k2, p1, p2, k3``).

    Args:
        fx, fy: focal lengths in pixels, ``()`` or ``(B,)``.
        cx, cy: principal point in pixels (OpenCV pixel-centre convention).
        width, height: image size in pixels, shared by the batch.
        k1, k2, k3: radial distortion, multiplying ``r^2, r^4, r^6``.
        p1, p2: tangential distortion.

    >>> cam = BrownConrady(100.0, 100.0, 50.0, 50.0, 101, 101, k1=0.1)
    >>> cam.project(torch.tensor([1.0, 0.0, 1.0]))[0]  # m_x = 1, times 1 + 0.1
    tensor([160.,  50.])
    >>> rays, valid = cam.unproject(torch.tensor([160.0, 50.0]))
    >>> torch.allclose(rays, torch.tensor([0.5 ** 0.5, 0.0, 0.5 ** 0.5]), atol=1e-7), bool(valid)
    (True, True)
    """

    param_names = ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "p1", "p2")

    def __init__(self, fx: Scalar, fy: Scalar, cx: Scalar, cy: Scalar, width: int, height: int,
                 k1: Scalar = 0.0, k2: Scalar = 0.0, k3: Scalar = 0.0, p1: Scalar = 0.0, p2: Scalar = 0.0) -> None:
        self._init_params(dict(fx=fx, fy=fy, cx=cx, cy=cy, k1=k1, k2=k2, k3=k3, p1=p1, p2=p2), width, height)
        for name in _DISTORTION:
            value = self._params[name].detach()
            if not bool(torch.isfinite(value).all()):
                raise ValueError(f"{name}={value.tolist()}; expected finite distortion coefficients")

    @property
    def radial(self) -> bool:  # type: ignore[override]
        """Radially symmetric (the 1-D warp table applies) unless a tangential term is non-zero."""
        return not any(bool((self._params[n] != 0).any()) for n in ("p1", "p2"))

    def _coeffs(self, p: dict[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        c = {n: p[n] for n in _DISTORTION}
        return c, _radtan.turning_s(c["k1"], c["k2"], c["k3"]).to(p["k1"].dtype)

    def project(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Points ``(..., 3)`` to pixels ``(..., 2)``; ``valid`` where ``z > 0`` and the distortion is one-to-one."""
        points, p, out = self._inputs(points, 3, "points")
        x, y, z = points.unbind(-1)
        valid = z > 0
        z_safe = torch.where(valid, z, torch.ones_like(z))
        c, s_max = self._coeffs(p)
        mx, my = x / z_safe, y / z_safe
        valid = valid & _radtan.forward_valid(mx.detach(), my.detach(), c, s_max)
        dx, dy = _radtan.distort(mx, my, c)
        return torch.stack([p["fx"] * dx + p["cx"], p["fy"] * dy + p["cy"]], -1).to(out), valid

    def unproject(self, pixels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Pixels ``(..., 2)`` to unit rays ``(..., 3)`` with ``z > 0``; ``valid`` where the undistortion
        found a point before the turning radius and converged."""
        pixels, p, out = self._inputs(pixels, 2, "pixels")
        c, s_max = self._coeffs(p)
        mx, my, valid = _radtan.undistort((pixels[..., 0] - p["cx"]) / p["fx"],
                                          (pixels[..., 1] - p["cy"]) / p["fy"], c, s_max)
        rays = torch.stack([mx, my, torch.ones_like(mx)], -1)
        rays = rays / torch.linalg.vector_norm(rays, dim=-1, keepdim=True)
        return rays.to(out), valid
