"""Ray casting: intersect every pixel's ray with every primitive at once, then shade the winner.

The renderer takes rays, not a camera, so any camera model works, including fisheye lenses
beyond 180 degrees; ``render_camera`` is the thin adapter for cameras of ``tokenadapt.fisheye``.
Images are true renders through the lens: nothing is warped from a perspective image.

Semantics of the outputs, per pixel:

- ``hit``: the ray is valid (``ray_valid``) and meets a surface (not the sky).
- ``raydist``: distance from the camera centre to the surface along the unit ray; 0 where not hit.
- ``zdepth``: ``raydist * ray_z``, the surface's coordinate along the optical axis (+z). For a
  fisheye beyond 180 degrees, rays with ``z <= 0`` that hit something get a z-depth ``<= 0``;
  it is returned as computed (not clamped) but those pixels are not ``valid``. 0 where not hit.
- ``valid``: ``hit`` and ``zdepth > 0``: the pixel carries usable z-depth ground truth. Sky,
  pixels outside the lens's image circle (``ray_valid`` false) and rays at or behind 90 degrees
  from the optical axis are invalid.
- ``rgb``: Lambertian shading of textured surfaces under one directional light (of colour
  ``scene.light_color``), blended towards the horizon colour by ``scene.haze`` with distance;
  sky pixels get the scene's sky gradient and clouds (visible in the image, invalid for depth);
  everything is multiplied by ``scene.exposure`` and clipped to [0, 1]; pixels with
  ``ray_valid`` false are 0. Scenes that leave those fields at their defaults render exactly as
  before they existed.
"""

from __future__ import annotations

from dataclasses import replace
from typing import NamedTuple

import torch

from tokenadapt.synthetic.primitives import Scene
from tokenadapt.synthetic.textures import sample_textures, texture_bank

__all__ = ["RenderOutput", "camera_rays", "pixel_footprint", "render", "render_camera"]

_EPS = 1e-4  # minimum ray parameter: ignore self-hits at the camera centre
_CLOUD_HEIGHT = 1000.0  # metres; clouds are a noise texture on this plane, seen from below


class RenderOutput(NamedTuple):
    """One render. Shapes: ``rgb (3, H, W)`` in [0, 1]; the rest ``(H, W)``."""

    rgb: torch.Tensor
    zdepth: torch.Tensor
    raydist: torch.Tensor
    valid: torch.Tensor
    hit: torch.Tensor


def pixel_footprint(rays: torch.Tensor, ray_valid: torch.Tensor) -> torch.Tensor:
    """Angle in radians between each ray and its grid neighbours, ``(H, W)``.

    A surface at distance ``t`` seen at incidence cosine ``c`` covers ``t * angle / c`` metres in
    one pixel; the renderer uses that to pick texture mip levels, whatever the lens.

    Args:
        rays: ``(H, W, 3)`` unit rays.
        ray_valid: ``(H, W)`` bool; invalid neighbours are ignored.
    """
    ok = ray_valid.float()
    dx = (rays[:, 1:] - rays[:, :-1]).norm(dim=-1) * ok[:, 1:] * ok[:, :-1]  # (H, W-1)
    dy = (rays[1:] - rays[:-1]).norm(dim=-1) * ok[1:] * ok[:-1]  # (H-1, W)
    step = torch.zeros(rays.shape[:2])
    step[:, 1:] = torch.maximum(step[:, 1:], dx)
    step[:, :-1] = torch.maximum(step[:, :-1], dx)
    step[1:] = torch.maximum(step[1:], dy)
    step[:-1] = torch.maximum(step[:-1], dy)
    fallback = step[step > 0].median() if (step > 0).any() else torch.tensor(1e-2)
    return torch.where(step > 0, step, fallback)


def _t_planes(o: torch.Tensor, d: torch.Tensor, s: Scene) -> torch.Tensor:
    """``(N, P)`` ray parameters of plane hits (inf where none)."""
    denom = d @ s.plane_normal.T  # (N, P)
    t = (s.plane_offset - s.plane_normal @ o) / denom
    return torch.where((t > _EPS) & (denom.abs() > 1e-9), t, torch.inf)


