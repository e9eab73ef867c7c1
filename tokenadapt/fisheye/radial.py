r"""Warp grids for radially symmetric camera pairs from a 1-D table: one inversion per camera, not per pixel.

Every camera here (``radial = True``) maps a ray at angle :math:`\theta` off the axis to normalized
coordinates :math:`m = ((u - c_x) / f_x, (v - c_y) / f_y)` of radius :math:`\rho(\theta)` along the
ray's azimuth. So a warp from ``dst``'s pixels to ``src``'s keeps the azimuth and scales the radius:

.. math::
    m_{src} = m_{dst} \, R(s), \qquad s = |m_{dst}|^2, \qquad
    R(s) = \rho_{src}(\theta_{dst}(\sqrt{s})) / \sqrt{s},

and :math:`R` is a smooth function of :math:`s` (both radii are odd in :math:`\theta`). It is evaluated
exactly, through the cameras' own float64 ``unproject`` / ``project`` (Kannala-Brandt's Newton solve
included), at ``N + 2`` nodes and ``N`` midpoints per camera, and read per pixel from a cubic through
four neighbouring nodes. The midpoints measure each interval's error: where it exceeds a fraction of
a pixel (near a Kannala-Brandt turning angle, where a model's validity ends, at a node whose value is
not finite), the pixels in that interval are computed exactly instead. Intervals past the point where
a model stops being valid, or past the source image's corner radius, are invalid as a whole: both
limits are monotone in :math:`s`.

Per-pixel work is further cut by symmetry: :math:`R` depends on :math:`(|m_x|, |m_y|)`, so it is read
once per distinct pair (a quarter of the image for a centred principal point) and scattered back.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from tokenadapt.fisheye.camera import Camera, pixel_grid
from tokenadapt.fisheye.kannala_brandt import KannalaBrandt

_NODES = 2048  # intervals per camera; the cubic's error is ~1e-15 of R on smooth stretches
_GRAIN = 32768
_TOL_PX = 1e-8  # an interval whose midpoint is off by more than this (pixels) is computed exactly


def radial_grid(src: Camera, dst: Camera, normalized: bool = False, bounded: bool = True
                ) -> tuple[torch.Tensor, torch.Tensor] | None:
    """Source pixels ``(B?, H, W, 2)`` for every ``dst`` pixel centre and whether each has a ray the
    source images, before the image-bounds check; ``None`` where the fast path does not apply.

    Matches ``src.project(dst.unproject(pixel_grid))`` to ~1e-9 px (see the module docstring); pixels
    without a ray are NaN. With ``normalized`` the coordinates come as ``grid_sample``'s
    (``align_corners=False``), ``(2 p + 1) / size - 1``, from the same single pass per coordinate, and
    the mask is ``None``: the NaNs are the only record (one full-size pass fewer for ``WarpGrid``).
    ``bounded=False`` drops the shortcut that rules out pixels past the source image's corner (for a
    virtual ``src`` whose image size means nothing, as in ``radial_rays``).
    """
    qt = _quarter_ratio(src, dst, bounded)
    if qt is None:
        return None
    b, batch, out_dtype, ps, mx, my, device = qt.b, qt.batch, qt.out_dtype, qt.ps, qt.mx, qt.my, dst.device
    # Back to every pixel: m_src = m_dst * R, then pixels, in the output dtype (R itself is float64-exact).
    # The two coordinates are planes of one (B, 2, H, W) tensor, so every full-size op runs contiguous.
    r = qt.expand(qt.r.to(out_dtype), dst.height)  # (B, H, W)
    cx, cy, fx, fy = ps["cx"], ps["cy"], ps["fx"], ps["fy"]
    if normalized:  # fold (2 p + 1) / size - 1 into the affine map from m_src to pixels
        cx, fx = (2 * cx + 1) / src.width - 1, 2 * fx / src.width
        cy, fy = (2 * cy + 1) / src.height - 1, 2 * fy / src.height
    planes = torch.empty(b, 2, dst.height, dst.width, dtype=out_dtype, device=device)
    torch.addcmul(cx[:, :, None].to(out_dtype), (fx * mx)[:, None, :].to(out_dtype), r, out=planes[:, 0])
    torch.addcmul(cy[:, :, None].to(out_dtype), (fy * my)[:, :, None].to(out_dtype), r, out=planes[:, 1])
    pixels = planes.permute(0, 2, 3, 1)  # (B, H, W, 2)
    if normalized:
        return (pixels, None) if batch else (pixels[0], None)
    ok = ~r.isnan()  # r is finite wherever ok_q is (bad intervals were computed exactly)
    return (pixels, ok) if batch else (pixels[0], ok[0])


class _Quarter(NamedTuple):
    """``R(s)`` per distinct ``(|m_y|, |m_x|)`` of the destination's pixels, and how to spread it to all."""

    r: torch.Tensor  # (B, Uy, Ux) float64, NaN where the pixel has no valid ray
    s: torch.Tensor  # (B, Uy, Ux) float64: |m|^2 of each entry
    iy: torch.Tensor  # (B, H): row of each destination row in the table
    ix: torch.Tensor  # (B, W)
    mx: torch.Tensor  # (B, W) float64: normalized x of each destination column
    my: torch.Tensor  # (B, H)
    ps: dict  # the source's parameters, float64 (B, 1) each
    b: int
    batch: tuple
    out_dtype: torch.dtype

    def expand(self, table: torch.Tensor, height: int) -> torch.Tensor:
        """A ``(B, Uy, Ux)`` table to every pixel, ``(B, H, W)``: two gathers, the first a quarter's size."""
        rows = self.iy[:, :, None].expand(-1, -1, table.shape[-1])
        cols = self.ix[:, None, :].expand(-1, height, -1)
        return table.gather(1, rows).gather(2, cols)


