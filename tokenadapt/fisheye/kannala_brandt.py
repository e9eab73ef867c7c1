r"""The Kannala-Brandt fisheye camera in the convention of OpenCV ``cv2.fisheye`` and COLMAP ``OPENCV_FISHEYE``.

A ray at angle :math:`\theta` from the optical axis and azimuth :math:`\varphi` lands at

.. math::
    \theta_d = \theta (1 + k_1\theta^2 + k_2\theta^4 + k_3\theta^6 + k_4\theta^8), \qquad
    (u, v) = (f_x \theta_d \cos\varphi + c_x,\; f_y \theta_d \sin\varphi + c_y).

**The paper's form.** Paper Eq. 1 writes :math:`r(\theta) = a_1\theta + a_2\theta^3 + a_3\theta^5 + a_4\theta^7`
(Kannala & Brandt 2004). It is the same odd polynomial with the leading coefficient pulled out:
:math:`r = a_1 \theta (1 + (a_2/a_1)\theta^2 + (a_3/a_1)\theta^4 + (a_4/a_1)\theta^6)`, so
:math:`a_1` is a focal scale (``f = a_1 * f_pixels``), ``k1 = a2/a1``, ``k2 = a3/a1``, ``k3 = a4/a1``
and ``k4 = 0``. OpenCV's form has one more term and keeps the focal length separate; see
``KannalaBrandt.from_paper`` and ``sampling.sample_fisheye_cameras`` for how the paper's sampled
coefficients are read.

**Why not kornia.** kornia >= 0.9 has batched, differentiable ``distort_points_kannala_brandt`` /
``undistort_points_kannala_brandt``, but (1) they take points on the ``z = 1`` plane, which cannot
represent rays at :math:`\theta \ge 90^\circ`, so fields of view beyond 180 degrees are out of reach;
(2) the inverse runs a fixed 10 Gauss-Newton steps with no convergence test and no branch check,
returning the wrong branch unflagged where the polynomial turns over; (3) kornia is a dev-only
dependency of this project. The polynomial itself is four lines, so it is written here in terms of
:math:`\theta` directly, and the tests check it against both OpenCV and kornia.

**Validity.** Every camera has ``max_theta``, the largest ray angle it covers. The polynomial must be
strictly increasing on ``[0, max_theta]`` (construction raises ``ValueError`` otherwise), so the
inverse is unique there: a safeguarded Newton iteration (Newton steps, bisection when a step leaves
the bracket) with a convergence test. Rays beyond ``max_theta``, and pixels beyond the image circle
of radius :math:`\theta_d(\theta_{max})`, come back ``valid=False``.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import torch

from tokenadapt.fisheye._checks import Scalar, as_param
from tokenadapt.fisheye.camera import Camera

_NEWTON_MAX_ITER = 60
_TABLE_SIZE = 1024


def turning_angle(k1: Scalar, k2: Scalar, k3: Scalar, k4: Scalar) -> torch.Tensor:
    r"""The smallest angle :math:`\theta > 0` (radians) where :math:`d\theta_d/d\theta = 0`; ``inf`` if none.

    Shapes broadcast; the result is float64 on the CPU. :math:`\theta_d` is strictly increasing on
    ``[0, turning_angle)``.

    >>> float(turning_angle(-1 / 3, 0.0, 0.0, 0.0))  # 1 - theta^2 = 0
    1.0
    >>> turning_angle(0.0, 0.0, 0.0, 0.0)
    tensor(inf, dtype=torch.float64)
    """
    def as_np(c: Scalar) -> np.ndarray:
        return np.asarray(c.detach().cpu().double() if isinstance(c, torch.Tensor) else c, dtype=np.float64)

    k = np.stack(np.broadcast_arrays(*[as_np(c) for c in (k1, k2, k3, k4)]), -1)  # (..., 4)
    # d theta_d / d theta = 1 + 3 k1 s + 5 k2 s^2 + 7 k3 s^3 + 9 k4 s^4 with s = theta^2. In t = 1/s
    # this is the monic t^4 + 3 k1 t^3 + 5 k2 t^2 + 7 k3 t + 9 k4, whose companion matrix is always
    # defined (k4 = 0 only adds the root t = 0, i.e. s = inf). The smallest s is the largest t.
    comp = np.zeros(k.shape[:-1] + (4, 4))
    comp[..., 0, :] = -k * np.array([3.0, 5.0, 7.0, 9.0])
    comp[..., 1, 0] = comp[..., 2, 1] = comp[..., 3, 2] = 1.0
    t = np.linalg.eigvals(comp)
    # A near-real pair counts as a root: the derivative then touches 0, which is flagged, not missed.
    real = np.abs(t.imag) <= 1e-9 * np.maximum(1.0, np.abs(t))
    t_max = np.where(real & (t.real > 0), t.real, 0.0).max(-1)
    with np.errstate(divide="ignore"):
        theta = np.where(t_max > 0, 1.0 / np.sqrt(t_max), np.inf)
    return torch.from_numpy(np.asarray(theta, dtype=np.float64))


class KannalaBrandt(Camera):
    """Kannala-Brandt fisheye camera (OpenCV ``cv2.fisheye`` convention); fields of view up to 360 degrees.

    Args:
        fx, fy: focal lengths in pixels, ``()`` or ``(B,)``.
        cx, cy: principal point in pixels (OpenCV pixel-centre convention).
        k1, k2, k3, k4: distortion coefficients multiplying ``theta^2 .. theta^8``.
        width, height: image size in pixels, shared by the batch.
        max_theta: the largest ray angle (radians, at most pi) the camera must cover. ``None``: as far as
            the polynomial keeps increasing, capped at pi, so no coefficients are rejected; pixels past
            the resulting image circle are invalid. Given explicitly, the polynomial must increase up to
            it or construction raises ``ValueError``; rays beyond it are invalid.

    >>> cam = KannalaBrandt.equidistant(180.0, 518, 518)
    >>> pixels, valid = cam.project(torch.tensor([1.0, 0.0, 0.0]))  # 90 degrees off-axis
    >>> pixels, bool(valid)
    (tensor([517.5000, 258.5000]), True)
    >>> rays, valid = cam.unproject(torch.tensor([258.5, 258.5]))
    >>> rays
    tensor([0., 0., 1.])
    """

    param_names = ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4", "max_theta")
    radial = True

    def __init__(self, fx: Scalar, fy: Scalar, cx: Scalar, cy: Scalar, k1: Scalar, k2: Scalar,
                 k3: Scalar, k4: Scalar, width: int, height: int, max_theta: Scalar | None = None) -> None:
        ks = [as_param(k, n) for k, n in zip((k1, k2, k3, k4), ("k1", "k2", "k3", "k4"))]
        turn = turning_angle(*ks)  # float64, CPU
        if max_theta is None:
            given = [v for v in (fx, fy, cx, cy, k1, k2, k3, k4) if isinstance(v, torch.Tensor)]
            dtypes = [v.dtype for v in given if v.is_floating_point()]
            dtype = functools.reduce(torch.promote_types, dtypes) if dtypes else torch.get_default_dtype()
            max_theta = torch.clamp(turn * (1 - 1e-4), max=math.pi).to(dtype=dtype)
        else:
            mt = as_param(max_theta, "max_theta").detach().double().cpu()
            if not bool(((mt > 0) & (mt <= math.pi * (1 + 1e-6))).all()):
                raise ValueError(f"max_theta={mt.tolist()} rad; expected angles in (0, pi]")
            bad = mt > turn * (1 + 1e-6)
            bad = torch.broadcast_to(bad, torch.broadcast_shapes(mt.shape, turn.shape))
            if bool(bad.any()):
                i = tuple(int(j) for j in bad.nonzero()[0])
                pick = [torch.broadcast_to(k.detach().cpu(), bad.shape)[i].item() for k in ks]
                t_i = torch.broadcast_to(turn, bad.shape)[i].item()
                m_i = torch.broadcast_to(mt, bad.shape)[i].item()
                where = f" (batch index {i[0]})" if i else ""
                raise ValueError(
                    f"Kannala-Brandt coefficients k1={pick[0]:.6g}, k2={pick[1]:.6g}, k3={pick[2]:.6g}, "
                    f"k4={pick[3]:.6g}{where} stop increasing at theta={math.degrees(t_i):.4g} deg, "
                    f"before max_theta={math.degrees(m_i):.4g} deg that the camera must cover; use "
                    f"coefficients closer to 0, or a max_theta below the turning angle")
        self._init_params(dict(fx=fx, fy=fy, cx=cx, cy=cy, k1=k1, k2=k2, k3=k3, k4=k4,
                               max_theta=max_theta), width, height)

    @classmethod
    def equidistant(cls, fov_deg: float, width: int, height: int, *,
                    max_theta: Scalar | None = None) -> KannalaBrandt:
        """Equidistant fisheye (all ``k = 0``), square pixels, centred, ``fov_deg`` spanning the image width."""
        if not 0.0 < fov_deg <= 360.0:
            raise ValueError(f"fov_deg={fov_deg!r}; expected a field of view in (0, 360] degrees")
        f = (width / 2.0) / (math.radians(fov_deg) / 2.0)
        return cls(f, f, (width - 1) / 2.0, (height - 1) / 2.0, 0.0, 0.0, 0.0, 0.0, width, height,
                   max_theta=max_theta)

    @classmethod
    def from_paper(cls, a1: Scalar, a2: Scalar, a3: Scalar, a4: Scalar, f: Scalar, cx: Scalar, cy: Scalar,
                   width: int, height: int, max_theta: Scalar | None = None) -> KannalaBrandt:
        r"""From the paper's :math:`r(\theta) = a_1\theta + a_2\theta^3 + a_3\theta^5 + a_4\theta^7` (times ``f`` pixels).

        ``a1`` must be positive (it scales the focal length); ``k = (a2, a3, a4, 0) / a1``.

        >>> cam = KannalaBrandt.from_paper(2.0, -0.2, 0.0, 0.0, 100.0, 50.0, 50.0, 101, 101)
        >>> float(cam.fx), float(cam.k1)
        (200.0, -0.1)
        """
        a1 = as_param(a1, "a1")
        if not bool((a1 > 0).all()):
            raise ValueError(f"a1={a1.tolist()}; the paper's first coefficient scales the focal length and "
                             f"must be > 0 (a negative r(theta) mirrors the image through the centre)")
        fa = as_param(f, "f") * a1
        return cls(fa, fa, cx, cy, a2 / a1, a3 / a1, a4 / a1, torch.zeros_like(a1), width, height,
                   max_theta=max_theta)

    def _poly(self, theta: torch.Tensor, p: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """``theta_d / theta`` and ``d theta_d / d theta``, both by Horner in ``theta^2``."""
        s = theta * theta
        ratio = 1 + s * (p["k1"] + s * (p["k2"] + s * (p["k3"] + s * p["k4"])))
        slope = 1 + s * (3 * p["k1"] + s * (5 * p["k2"] + s * (7 * p["k3"] + s * 9 * p["k4"])))
        return ratio, slope

    def image_radius(self) -> torch.Tensor:
        """``theta_d(max_theta)``: the image circle's radius in normalized units (times ``fx`` for pixels)."""
        mt = self._params["max_theta"]
        return mt * self._poly(mt, self._params)[0]

    def project(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Points ``(..., 3)`` (any ``z``, also behind the camera) to pixels ``(..., 2)``.

        ``valid`` where the point is not the origin, its angle is at most ``max_theta``, and it is not on
        the backward axis (whose azimuth is undefined).
        """
        points, p, out = self._inputs(points, 3, "points")
        x, y, z = points.unbind(-1)
        r2 = x * x + y * y
        r = torch.sqrt(torch.where(r2 > 0, r2, torch.ones_like(r2)))
        theta = torch.atan2(torch.where(r2 > 0, r, torch.zeros_like(r)), z)
        # theta / r, with the series atan(q)/q = 1 - q^2/3 + O(q^4) near the forward axis so the value
        # and its gradient stay finite at r = 0.
        z_safe = torch.where(z > 0, z, torch.ones_like(z))
        q2 = r2 / (z_safe * z_safe)
        near_axis = (z > 0) & (q2 < 1e-6)
        theta_over_r = torch.where(near_axis, (1 - q2 / 3) / z_safe, theta / r)
        ratio, _ = self._poly(theta, p)
        scale = ratio * theta_over_r
        u = p["fx"] * scale * x + p["cx"]
        v = p["fy"] * scale * y + p["cy"]
        tol = 16 * torch.finfo(out).eps  # the parameters' precision, not the working dtype's
        valid = (theta <= p["max_theta"] * (1 + tol)) & ((r2 > 0) | (z > 0))
        return torch.stack([u, v], -1).to(out), valid

    def unproject(self, pixels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Pixels ``(..., 2)`` to unit rays ``(..., 3)``; rays may point backwards (``z < 0``) past 90 degrees.

        ``valid`` where the pixel is inside the image circle (``theta_d <= theta_d(max_theta)``) and the
        Newton iteration converged. Gradients flow to the pixels and the parameters (implicit function
        theorem: one differentiable Newton step at the solution).
        """
        pixels, p, out = self._inputs(pixels, 2, "pixels")
        mx = (pixels[..., 0] - p["cx"]) / p["fx"]
        my = (pixels[..., 1] - p["cy"]) / p["fy"]
        rho2 = mx * mx + my * my
        rho = torch.sqrt(torch.where(rho2 > 0, rho2, torch.ones_like(rho2)))
        rho = torch.where(rho2 > 0, rho, torch.zeros_like(rho))
        max_theta = p["max_theta"].expand_as(rho)
        rho_max = max_theta * self._poly(max_theta, p)[0]
        tol = 16 * torch.finfo(out).eps  # the parameters' precision, not the working dtype's
        inside = rho <= rho_max * (1 + tol)
        theta0, converged = self._solve(rho.detach(), inside, max_theta.detach(),
                                        {n: t.detach() for n, t in p.items()})
        # One Newton step with gradients: exact first-order derivatives at the converged root.
        ratio, slope = self._poly(theta0, p)
        theta = theta0 - (theta0 * ratio - rho) / slope
        ratio, _ = self._poly(theta, p)
        # (x, y) = sin(theta) * m / rho and rho = theta * ratio, so no division by rho is needed.
        xy_scale = torch.sinc(theta / math.pi) / ratio
        rays = torch.stack([xy_scale * mx, xy_scale * my, torch.cos(theta)], -1)
        return rays.to(out), inside & converged

    def _solve(self, rho: torch.Tensor, inside: torch.Tensor, max_theta: torch.Tensor,
               p: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """Solve ``theta * ratio(theta) = rho`` on ``[0, max_theta]`` by Newton steps kept in a bracket.

        The first guess interpolates a per-camera table of the polynomial, so 2-3 steps reach the
        tolerance on a whole image (from ``theta = rho`` it takes ~7).
        """
        with torch.no_grad():
            target = torch.minimum(rho, max_theta * self._poly(max_theta, p)[0])
            theta = self._table_guess(target)
            lo, hi = torch.zeros_like(rho), max_theta.clone()
            tol = 8 * torch.finfo(rho.dtype).eps * (1 + rho)
            converged = torch.zeros_like(inside)
            for _ in range(_NEWTON_MAX_ITER):
                ratio, slope = self._poly(theta, p)
                f = theta * ratio - target
                converged = f.abs() <= tol
                if bool((converged | ~inside).all()):
                    break
                lo = torch.where(f < 0, theta, lo)
                hi = torch.where(f > 0, theta, hi)
                step = theta - f / slope
                out = ~((step > lo) & (step < hi))  # also catches NaN from slope = 0
                theta = torch.where(converged, theta, torch.where(out, (lo + hi) / 2, step))
        return theta, converged

    def _table_guess(self, rho: torch.Tensor) -> torch.Tensor:
        """Linear interpolation of the inverse from 1024 samples of ``theta_d`` on ``[0, max_theta]``."""
        b = self.batch_shape
        params = {n: t.to(rho.dtype)[..., None] for n, t in self._params.items()}  # (B?, 1)
        thetas = torch.linspace(0, 1, _TABLE_SIZE, dtype=rho.dtype, device=rho.device) * params["max_theta"]
        rhos = thetas * self._poly(thetas, params)[0]  # (B?, K), increasing
        flat = rho.reshape(b + (-1,)).contiguous()
        i = torch.searchsorted(rhos, flat).clamp(1, _TABLE_SIZE - 1)
        r0, r1 = rhos.gather(-1, i - 1), rhos.gather(-1, i)
        t0, t1 = thetas.expand_as(rhos).gather(-1, i - 1), thetas.expand_as(rhos).gather(-1, i)
        w = ((flat - r0) / (r1 - r0)).clamp(0, 1)
        return (t0 + w * (t1 - t0)).reshape(rho.shape)