def _t_boxes(o: torch.Tensor, inv_t: torch.Tensor, s: Scene) -> torch.Tensor:
    """``(N, B)`` ray parameters of box hits from outside (inf where none); ``inv_t (3, N)`` is 1 / d.

    Slab test one axis at a time on ``(N, B)`` tensors: reducing over a trailing axis of size 3
    is several times slower on CPU.
    """
    t_in = t_out = None
    for ax in range(3):
        t1 = inv_t[ax, :, None] * (s.box_lo[:, ax] - o[ax])
        t2 = inv_t[ax, :, None] * (s.box_hi[:, ax] - o[ax])
        near, far = torch.minimum(t1, t2), torch.maximum(t1, t2)
        t_in = near if t_in is None else torch.maximum(t_in, near)
        t_out = far if t_out is None else torch.minimum(t_out, far)
    return torch.where((t_out >= t_in) & (t_in > _EPS), t_in, torch.inf)


def _t_spheres(o: torch.Tensor, d: torch.Tensor, s: Scene) -> torch.Tensor:
    """``(N, S)`` ray parameters of sphere hits from outside (inf where none)."""
    oc = o - s.sphere_center  # (S, 3)
    b = d @ oc.T  # (N, S)
    disc = b * b - ((oc * oc).sum(-1) - s.sphere_radius**2)
    t = -b - disc.clamp_min(0).sqrt()
    return torch.where((disc >= 0) & (t > _EPS), t, torch.inf)


def _t_cylinders(o: torch.Tensor, d: torch.Tensor, s: Scene) -> tuple[torch.Tensor, torch.Tensor]:
    """``(N, C)`` ray parameters of hits on the sides and on the top caps (inf where none)."""
    ox, oz = o[0] - s.cyl_base[:, 0], o[2] - s.cyl_base[:, 2]  # (C,)
    dx, dz = d[:, :1], d[:, 2:]  # (N, 1)
    a = (dx * dx + dz * dz).clamp_min(1e-12)
    b = dx * ox + dz * oz  # (N, C)
    disc = b * b - a * (ox * ox + oz * oz - s.cyl_radius**2)
    t_side = (-b - disc.clamp_min(0).sqrt()) / a
    y = o[1] + t_side * d[:, 1:2]
    y0 = s.cyl_base[:, 1]
    side_ok = (disc >= 0) & (t_side > _EPS) & (y >= y0) & (y <= y0 + s.cyl_height)
    t_top = (y0 + s.cyl_height - o[1]) / torch.where(d[:, 1:2].abs() > 1e-9, d[:, 1:2], 1e-9)
    px, pz = ox + t_top * dx, oz + t_top * dz
    top_ok = (t_top > _EPS) & (px * px + pz * pz <= s.cyl_radius**2) & (o[1] > y0 + s.cyl_height)
    return torch.where(side_ok, t_side, torch.inf), torch.where(top_ok, t_top, torch.inf)


