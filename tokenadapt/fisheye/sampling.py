r"""Random Kannala-Brandt cameras for synthesizing fisheye training inputs (paper Sec. 3.2, supplement).

**How the paper's coefficients are read.** The supplement draws "four distortion parameters within
``[-1.0, -0.01]``" for Eq. 1, :math:`r(\theta) = k_1\theta + k_2\theta^3 + k_3\theta^5 + k_4\theta^7`.
Taken literally every radius would be negative: :math:`r < 0` for all :math:`\theta > 0`, a point
reflection of the image, and :math:`|r|` would grow faster than :math:`\theta` (pincushion, the
opposite of a fisheye). The reading that gives fisheye images, and the one the common synthesis code
(OpenCV ``cv2.fisheye``, which the paper's pipeline follows) uses, is that the four numbers are the
OpenCV distortion coefficients: :math:`\theta_d = \theta(1 + k_1\theta^2 + k_2\theta^4 + k_3\theta^6
+ k_4\theta^8)`. Negative ``k`` compress the periphery beyond equidistant (barrel), more for larger
``|k|``, and the leading :math:`\theta` is the paper's first term with its scale moved into the
focal length, which is chosen separately (``fit``). Such a polynomial is increasing only up to
some angle (e.g. :math:`1/\sqrt{3}` rad = 33 deg for ``k1 = -1`` alone), so draws are repeated until
it increases over the source's whole field of view (its corner angle); otherwise the synthetic
image would fold over itself and ``T`` would have no inverse.

**Focal length.** The fisheye has square pixels, a centred principal point and the source's size
unless told otherwise. ``fit="fill"``: the smallest focal length at which every fisheye pixel maps
inside the source image (no empty border, the source corners are cropped); ``fit="fit"``: the
largest at which the whole source image lands inside the fisheye frame (empty border, nothing lost).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, Literal

import torch

from tokenadapt.fisheye._checks import check_choice
from tokenadapt.fisheye.kannala_brandt import KannalaBrandt, turning_angle
from tokenadapt.fisheye.pinhole import Pinhole

_AZIMUTHS = 4096


def _edge_limit(cos: torch.Tensor, sin: torch.Tensor, lo_x: float, hi_x: float, lo_y: float,
                hi_y: float) -> torch.Tensor:
    """Largest ``t`` with ``t * (cos, sin)`` inside the box ``[lo_x, hi_x] x [lo_y, hi_y]`` (lo < 0 < hi)."""
    inf = torch.full_like(cos, math.inf)
    tx = torch.where(cos > 0, hi_x / cos.clamp_min(1e-300), torch.where(cos < 0, lo_x / cos.clamp_max(-1e-300), inf))
    ty = torch.where(sin > 0, hi_y / sin.clamp_min(1e-300), torch.where(sin < 0, lo_y / sin.clamp_max(-1e-300), inf))
    return torch.minimum(tx, ty)


def _focal(k: torch.Tensor, source: Pinhole, width: int, height: int, fit: str) -> torch.Tensor:
    """Focal length ``(n,)`` meeting ``fit`` for coefficients ``k`` ``(n, 4)``, float64."""
    s = {n: float(v) for n, v in source.params().items()}
    cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
    # Azimuths: a dense ring plus the exact directions of both frames' corners, where the extremes sit.
    phi = torch.linspace(-math.pi, math.pi, _AZIMUTHS, dtype=torch.float64)
    corners = [(-0.5 - cx, -0.5 - cy), (width - 0.5 - cx, height - 0.5 - cy)]
    src_corners = [((-0.5 - s["cx"]) / s["fx"], (-0.5 - s["cy"]) / s["fy"]),
                   ((source.width - 0.5 - s["cx"]) / s["fx"], (source.height - 0.5 - s["cy"]) / s["fy"])]
    extra = [math.atan2(b, a) for pts in (corners, src_corners)
             for a in (pts[0][0], pts[1][0]) for b in (pts[0][1], pts[1][1])]
    phi = torch.cat([phi, torch.tensor(extra, dtype=torch.float64)])
    cos, sin = torch.cos(phi), torch.sin(phi)
    # Source: a ray at azimuth phi and angle theta lands at tan(theta) * (fx cos, fy sin) from c.
    t_src = _edge_limit(s["fx"] * cos, s["fy"] * sin, -0.5 - s["cx"], source.width - 0.5 - s["cx"],
                        -0.5 - s["cy"], source.height - 0.5 - s["cy"])
    theta = torch.atan(t_src)  # (P,)
    r_dst = _edge_limit(cos, sin, -0.5 - cx, width - 0.5 - cx, -0.5 - cy, height - 0.5 - cy)  # (P,) pixels
    s2 = theta * theta
    k1, k2, k3, k4 = (k[:, i:i + 1] for i in range(4))
    theta_d = theta * (1 + s2 * (k1 + s2 * (k2 + s2 * (k3 + s2 * k4))))  # (n, P)
    ratio = r_dst / theta_d
    # fill: every frame pixel reads inside the source; fit: every source pixel lands in the frame.
    return ratio.amax(-1) * (1 + 1e-9) if fit == "fill" else ratio.amin(-1) * (1 - 1e-9)


def sample_fisheye_cameras(
    n: int,
    source: Pinhole,
    generator: torch.Generator | None = None,
    *,
    kind: Literal["paper", "fov"] = "paper",
    coeff_range: tuple[float, float] = (-1.0, -0.01),
    fov_range: tuple[float, float] = (120.0, 200.0),
    fit: Literal["fill", "fit"] = "fill",
    jitter: float = 0.05,
    width: int | None = None,
    height: int | None = None,
    candidates: int = 4096,
    max_rounds: int = 200,
) -> KannalaBrandt:
    """Draw ``n`` Kannala-Brandt cameras, batched ``(n,)``, reproducibly from ``generator``.

    Args:
        n: number of cameras.
        source: the unbatched perspective camera the fisheye images are synthesized from.
        generator: a ``torch.Generator`` (CPU) for reproducible draws; ``None`` uses the global RNG.
        kind: ``"paper"``: ``k1..k4`` uniform in ``coeff_range`` (the supplement's ``[-1.0, -0.01]``,
            read as OpenCV coefficients, see the module docstring), redrawn until the polynomial
            increases over the source's field of view; focal length from ``fit``. ``"fov"``: a
            horizontal field of view uniform in ``fov_range`` degrees (up to 360; beyond the source's
            own the fisheye frame has an empty border), with near-equidistant coefficients: each term
            ``k_i * theta^(2i)`` uniform in ``[-jitter, jitter]`` at the half field of view, redrawn
            until monotonic there. ``fit`` does not apply to ``"fov"``.
        coeff_range: ``(low, high)`` for ``kind="paper"``.
        fov_range: ``(low, high)`` degrees for ``kind="fov"``.
        fit: ``"fill"``: every fisheye pixel maps inside the source; ``"fit"``: the whole source is
            inside the fisheye frame.
        jitter: size of the departure from equidistant for ``kind="fov"``.
        width, height: fisheye image size; default the source's.
        candidates: coefficient sets drawn per rejection round.
        max_rounds: rounds before giving up with ``ValueError``.

    Returns:
        A ``KannalaBrandt`` with parameters of shape ``(n,)`` in the source's dtype and device, and
        ``max_theta`` the source's corner angle (``"paper"``) or, for ``"fov"``, the default: as far as the
        polynomial increases (at least the half field of view), capped at 180 degrees.

    >>> src = Pinhole.from_fov(60.0, 64, 48)
    >>> cams = sample_fisheye_cameras(3, src, torch.Generator().manual_seed(0))
    >>> cams.batch_shape, bool((cams.k1 <= -0.01).all() & (cams.k1 >= -1.0).all())
    ((3,), True)
    """
    if isinstance(n, bool) or not isinstance(n, int) or n <= 0:
        raise ValueError(f"n={n!r}; expected a positive int number of cameras")
    if not isinstance(source, Pinhole) or source.batch_shape:
        raise TypeError(f"source={source!r}; expected one unbatched Pinhole camera")
    check_choice(kind, "kind", ("paper", "fov"))
    check_choice(fit, "fit", ("fill", "fit"))
    width = source.width if width is None else width
    height = source.height if height is None else height
    if kind == "paper":
        draw, limit = _paper_draw(source, generator, coeff_range, candidates)
    else:
        draw, limit = _fov_draw(generator, fov_range, jitter, candidates)
    k = _keep_monotonic(draw, limit, n, max_rounds, lambda total, drawn: (
        f"only {total} of {drawn} drawn coefficient sets keep the polynomial increasing up to "
        f"the required angle (kind={kind!r}, coeff_range={coeff_range!r}, source corner angle "
        f"{math.degrees(float(source.max_angle())):.4g} deg); narrow coeff_range towards 0, use a "
        f"narrower source, or kind='fov'"))
    cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
    if kind == "paper":
        f = _focal(k, source, width, height, fit)
        max_theta: torch.Tensor | None = torch.full((n,), float(source.max_angle()), dtype=torch.float64)
    else:
        half = k[:, 4]
        max_theta = None
        s2 = half * half
        k1, k2, k3, k4 = k[:, :4].T
        f = (width / 2.0) / (half * (1 + s2 * (k1 + s2 * (k2 + s2 * (k3 + s2 * k4)))))
    like = dict(dtype=source.dtype, device=source.device)
    ones = torch.ones(n, **like)
    return KannalaBrandt(f.to(**like), f.to(**like), cx * ones, cy * ones, *(k[:, i].to(**like) for i in range(4)),
                         width=width, height=height,
                         max_theta=None if max_theta is None else max_theta.clamp(max=math.pi).to(**like))


Draw = Callable[[], torch.Tensor]
_F64: dict[str, Any] = dict(dtype=torch.float64, device="cpu")


def _paper_draw(source: Pinhole, generator: torch.Generator | None, coeff_range: tuple[float, float],
                candidates: int) -> tuple[Draw, Callable[[torch.Tensor], torch.Tensor]]:
    """``k1..k4`` uniform in `coeff_range` ``(candidates, 4)``; each must increase up to the source's corner angle."""
    lo, hi = coeff_range
    if not lo <= hi:
        raise ValueError(f"coeff_range={coeff_range!r}; expected (low, high) with low <= high")
    need = torch.full((candidates,), float(source.max_angle()), **_F64)

    def draw() -> torch.Tensor:
        return lo + (hi - lo) * torch.rand(candidates, 4, generator=generator, **_F64)

    return draw, lambda cand: need


