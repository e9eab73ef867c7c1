r"""The unified (Mei) omnidirectional camera, the model of KITTI-360's fisheye cameras, with MEI distortion.

A point is first put on the unit sphere, then projected by a pinhole whose centre sits ``xi`` behind
the sphere's centre, then distorted on that plane (Mei & Rives 2007; OpenCV ``cv2.omnidir``):

.. math::
    (m_x, m_y) = \frac{(x_s, y_s)}{z_s + \xi}, \qquad (d_x, d_y) = D_{k_1 k_2 p_1 p_2}(m_x, m_y),
    \qquad (u, v) = (f_x d_x + c_x, f_y d_y + c_y),

with :math:`D` the radial-tangential distortion of ``_radtan`` (``k3 = 0``). ``xi = 0`` is a pinhole
and ``xi = 1`` the stereographic fisheye. The sphere step is defined (and one-to-one) where
:math:`z_s > -w` with :math:`w = \xi` for :math:`\xi \le 1` and :math:`1/\xi` otherwise (Usenko et al.,
*The Double Sphere Camera Model*, 2018); for :math:`\xi > 1` undistorted radii beyond
:math:`r^2 = 1/(\xi^2 - 1)` have no ray. The distortion is one-to-one up to its turning radius and
where its Jacobian determinant is positive; points or pixels outside any of these come back
``valid=False``.

Without distortion (all four terms 0, the default) ``unproject`` is closed-form; with it, the plane
is undistorted iteratively (``_radtan.undistort``: a bracketed radial Newton solve, then 2-D Newton for
the tangential terms, with a convergence test).

**KITTI-360.** The calibration files ``image_02.yaml`` / ``image_03.yaml`` give ``xi``, ``k1, k2, p1,
p2`` and ``gamma1, gamma2, u0, v0`` (= ``fx, fy, cx, cy``); see ``camera_io``. The toolkit's own
``CameraFisheye.cam2image`` applies ``k1, k2`` only and drops ``p1, p2``; this class applies all four,
as OpenCV's ``cv2.omnidir`` does (tests check both).
"""

from __future__ import annotations

import math

import torch

from tokenadapt.fisheye import _radtan
from tokenadapt.fisheye._checks import Scalar
from tokenadapt.fisheye.camera import Camera

_DISTORTION = ("k1", "k2", "p1", "p2")