def _surface(s: Scene, kind: torch.Tensor, prim: torch.Tensor, x: torch.Tensor):
    """Normals ``(M, 3)``, texture coordinates ``(M, 2)`` in metres and material ids ``(M,)``.

    ``kind`` is 0 plane, 1 box, 2 sphere, 3 cylinder side, 4 cylinder top; ``prim`` indexes
    within the kind; ``x`` are hit points.
    """
    m = x.shape[0]
    normal, uv = torch.zeros(m, 3), torch.zeros(m, 2)
    first = torch.tensor([0, s.plane_offset.shape[0], s.box_lo.shape[0], s.sphere_radius.shape[0], 0]).cumsum(0)
    material = prim + first[kind]  # materials are stored planes, boxes, spheres, cylinders
    for k in range(5):
        sel = (kind == k).nonzero()[:, 0]
        if sel.numel() == 0:
            continue
        i, p = prim[sel], x[sel]
        if k == 0:
            nrm = s.plane_normal[i]
            tex = torch.stack([(p * s.plane_u[i]).sum(-1), (p * s.plane_v[i]).sum(-1)], -1)
        elif k == 1:
            # The face hit is the one the point lies on: the axis where it touches lo or hi.
            to_lo, to_hi = (p - s.box_lo[i]).abs(), (p - s.box_hi[i]).abs()
            axis = torch.minimum(to_lo, to_hi).argmin(-1, keepdim=True)  # (M, 1)
            sign = torch.where(to_hi.gather(1, axis) < to_lo.gather(1, axis), 1.0, -1.0)
            nrm = torch.zeros_like(p).scatter_(1, axis, sign)
            tangents = torch.tensor([[2, 1], [0, 2], [0, 1]])[axis[:, 0]]  # (M, 2): face axes -> (u, v)
            tex = p.gather(1, tangents)
        elif k == 2:
            r = s.sphere_radius[i]
            nrm = (p - s.sphere_center[i]) / r[:, None]
            # Arc lengths in metres, so a ball's texture has the world scale of everything else.
            tex = torch.stack([torch.atan2(nrm[:, 0], nrm[:, 2]) * r, torch.asin(nrm[:, 1].clamp(-1, 1)) * r], -1)
        elif k == 3:
            rel = p - s.cyl_base[i]
            r = s.cyl_radius[i]
            nrm = torch.stack([rel[:, 0], torch.zeros_like(r), rel[:, 2]], -1) / r[:, None]
            tex = torch.stack([torch.atan2(rel[:, 0], rel[:, 2]) * r, rel[:, 1]], -1)
        else:
            nrm = torch.tensor([0.0, 1.0, 0.0]).expand(sel.numel(), 3)
            tex = p[:, [0, 2]]
        normal.index_copy_(0, sel, nrm)
        uv.index_copy_(0, sel, tex)
    return normal, uv, material


