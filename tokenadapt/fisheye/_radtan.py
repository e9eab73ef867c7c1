r"""Radial-tangential (Brown-Conrady) distortion of a normalized plane, and its iterative inverse.

One owner for the distortion that OpenCV's ``cv2.projectPoints`` applies after the pinhole division
and ``cv2.omnidir`` (the MEI model) after the unified projection:

.. math::
    s = m_x^2 + m_y^2, \qquad R = 1 + k_1 s + k_2 s^2 + k_3 s^3,

    d_x = R m_x + 2 p_1 m_x m_y + p_2 (s + 2 m_x^2), \qquad d_y = R m_y + p_1 (s + 2 m_y^2) + 2 p_2 m_x m_y.

**Validity.** The radial part maps radius :math:`r` to :math:`r R(r^2)`, which increases until its
derivative :math:`1 + 3 k_1 s + 5 k_2 s^2 + 7 k_3 s^3` first vanishes, at ``turning_s``. Past it the
map folds over and the inverse is not unique, so points with :math:`s` beyond it (or beyond a
model's own limit ``s_max``), and points where the Jacobian determinant is not positive (tangential
terms fold the plane there), are invalid.

**Inverse.** A safeguarded Newton solve of the radial part alone (Newton steps kept in a bracket,
bisection when a step leaves it) gives the start; 2-D Newton steps with the exact Jacobian then add
the tangential terms, with a convergence test on the residual. One last differentiable step at the
solution carries first-order gradients to the pixels and the coefficients (implicit function theorem).
"""

from __future__ import annotations

import torch

_MAX_ITER = 60
_DOUBLINGS = 64


def turning_s(k1: torch.Tensor, k2: torch.Tensor, k3: torch.Tensor) -> torch.Tensor:
    r"""The smallest :math:`s = r^2 > 0` where :math:`d(r R(r^2))/dr = 0`; ``inf`` if none. Shapes broadcast.

    In :math:`t = 1/s` the derivative is the monic cubic :math:`t^3 + 3 k_1 t^2 + 5 k_2 t + 7 k_3`, whose
    companion matrix is always defined; the smallest ``s`` is the largest positive real ``t``.

    >>> k1, zero = torch.tensor(-1 / 3, dtype=torch.float64), torch.tensor(0.0)
    >>> round(float(turning_s(k1, zero, zero)), 12)  # 1 + 3 k1 s = 1 - s = 0
    1.0
    >>> turning_s(zero, zero, zero)
    tensor(inf, dtype=torch.float64)
    """
    k = torch.stack(torch.broadcast_tensors(k1, k2, k3), -1).detach().to(torch.float64).cpu()
    comp = torch.zeros(k.shape[:-1] + (3, 3), dtype=torch.float64)
    comp[..., 0, :] = -k * torch.tensor([3.0, 5.0, 7.0], dtype=torch.float64)
    comp[..., 1, 0] = comp[..., 2, 1] = 1.0
    t = torch.linalg.eigvals(comp)
    real = t.imag.abs() <= 1e-9 * t.abs().clamp_min(1.0)  # a touching double root counts
    t_max = torch.where(real & (t.real > 0), t.real, torch.zeros_like(t.real)).amax(-1)
    s = torch.where(t_max > 0, 1.0 / t_max.clamp_min(1e-300), torch.full_like(t_max, float("inf")))
    return s.to(device=k1.device)