class UnifiedCamera(Camera):
    """The unified camera model (Mei & Rives 2007; Geyer & Daniilidis 2000) with MEI lens distortion.

    Args:
        fx, fy: focal lengths in pixels (of the generalized pinhole), ``()`` or ``(B,)``.
        cx, cy: principal point in pixels (OpenCV pixel-centre convention).
        xi: the mirror parameter, ``>= 0``.
        width, height: image size in pixels, shared by the batch.
        k1, k2: radial distortion of the projection plane (OpenCV ``cv2.omnidir``'s ``D[0:2]``).
        p1, p2: tangential distortion (``D[2:4]``).

    >>> cam = UnifiedCamera(100.0, 100.0, 50.0, 50.0, 1.0, 101, 101)
    >>> cam.project(torch.tensor([1.0, 0.0, 0.0]))  # 90 degrees: m_x = 1 / (0 + 1)
    (tensor([150.,  50.]), tensor(True))
    >>> cam.unproject(torch.tensor([150.0, 50.0]))[0]
    tensor([1., 0., 0.])
    >>> bent = UnifiedCamera(100.0, 100.0, 50.0, 50.0, 1.0, 101, 101, k1=0.1)
    >>> bent.project(torch.tensor([1.0, 0.0, 0.0]))[0]  # m_x = 1, times 1 + 0.1 * 1^2
    tensor([160.,  50.])
    >>> rays, valid = bent.unproject(torch.tensor([160.0, 50.0]))  # iteratively
    >>> torch.allclose(rays, torch.tensor([1.0, 0.0, 0.0]), atol=1e-7), bool(valid)
    (True, True)
    """

    param_names = ("fx", "fy", "cx", "cy", "xi", "k1", "k2", "p1", "p2")

    def __init__(self, fx: Scalar, fy: Scalar, cx: Scalar, cy: Scalar, xi: Scalar, width: int,
                 height: int, k1: Scalar = 0.0, k2: Scalar = 0.0, p1: Scalar = 0.0, p2: Scalar = 0.0) -> None:
        self._init_params(dict(fx=fx, fy=fy, cx=cx, cy=cy, xi=xi, k1=k1, k2=k2, p1=p1, p2=p2), width, height)
        xi_ = self._params["xi"].detach()
        if not bool((torch.isfinite(xi_) & (xi_ >= 0)).all()):
            raise ValueError(f"xi={xi_.tolist()}; the unified model needs a finite xi >= 0")
        for name in _DISTORTION:
            value = self._params[name].detach()
            if not bool(torch.isfinite(value).all()):
                raise ValueError(f"{name}={value.tolist()}; expected finite distortion coefficients")
        # The closed-form inverse applies exactly when every term is 0 and no gradient is asked of them.
        self._distorted = any(bool((self._params[n] != 0).any()) or self._params[n].requires_grad
                              for n in _DISTORTION)

    @property
    def radial(self) -> bool:  # type: ignore[override]
        """Radially symmetric (the 1-D warp table applies) unless a tangential term is non-zero."""
        return not any(bool((self._params[n] != 0).any()) for n in ("p1", "p2"))

    @classmethod
    def from_fov(cls, fov_deg: float, width: int, height: int, xi: float = 1.0) -> UnifiedCamera:
        """Square pixels, centred, no distortion, ``fov_deg`` spanning the image width (edge to edge)."""
        half = math.radians(fov_deg) / 2.0
        w = xi if xi <= 1.0 else 1.0 / xi
        if not (0.0 < half < math.pi and math.cos(half) > -w):
            limit = 2 * math.degrees(math.acos(-w))
            raise ValueError(f"fov_deg={fov_deg!r} is beyond what a unified camera with xi={xi} can "
                             f"image; use fov_deg < {limit:.4g} or a larger xi")
        f = (width / 2.0) * (math.cos(half) + xi) / math.sin(half)
        return cls(f, f, (width - 1) / 2.0, (height - 1) / 2.0, xi, width, height)

    def _coeffs(self, p: dict[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """The distortion coefficients (``k3 = 0``) and the largest undistorted ``s = r^2`` with a ray."""
        c = {n: p[n] for n in _DISTORTION} | {"k3": torch.zeros_like(p["k1"])}
        xi = p["xi"].detach()
        lift = torch.where(xi > 1, 1 / (xi * xi - 1).clamp_min(1e-300), torch.full_like(xi, float("inf")))
        return c, torch.minimum(lift, _radtan.turning_s(c["k1"], c["k2"], c["k3"]).to(lift))

    def project(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Points ``(..., 3)`` to pixels ``(..., 2)``.

        ``valid`` where :math:`z_s > -\\min(\\xi, 1/\\xi)` and, with distortion, where it is one-to-one.
        """
        points, p, out = self._inputs(points, 3, "points")
        x, y, z = points.unbind(-1)
        xi = p["xi"]
        d = torch.linalg.vector_norm(points, dim=-1)
        w = torch.where(xi <= 1, xi, 1 / xi)
        valid = (d > 0) & (z > -w * d)
        denom = torch.where(valid, z + xi * d, torch.ones_like(d))
        mx, my = x / denom, y / denom
        if self._distorted:
            c, s_max = self._coeffs(p)
            valid = valid & _radtan.forward_valid(mx.detach(), my.detach(), c, s_max)
            mx, my = _radtan.distort(mx, my, c)
        u = p["fx"] * mx + p["cx"]
        v = p["fy"] * my + p["cy"]
        return torch.stack([u, v], -1).to(out), valid

    def unproject(self, pixels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Pixels ``(..., 2)`` to unit rays ``(..., 3)``; ``valid`` where a ray exists (and, with
        distortion, the undistortion converged). Gradients flow to the pixels and the parameters."""
        pixels, p, out = self._inputs(pixels, 2, "pixels")
        xi = p["xi"]
        mx = (pixels[..., 0] - p["cx"]) / p["fx"]
        my = (pixels[..., 1] - p["cy"]) / p["fy"]
        solved = torch.ones_like(mx, dtype=torch.bool)
        if self._distorted:
            c, s_max = self._coeffs(p)
            mx, my, solved = _radtan.undistort(mx, my, c, s_max)
        r2 = mx * mx + my * my
        disc = 1 + (1 - xi * xi) * r2
        ok = disc >= 0
        factor = (xi + torch.sqrt(torch.where(ok, disc, torch.ones_like(disc)))) / (1 + r2)
        rays = torch.stack([factor * mx, factor * my, factor - xi], -1)  # on the unit sphere already
        w = torch.where(xi <= 1, xi, 1 / xi)
        valid = ok & (rays[..., 2] > -w) & solved
        return rays.to(out), valid