def _quarter_ratio(src: Camera, dst: Camera, bounded: bool) -> _Quarter | None:
    """The table work of ``radial_grid``, up to (not including) the per-pixel expansion."""
    cams = (src, dst)
    if not all(getattr(c, "radial", False) for c in cams):
        return None
    if any(p.requires_grad for c in cams for p in c.params().values()):
        return None  # gradients to the cameras need the differentiable per-pixel path
    out_dtype = torch.promote_types(src.dtype, dst.dtype)
    device = dst.device
    batch = src.batch_shape or dst.batch_shape
    b = batch[0] if batch else 1
    s64, d64 = src.to(dtype=torch.float64), dst.to(dtype=torch.float64)
    ps = {n: t.reshape(-1, 1).expand(b, 1) for n, t in s64.params().items()}  # (B, 1)
    pd = {n: t.reshape(-1, 1).expand(b, 1) for n, t in d64.params().items()}

    # Distinct |m| along each axis of the destination image (pixel centres), and where each pixel reads.
    us = torch.arange(dst.width, dtype=torch.float64, device=device)
    vs = torch.arange(dst.height, dtype=torch.float64, device=device)
    mx, my = (us - pd["cx"]) / pd["fx"], (vs - pd["cy"]) / pd["fy"]  # (B, W), (B, H)
    ax, ix = _distinct_abs(mx)  # (B, Ux), (B, W) indices into it
    ay, iy = _distinct_abs(my)
    s_q = ay[:, :, None] ** 2 + ax[:, None, :] ** 2  # (B, Uy, Ux)

    # The table: R at nodes k * h (k = 0..N+1) and midpoints, exactly, with validity.
    s_top = s_q.flatten(1).amax(1, keepdim=True).clamp_min(1e-300)  # (B, 1)
    h = s_top / _NODES
    k = torch.arange(2 * _NODES + 3, dtype=torch.float64, device=device) / 2  # 0, 0.5, ..., N + 1
    # In slices of at most ~32k entries, torch's grain size: such ops run on one thread, so they never
    # wait on a second one (on a loaded machine that wait costs more than the op).
    step = max(1, _GRAIN // len(k))
    parts = [_exact_ratio(_pick(s64, j, step), _pick(d64, j, step), {n: t[j:j + step] for n, t in ps.items()},
                          {n: t[j:j + step] for n, t in pd.items()}, (k * h[j:j + step]).clamp_min(1e-300),
                          bounded=bounded)
             for j in range(0, b, step)]
    ratio, alive = torch.cat([r for r, _ in parts]), torch.cat([a for _, a in parts])  # (B, 2N+3)
    nodes, mids = ratio[:, 0::2].clone(), ratio[:, 1:-1:2]  # (B, N+2), (B, N+1)
    # R(0) by extrapolation: evaluated directly it would come from a pixel a hair off the principal point,
    # whose offset loses ~1e-8 of its value to rounding.
    nodes[:, 0] = 4 * nodes[:, 1] - 6 * nodes[:, 2] + 4 * nodes[:, 3] - nodes[:, 4]
    alive_n, alive_m = alive[:, 0::2], alive[:, 1:-1:2]
    ghost = 4 * nodes[:, :1] - 6 * nodes[:, 1:2] + 4 * nodes[:, 2:3] - nodes[:, 3:4]  # cubic extrapolation
    a, bb, c, d = torch.cat([ghost, nodes], 1).unfold(1, 4, 1).unbind(-1)  # (B, N) each
    coef = torch.stack([bb, -a / 3 - bb / 2 + c - d / 6, a / 2 - bb + c / 2, (d - a) / 6 + (bb - c) / 2], -1)
    at_mid = ((coef[..., 3] / 2 + coef[..., 2]) / 2 + coef[..., 1]) / 2 + coef[..., 0]  # t = 1/2
    fs = torch.maximum(ps["fx"], ps["fy"])
    err_px = (at_mid - mids[:, :_NODES]).abs() * torch.sqrt(h * (torch.arange(_NODES, device=device) + 0.5)) * fs
    live4 = torch.cat([alive_n[:, :1], alive_n], 1).unfold(1, 4, 1).all(-1) & alive_m[:, :_NODES]
    # Every pixel from a node on is invalid if that node and all after it are (validity is monotone in s;
    # an isolated failure, e.g. Newton not converging, only makes its intervals exact).
    dead = (~alive_n[:, :_NODES + 1]).flip(1).cummin(1).values.flip(1)[:, :_NODES]
    good = live4 & (err_px <= _TOL_PX / 2) & ~dead  # NaN errors are not <= tol: they count as bad

    # Per distinct (|m_y|, |m_x|): interpolate, or compute exactly where the interval is bad. Bad and dead
    # intervals gather at the end of the table, so two thresholds sort out almost every entry.
    q = s_q / h[:, :, None]
    i = q.long().clamp_(0, _NODES - 1)
    t = q.sub_(i)
    flat = i + (torch.arange(b, device=device) * _NODES)[:, None, None]
    c0, c1, c2, c3 = (coef[..., j].reshape(-1).take(flat) for j in range(4))
    r_q = c0.addcmul_(c1.addcmul_(c2.addcmul_(c3, t), t), t)  # Horner in t
    idx = torch.arange(_NODES, device=device)
    first_not_good = torch.where(good, _NODES, idx).amin(1)  # (B,)
    first_dead = torch.where(dead, idx, _NODES).amin(1)
    ok_q = i < first_not_good[:, None, None]
    mixed = (~ok_q & (i < first_dead[:, None, None])).view(-1).nonzero().squeeze(1)  # few entries
    if len(mixed):
        at = flat.view(-1)[mixed]
        is_good = good.reshape(-1)[at]
        ok_q.view(-1)[mixed] = is_good
        bad = mixed[~is_good & ~dead.reshape(-1)[at]]
        if len(bad):
            r_bad, ok_bad = _exact_ratio(s64, d64, ps, pd, s_q.view(b, -1), bad, bounded=bounded)
            r_q.view(-1)[bad], ok_q.view(-1)[bad] = r_bad, ok_bad

    # Invalid entries carry NaN through the gathers, so validity needs no second full-size gather.
    r_q = r_q.masked_fill_(~ok_q, float("nan"))
    return _Quarter(r_q, s_q, iy, ix, mx, my, ps, b, batch, out_dtype)


def radial_rays(camera: Camera) -> tuple[torch.Tensor, torch.Tensor] | None:
    """Unit rays ``(B?, H, W, 3)`` through every pixel centre of a radial camera, and ``(B?, H, W)`` validity,
    from the 1-D table (no per-pixel inverse); ``None`` where the fast path does not apply.

    Within ~1e-8 px / f of ``camera.unproject`` (the table's tolerance). The table is the warp to a
    virtual equidistant camera, whose normalized coordinate is ``theta * m / |m|``: the ray's angle and
    azimuth. Rays of invalid pixels are ``(0, 0, 1)``, finite so that masked arithmetic on them keeps
    finite gradients.
    """
    if not getattr(camera, "radial", False):
        return None
    if any(p.requires_grad for p in camera.params().values()):
        return None  # before reading f off them (a float() of a grad tensor warns); _quarter_ratio would decline too
    # The virtual camera's focal length is the real one's, so the table's tolerance (in its pixels) is the
    # same fraction of a real pixel; float64 through the sines (float32 angles cost ~1e-4 px at 518 px).
    f = max(float(camera.params()[n].max()) for n in ("fx", "fy"))
    unit = KannalaBrandt(f, f, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1, 1, max_theta=math.pi)  # rho = f * theta
    unit = unit.to(dtype=torch.float64, device=camera.device)
    qt = _quarter_ratio(unit, camera, bounded=False)
    if qt is None:
        return None
    # Per table entry, float64: R = theta / rho (the table's ratio is in normalized units, so f cancels),
    # and the ray is (m sin(theta) / rho, cos(theta)). On the quarter table, so the sines run on a quarter
    # of the pixels; sin(theta) / rho = sinc(theta / pi) R is safe at rho = 0.
    ratio = qt.r
    theta = ratio * qt.s.sqrt()
    side = (torch.sinc(theta / math.pi) * ratio).to(camera.dtype)  # NaN where invalid
    side, cos = qt.expand(side, camera.height), qt.expand(torch.cos(theta).to(camera.dtype), camera.height)
    valid = ~side.isnan()
    rays = torch.stack([side * qt.mx[:, None, :].to(camera.dtype), side * qt.my[:, :, None].to(camera.dtype), cos], -1)
    axis = torch.tensor([0.0, 0.0, 1.0], dtype=rays.dtype, device=rays.device)
    rays = torch.where(valid[..., None], rays, axis)  # (B, H, W, 3)
    return (rays, valid) if qt.batch else (rays[0], valid[0])


def _pick(cam: Camera, start: int, size: int) -> Camera:
    """Cameras ``start : start + size`` of a batched camera; an unbatched one as it is."""
    if not cam.batch_shape:
        return cam
    return type(cam)(**{n: t[start:start + size] for n, t in cam.params().items()}, width=cam.width,
                     height=cam.height)


def _distinct_abs(m: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(B, n)`` values to their distinct absolute values ``(B, U)`` (padded by repeating the last) and
    each entry's index into them ``(B, n)``."""
    absm = m.abs()
    rows = [torch.unique(row, return_inverse=True) for row in absm]
    width = max(len(u) for u, _ in rows)
    vals = torch.stack([torch.cat([u, u[-1:].expand(width - len(u))]) for u, _ in rows])
    return vals, torch.stack([inv for _, inv in rows])


def _exact_ratio(src: Camera, dst: Camera, ps: dict[str, torch.Tensor], pd: dict[str, torch.Tensor],
                 s: torch.Tensor, where: torch.Tensor | None = None, bounded: bool = True
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """``R(s)`` and validity through the cameras' own maps at ``s`` ``(B, n)``, or only at its entries
    with flat indices ``where`` ``(M,)`` (sorted), returned as ``(M,)``.

    The point sits on the ``+x`` axis of the destination's normalized plane, so ``R`` is the ratio of the
    two cameras' ``x`` coordinates there.
    """
    b = s.shape[0]
    if where is not None:  # flat indices into s (B, n): pad each camera's entries to the longest row
        row = where // s.shape[1]
        counts = torch.bincount(row, minlength=b)
        starts = torch.cumsum(counts, 0) - counts
        slot = torch.arange(len(where), device=s.device) - starts[row]
        pick = torch.zeros(b, int(counts.max()), dtype=torch.long, device=s.device)
        pick[row, slot] = where % s.shape[1]
        s = s.gather(1, pick)
    rho = torch.sqrt(s)
    u = pd["cx"] + pd["fx"] * rho
    pixels = torch.stack([u, pd["cy"].expand_as(u)], -1)  # (B, n, 2)
    rho_d = (u - pd["cx"]) / pd["fx"]  # what dst computes from the rounded pixel
    rays, ok_d = dst.unproject(pixels)  # an unbatched camera broadcasts over the leading B
    proj, ok_s = src.project(rays)
    rho_s = (proj[..., 0] - ps["cx"]) / ps["fx"]
    ratio = rho_s / rho_d
    # Past the source image's corner radius every pixel is off the source image (rho_s is monotone).
    corner = torch.hypot(torch.maximum(ps["cx"] + 0.5, src.width - 0.5 - ps["cx"]) / ps["fx"],
                         torch.maximum(ps["cy"] + 0.5, src.height - 0.5 - ps["cy"]) / ps["fy"])
    alive = ok_d & ok_s & (rho_s <= corner * (1 + 1e-9)) if bounded else ok_d & ok_s
    if where is None:
        return ratio, alive
    return ratio[row, slot], alive[row, slot]


def pixel_rays(camera: Camera) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit rays through every pixel centre: ``(H, W, 3)``, or ``(B, H, W, 3)`` for a batched camera.

    The package's cameras (radial, parameters without gradients) take the 1-D table of ``radial``,
    within ~1e-9 of ``camera.unproject`` on the valid pixels; invalid pixels get the ray ``(0, 0, 1)``.

    Returns:
        ``(rays, valid)``, ``valid`` of shape ``(H, W)`` or ``(B, H, W)``.

    >>> from tokenadapt.fisheye import Pinhole
    >>> rays, valid = pixel_rays(Pinhole.from_fov(90.0, 5, 5))
    >>> rays[2, 2], bool(valid.all())
    (tensor([0., 0., 1.]), True)
    """
    fast = radial_rays(camera)  # a 1-D table instead of a per-pixel inverse (Newton for Kannala-Brandt)
    if fast is not None:
        return fast
    grid = pixel_grid(camera.width, camera.height, dtype=camera.dtype, device=camera.device)
    if camera.batch_shape:
        grid = grid.expand(camera.batch_shape + grid.shape)
    return camera.unproject(grid)