def _cull(scene: Scene, axis: torch.Tensor, cos_max_angle: float) -> Scene:
    """``scene`` without the boxes, spheres and cylinders that lie wholly outside the cone of rays.

    The cone has the optical axis ``axis`` (world frame, unit) and half-angle
    ``acos(cos_max_angle)``; each primitive is tested by its bounding sphere. Pure speed-up: the
    render is the same (planes are never culled).
    """
    if cos_max_angle <= -0.999:
        return scene
    half = torch.arccos(torch.tensor(cos_max_angle).clamp(-1, 1))

    def keep(center: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
        rel = center - scene.origin
        dist = rel.norm(dim=-1).clamp_min(1e-6)
        angle = torch.arccos(((rel @ axis) / dist).clamp(-1, 1))
        margin = torch.arcsin((radius / dist).clamp(max=1.0))
        return (dist <= radius) | (angle <= half + margin + 1e-3)

    k_box = keep((scene.box_lo + scene.box_hi) / 2, (scene.box_hi - scene.box_lo).norm(dim=-1) / 2)
    k_sph = keep(scene.sphere_center, scene.sphere_radius)
    half_h = scene.cyl_height / 2
    k_cyl = keep(scene.cyl_base + torch.stack([torch.zeros_like(half_h), half_h, torch.zeros_like(half_h)], -1),
                 (scene.cyl_radius**2 + half_h**2).sqrt())
    k_mat = torch.cat([torch.ones(scene.plane_offset.shape[0], dtype=torch.bool), k_box, k_sph, k_cyl])
    return replace(
        scene,
        box_lo=scene.box_lo[k_box], box_hi=scene.box_hi[k_box],
        sphere_center=scene.sphere_center[k_sph], sphere_radius=scene.sphere_radius[k_sph],
        cyl_base=scene.cyl_base[k_cyl], cyl_radius=scene.cyl_radius[k_cyl], cyl_height=scene.cyl_height[k_cyl],
        material_texture=scene.material_texture[k_mat], material_tint=scene.material_tint[k_mat],
        material_offset=scene.material_offset[k_mat],
        material_scale=None if scene.material_scale is None else scene.material_scale[k_mat],
    )


_PREPARED: list[tuple] = []  # [(rays, ray_valid, versions, prepared)], most recent first


def _prepared(rays: torch.Tensor, ray_valid: torch.Tensor):
    """Normalised rays, validity, footprint angles ``(N,)`` and the smallest ray z, per ray grid.

    These depend only on the camera, so the last few are kept: datasets render many scenes
    through one camera. The cache holds the input tensors themselves and checks identity and
    in-place version counters, so a new or modified tensor is never served stale results.
    """
    versions = (rays._version, ray_valid._version)
    for _i, (r, v, ver, out) in enumerate(_PREPARED):
        if r is rays and v is ray_valid and ver == versions:
            return out
    unit = rays.float()
    unit = unit / unit.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    ok = ray_valid.bool() & torch.isfinite(unit).all(-1)
    unit = torch.where(ok[..., None], unit, torch.tensor([0.0, 0.0, 1.0]))
    cos_max = float(unit[..., 2][ok].min()) if ok.any() else 1.0
    out = (unit, ok, pixel_footprint(unit, ok).reshape(-1), cos_max)
    _PREPARED.insert(0, (rays, ray_valid, versions, out))
    del _PREPARED[4:]
    return out


def render(scene: Scene, rays: torch.Tensor, ray_valid: torch.Tensor) -> RenderOutput:
    """Ray-cast ``scene`` along camera-frame rays.

    Args:
        scene: what to render, including the camera pose.
        rays: ``(H, W, 3)`` rays in the camera frame (x right, y down, z optical axis); they are
            normalised here.
        ray_valid: ``(H, W)`` bool, false for pixels outside the lens's image (e.g. the corners
            of a circular fisheye).

    Returns:
        A ``RenderOutput``; see the module docstring for what each field means where.
    """
    if rays.ndim != 3 or rays.shape[-1] != 3:
        raise ValueError(f"rays must have shape (H, W, 3), got {tuple(rays.shape)}")
    if ray_valid.shape != rays.shape[:2]:
        raise ValueError(f"ray_valid must have shape {tuple(rays.shape[:2])}, got {tuple(ray_valid.shape)}")
    h, w = rays.shape[:2]
    rays, ray_valid, footprint_angle, cos_max = _prepared(rays, ray_valid)

    scene = _cull(scene, scene.rotation[:, 2], cos_max)
    o = scene.origin.float()
    d = rays.reshape(-1, 3) @ scene.rotation.T  # (N, 3) world-frame directions
    inv_t = (1.0 / torch.where(d.abs() > 1e-12, d, 1e-12)).T.contiguous()  # (3, N)
    # Nearest hit over all primitives, one kind at a time (a running minimum, no (N, K) concat).
    t = torch.full((d.shape[0],), torch.inf)
    kind = torch.zeros(d.shape[0], dtype=torch.long)
    prim = torch.zeros(d.shape[0], dtype=torch.long)
    t_side, t_top = _t_cylinders(o, d, scene)
    for k, t_k in enumerate((_t_planes(o, d, scene), _t_boxes(o, inv_t, scene), _t_spheres(o, d, scene), t_side, t_top)):
        if t_k.shape[1] == 0:
            continue
        best, arg = t_k.min(dim=1)
        closer = best < t
        t = torch.where(closer, best, t)
        kind = torch.where(closer, k, kind)
        prim = torch.where(closer, arg, prim)
    hit = torch.isfinite(t) & ray_valid.reshape(-1)

    rgb = torch.zeros(d.shape[0], 3)
    idx = hit.nonzero()[:, 0]
    if idx.numel():
        rgb[idx] = _shade(scene, t[idx], d[idx], kind[idx], prim[idx], o, footprint_angle[idx])
    sky = ray_valid.reshape(-1) & ~hit
    if sky.any():
        rgb[sky] = _sky(scene, d[sky], footprint_angle[sky])
    if scene.exposure != 1.0:
        rgb = (rgb * scene.exposure).clamp(0, 1)

    raydist = torch.where(hit, t, 0.0)
    zdepth = raydist * rays.reshape(-1, 3)[:, 2]
    valid = hit & (zdepth > 0)
    return RenderOutput(
        rgb=rgb.T.reshape(3, h, w),
        zdepth=zdepth.reshape(h, w),
        raydist=raydist.reshape(h, w),
        valid=valid.reshape(h, w),
        hit=hit.reshape(h, w),
    )


def _shade(scene: Scene, th: torch.Tensor, dh: torch.Tensor, kind: torch.Tensor, prim: torch.Tensor,
           o: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """RGB ``(M, 3)`` of ``M`` hits at ray parameters ``th`` along world directions ``dh (M, 3)``."""
    x = o + th[:, None] * dh
    normal, uv, material = _surface(scene, kind, prim, x)
    cos_in = (normal * dh).sum(-1)
    normal = torch.where(cos_in[:, None] > 0, -normal, normal)  # face the camera
    footprint = th * angle / cos_in.abs().clamp_min(0.2)
    scale = None if scene.material_scale is None else scene.material_scale[material]
    albedo = sample_textures(texture_bank(), scene.material_texture[material], uv + scene.material_offset[material],
                             footprint, scale)
    lambert = (normal @ scene.light_dir).clamp_min(0)
    if scene.light_color == (1.0, 1.0, 1.0):
        shade = (scene.ambient + (1 - scene.ambient) * lambert)[:, None]
    else:
        shade = scene.ambient + (1 - scene.ambient) * lambert[:, None] * torch.tensor(scene.light_color)
    rgb = (albedo * scene.material_tint[material] * shade).clamp(0, 1)
    if scene.haze > 0:  # aerial perspective: transmittance exp(-haze * t) towards the horizon colour
        keep = torch.exp(-scene.haze * th)[:, None]
        rgb = rgb * keep + torch.tensor(scene.sky_horizon) * (1 - keep)
    return rgb


def _sky(scene: Scene, d: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """RGB ``(M, 3)`` of escaped rays with world directions ``d (M, 3)``: gradient, then clouds."""
    up = d[:, 1].clamp(0, 1).sqrt()[:, None]
    rgb = torch.tensor(scene.sky_horizon) * (1 - up) + torch.tensor(scene.sky_zenith) * up
    if scene.clouds > 0:
        rise = d[:, 1].clamp_min(0.02)
        uv = d[:, [0, 2]] / rise[:, None] * _CLOUD_HEIGHT  # where the ray meets the cloud plane
        bank = texture_bank()
        tex = torch.full((d.shape[0],), bank.index("noise_coarse"), dtype=torch.long)
        footprint = _CLOUD_HEIGHT * angle / rise**2  # grazing rays see the plane foreshortened
        density = sample_textures(bank, tex, uv, footprint, torch.full((d.shape[0],), 250.0))[:, :1]
        cover = ((density - (1 - scene.clouds)) / 0.25).clamp(0, 1) * (d[:, 1:2] / 0.1).clamp(0, 1)
        rgb = rgb * (1 - cover) + 0.95 * cover
    return rgb


def render_camera(scene: Scene, camera) -> RenderOutput:
    """Render ``scene`` through a camera of ``tokenadapt.fisheye`` (anything with ``unproject``).

    The camera is asked for the rays of its pixel grid, pixel centres at integer coordinates
    (OpenCV convention): pixel ``(u, v)`` is column ``u``, row ``v``.

    Args:
        scene: what to render.
        camera: an object with integer ``width``, ``height`` and
            ``unproject(pixels (..., 2)) -> (rays (..., 3), valid (...))``.
    """
    for attr in ("width", "height", "unproject"):
        if not hasattr(camera, attr):
            raise TypeError(f"camera {type(camera).__name__} has no {attr!r}; expected a tokenadapt.fisheye camera")
    rays, valid = camera_rays(camera)
    return render(scene, rays, valid)


def camera_rays(camera) -> tuple[torch.Tensor, torch.Tensor]:
    """Rays ``(H, W, 3)`` and validity ``(H, W)`` of a camera's pixel grid (integer centres)."""
    h, w = int(camera.height), int(camera.width)
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    rays, valid = camera.unproject(torch.stack([u, v], dim=-1))
    return rays.float(), valid.bool()