def _fov_draw(generator: torch.Generator | None, fov_range: tuple[float, float], jitter: float,
              candidates: int) -> tuple[Draw, Callable[[torch.Tensor], torch.Tensor]]:
    """Near-equidistant ``k1..k4`` and the half FOV ``(candidates, 5)``; each must increase up to its half FOV."""
    lo, hi = fov_range
    if not 0.0 < lo <= hi <= 360.0:
        raise ValueError(f"fov_range={fov_range!r}; expected degrees with 0 < low <= high <= 360")

    def draw() -> torch.Tensor:
        half = torch.deg2rad(lo + (hi - lo) * torch.rand(candidates, 1, generator=generator, **_F64)) / 2
        u = 2 * torch.rand(candidates, 4, generator=generator, **_F64) - 1
        powers = torch.arange(1, 5, **_F64) * 2
        return torch.cat([jitter * u / half ** powers, half], 1)

    return draw, lambda cand: cand[:, 4]


def _keep_monotonic(draw: Draw, limit: Callable[[torch.Tensor], torch.Tensor], n: int, max_rounds: int,
                    failure: Callable[[int, int], str]) -> torch.Tensor:
    """The rejection loop both samplers share: the first `n` drawn rows whose polynomial increases up to `limit`."""
    kept: list[torch.Tensor] = []
    total, drawn = 0, 0
    for _ in range(max_rounds):
        cand = draw()
        drawn += cand.shape[0]
        # Strictly below the turning angle, with a margin so Newton never meets a zero slope.
        ok = turning_angle(*cand[:, :4].T) > limit(cand) * (1 + 1e-3)
        kept.append(cand[ok])
        total += int(ok.sum())
        if total >= n:
            return torch.cat(kept)[:n]
    raise ValueError(failure(total, drawn))