def distort(mx: torch.Tensor, my: torch.Tensor, c: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """Undistorted ``(mx, my)`` (same shape) to distorted coordinates; ``c`` holds ``k1, k2, k3, p1, p2``."""
    s = mx * mx + my * my
    radial = 1 + s * (c["k1"] + s * (c["k2"] + s * c["k3"]))
    dx = radial * mx + 2 * c["p1"] * mx * my + c["p2"] * (s + 2 * mx * mx)
    dy = radial * my + c["p1"] * (s + 2 * my * my) + 2 * c["p2"] * mx * my
    return dx, dy


def jacobian(mx: torch.Tensor, my: torch.Tensor, c: dict[str, torch.Tensor]
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The entries ``(dxx, dxy, dyx, dyy)`` of ``d(dx, dy) / d(mx, my)``."""
    s = mx * mx + my * my
    radial = 1 + s * (c["k1"] + s * (c["k2"] + s * c["k3"]))
    dradial = c["k1"] + s * (2 * c["k2"] + s * 3 * c["k3"])  # dR/ds; ds/dm = 2 m
    dxx = radial + 2 * mx * mx * dradial + 2 * c["p1"] * my + 6 * c["p2"] * mx
    dyy = radial + 2 * my * my * dradial + 6 * c["p1"] * my + 2 * c["p2"] * mx
    cross = 2 * mx * my * dradial
    dxy = cross + 2 * c["p1"] * mx + 2 * c["p2"] * my
    dyx = cross + 2 * c["p1"] * mx + 2 * c["p2"] * my
    return dxx, dxy, dyx, dyy


def forward_valid(mx: torch.Tensor, my: torch.Tensor, c: dict[str, torch.Tensor], s_max: torch.Tensor
                  ) -> torch.Tensor:
    """``(...)`` bool: ``(mx, my)`` lies where the distortion is one-to-one (see the module docstring)."""
    s = mx * mx + my * my
    dxx, dxy, dyx, dyy = jacobian(mx, my, c)
    return (s <= s_max) & (dxx * dyy - dxy * dyx > 0)


def undistort(dx: torch.Tensor, dy: torch.Tensor, c: dict[str, torch.Tensor], s_max: torch.Tensor
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Distorted ``(dx, dy)`` to undistorted ``(mx, my)`` with ``s <= s_max``, and ``ok`` where solved.

    ``s_max`` (broadcasting) is the model's limit on ``s``, at most ``turning_s``; it may be ``inf``.
    ``ok`` is False where no undistorted point with ``s <= s_max`` exists, the iteration did not
    converge, or the solution fails ``forward_valid``.
    """
    with torch.no_grad():
        cd = {n: t.detach() for n, t in c.items()}
        mx0, my0, converged = _solve(dx.detach(), dy.detach(), cd, s_max)
    # One Newton step with gradients: exact first-order derivatives at the converged solution.
    fx, fy = distort(mx0, my0, c)
    rx, ry = fx - dx, fy - dy
    dxx, dxy, dyx, dyy = jacobian(mx0, my0, c)
    det = dxx * dyy - dxy * dyx
    safe = torch.where(det > 0, det, torch.ones_like(det))
    mx = mx0 - (dyy * rx - dxy * ry) / safe
    my = my0 - (dxx * ry - dyx * rx) / safe
    ok = converged & forward_valid(mx0, my0, cd, s_max)
    return mx, my, ok


def _radial_poly(r: torch.Tensor, c: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    s = r * r
    value = r * (1 + s * (c["k1"] + s * (c["k2"] + s * c["k3"])))
    slope = 1 + s * (3 * c["k1"] + s * (5 * c["k2"] + s * 7 * c["k3"]))
    return value, slope


def _solve(dx: torch.Tensor, dy: torch.Tensor, c: dict[str, torch.Tensor], s_max: torch.Tensor
           ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    rho = torch.sqrt(dx * dx + dy * dy)
    tol = 8 * torch.finfo(rho.dtype).eps * (1 + rho)
    # Radial bracket [0, hi]: the model's limit where finite, else doubled until it encloses rho.
    s_cap = torch.minimum(s_max.to(rho), turning_s(c["k1"], c["k2"], c["k3"]).to(rho))
    hi = torch.sqrt(torch.where(torch.isfinite(s_cap), s_cap, torch.zeros_like(s_cap))).expand_as(rho).clone()
    unbounded = ~torch.isfinite(s_cap).expand_as(rho)
    hi = torch.where(unbounded, torch.maximum(rho, torch.ones_like(rho)), hi)
    for _ in range(_DOUBLINGS):
        short = unbounded & (_radial_poly(hi, c)[0] < rho)
        if not bool(short.any()):
            break
        hi = torch.where(short, 2 * hi, hi)
    inside = rho <= _radial_poly(hi, c)[0] * (1 + tol)
    target = torch.minimum(rho, _radial_poly(hi, c)[0])
    lo, r = torch.zeros_like(rho), torch.minimum(target, hi)
    for _ in range(_MAX_ITER):
        value, slope = _radial_poly(r, c)
        f = value - target
        done = f.abs() <= tol
        if bool((done | ~inside).all()):
            break
        lo, hi = torch.where(f < 0, r, lo), torch.where(f > 0, r, hi)
        step = r - f / slope
        out = ~((step > lo) & (step < hi))  # also catches NaN from slope = 0
        r = torch.where(done, r, torch.where(out, (lo + hi) / 2, step))
    scale = torch.where(rho > 0, r / torch.where(rho > 0, rho, torch.ones_like(rho)), torch.ones_like(rho))
    mx, my = dx * scale, dy * scale
    converged = torch.zeros_like(inside)
    for _ in range(_MAX_ITER):  # 2-D Newton for the tangential terms (2-3 steps; none without them)
        fx, fy = distort(mx, my, c)
        rx, ry = fx - dx, fy - dy
        converged = torch.maximum(rx.abs(), ry.abs()) <= tol
        if bool((converged | ~inside).all()):
            break
        dxx, dxy, dyx, dyy = jacobian(mx, my, c)
        det = dxx * dyy - dxy * dyx
        safe = torch.where(det != 0, det, torch.ones_like(det))
        mx = torch.where(converged, mx, mx - (dyy * rx - dxy * ry) / safe)
        my = torch.where(converged, my, my - (dxx * ry - dyx * rx) / safe)
    return mx, my, converged & inside
