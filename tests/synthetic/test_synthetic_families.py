"""Scene families: determinism, valid depth, hit points on surfaces, every lens, the registry."""

import math
from dataclasses import replace

import pytest
import torch

from tokenadapt.synthetic.raycast import render, render_camera
from tokenadapt.synthetic.scenes import FAMILIES, family_names, register_family, sample_scene

from .conftest import empty_scene, pinhole_rays, with_materials

CLOSED = {"room", "shaped_room", "corridor", "clutter", "tabletop"}  # every ray meets a surface
SEEDS = range(4)


def equidistant_rays(fov_deg: float, size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Equidistant fisheye rays written independently of tokenadapt.fisheye, image circle inscribed."""
    f = (size / 2) / math.radians(fov_deg / 2)
    v, u = torch.meshgrid(torch.arange(size).double(), torch.arange(size).double(), indexing="ij")
    x, y = (u - (size - 1) / 2) / f, (v - (size - 1) / 2) / f
    theta, phi = torch.sqrt(x * x + y * y), torch.atan2(y, x)
    rays = torch.stack([theta.sin() * phi.cos(), theta.sin() * phi.sin(), theta.cos()], -1).float()
    return rays, theta <= math.radians(fov_deg / 2)


def surface_distance(scene, x: torch.Tensor) -> torch.Tensor:
    """Distance ``(N,)`` from points ``x (N, 3)`` to the nearest primitive surface, by distance functions."""
    x = x.double()
    parts = [((x @ scene.plane_normal.double().T) - scene.plane_offset.double()).abs()]
    lo, hi = scene.box_lo.double(), scene.box_hi.double()
    if lo.shape[0]:
        q = torch.maximum(lo - x[:, None], x[:, None] - hi)  # (N, B, 3): > 0 outside along an axis
        outside = q.clamp_min(0).norm(dim=-1)
        inside = q.max(-1).values.clamp_max(0).abs()
        parts.append(outside + inside)
    if scene.sphere_radius.numel():
        parts.append(((x[:, None] - scene.sphere_center.double()).norm(dim=-1) - scene.sphere_radius.double()).abs())
    if scene.cyl_radius.numel():
        base = scene.cyl_base.double()
        radial = (x[:, None, [0, 2]] - base[:, [0, 2]]).norm(dim=-1) - scene.cyl_radius.double()
        y = x[:, None, 1] - base[:, 1]
        vertical = torch.maximum(-y, y - scene.cyl_height.double())
        q = torch.stack([radial, vertical], -1)
        parts.append(q.clamp_min(0).norm(dim=-1) + q.max(-1).values.clamp_max(0).abs())
    return torch.cat([p.reshape(x.shape[0], -1) for p in parts], 1).min(1).values


def check_render(scene, rays: torch.Tensor, ok: torch.Tensor) -> None:
    """The documented invariants of a render, checked against the scene's geometry."""
    out = render(scene, rays, ok)
    assert torch.isfinite(out.rgb).all() and float(out.rgb.min()) >= 0 and float(out.rgb.max()) <= 1
    assert torch.isfinite(out.raydist).all() and torch.isfinite(out.zdepth).all()
    assert bool((out.raydist[out.hit] > 0).all()) and bool((out.raydist[~out.hit] == 0).all())
    assert bool((out.valid == (out.hit & (out.zdepth > 0))).all())
    torch.testing.assert_close(out.zdepth, out.raydist * rays[..., 2])
    # The ray distance puts the hit point on a surface of the scene, whatever the primitive.
    t = out.raydist[out.hit].double()
    d = rays[out.hit].double() @ scene.rotation.double().T
    points = scene.origin.double() + t[:, None] * d
    err = surface_distance(scene, points)
    assert float((err / t.clamp_min(1.0)).max()) < 2e-4, float(err.max())
    return out


@pytest.mark.parametrize("family", family_names())
def test_family_is_deterministic_by_seed_and_varies(family):
    rays, ok = pinhole_rays(70.0, 24, 24)
    a, b = render(sample_scene(family, 3), rays, ok), render(sample_scene(family, 3), rays, ok)
    assert torch.equal(a.rgb, b.rgb) and torch.equal(a.raydist, b.raydist)
    c = render(sample_scene(family, 4), rays, ok)
    assert not torch.equal(a.rgb, c.rgb)
    assert sample_scene(family, 3).family == family


@pytest.mark.parametrize("family", family_names())
def test_family_renders_valid_depth_through_pinhole_and_wide_fisheyes(family, cameras):
    pin, fish200 = pinhole_rays(70.0, 32, 32), equidistant_rays(200.0, 33)
    for seed in SEEDS:
        scene = sample_scene(family, seed)
        out = check_render(scene, *pin)
        assert out.valid.float().mean() > 0.2  # the camera looks at the world, not into a wall of sky
        if family in CLOSED:
            assert out.hit.all()
        fish = check_render(scene, *fish200)
        assert fish.valid.any() and not fish.valid[~fish200[1]].any()
    for name in ("pinhole", "kb200"):  # the library's cameras too (48 x 48)
        out = render_camera(sample_scene(family, 0), cameras[name])
        assert out.valid.any() and torch.isfinite(out.rgb).all()


@pytest.mark.parametrize("family", family_names())
def test_camera_is_outside_every_object(family):
    for seed in range(12):
        s = sample_scene(family, seed)
        o = s.origin.double()
        inside_box = ((o >= s.box_lo.double()) & (o <= s.box_hi.double())).all(-1)
        inside_sphere = (o - s.sphere_center.double()).norm(dim=-1) <= s.sphere_radius.double()
        rel = o - s.cyl_base.double()
        inside_cyl = (rel[:, [0, 2]].norm(dim=-1) <= s.cyl_radius.double()) & (rel[:, 1] >= 0) & (rel[:, 1] <= s.cyl_height.double())
        assert not (inside_box.any() or inside_sphere.any() or inside_cyl.any()), (family, seed)
        inside_planes = (s.plane_normal.double() @ o - s.plane_offset.double()) > 0
        assert inside_planes.all(), (family, seed)  # every plane faces the camera's side


def test_open_families_show_sky_and_new_families_vary_the_look():
    rays, ok = pinhole_rays(90.0, 32, 32)
    for family in ("street", "terrain", "town", "avenue"):
        assert any((~render(sample_scene(family, s), rays, ok).hit).any() for s in SEEDS)
    for family in ("terrain", "avenue"):
        looks = {(sample_scene(family, s).exposure, sample_scene(family, s).sky_horizon) for s in range(6)}
        assert len(looks) == 6
    for family in ("room", "street"):  # the shipped sandbox's world keeps its defaults
        s = sample_scene(family, 0)
        assert s.material_scale is None and s.exposure == 1.0 and s.haze == 0.0 and s.clouds == 0.0


def test_avenue_cameras_stand_at_eye_height_or_raised_over_a_street_without_a_crossing():
    heights = [float(sample_scene("avenue", s).origin[1]) for s in range(40)]
    assert all(1.0 <= h <= 2.2 or 3.0 <= h <= 12.0 for h in heights)
    assert 0.2 < sum(h >= 3.0 for h in heights) / len(heights) < 0.6  # about 40% raised
    for seed in range(6):  # buildings line the street on both sides, and never stand on the carriageway
        s = sample_scene("avenue", seed)
        deep = (s.box_hi - s.box_lo)[:, 0] >= 8.0  # buildings (8-25 m deep; vehicles lie along z, at most 2.5 m wide)
        lo, hi = s.box_lo[deep & (s.box_hi[:, 1] > 2.5)], s.box_hi[deep & (s.box_hi[:, 1] > 2.5)]
        left, right = hi[:, 0] <= 0, lo[:, 0] >= 0
        assert (left | right).all() and left.any() and right.any()
        gap = torch.cat([-hi[left, 0], lo[right, 0]]).min()
        assert gap >= 3.0 + 1.5  # the narrowest carriageway half width plus pavement


def _facing_plane(d: float, **look):
    kw = empty_scene()
    kw.update(plane_normal=torch.tensor([[0.0, 0.0, -1.0]]), plane_offset=torch.tensor([-d]),
              plane_u=torch.tensor([[1.0, 0.0, 0.0]]), plane_v=torch.tensor([[0.0, 1.0, 0.0]]))
    return replace(with_materials(kw, 1), light_dir=torch.tensor([0.0, 0.0, -1.0]), **look)


def test_haze_exposure_and_light_colour_follow_their_formulas():
    rays, ok = pinhole_rays(40.0, 8, 8)
    base = render(_facing_plane(10.0), rays, ok)
    hazy = render(_facing_plane(10.0, haze=0.05, sky_horizon=(0.2, 0.4, 0.6)), rays, ok)
    keep = torch.exp(-0.05 * base.raydist)
    expected = base.rgb * keep + torch.tensor([0.2, 0.4, 0.6])[:, None, None] * (1 - keep)
    torch.testing.assert_close(hazy.rgb, expected)
    bright = render(_facing_plane(10.0, exposure=1.7), rays, ok)
    torch.testing.assert_close(bright.rgb, (base.rgb * 1.7).clamp(0, 1))
    red = render(_facing_plane(10.0, light_color=(1.0, 0.0, 0.0)), rays, ok)
    # The plane faces the light: lambert is 1 (pixels near the axis), so green and blue keep only ambient.
    torch.testing.assert_close(red.rgb[1:, 4, 4], base.rgb[1:, 4, 4] * 0.5, rtol=1e-3, atol=1e-5)
    torch.testing.assert_close(red.rgb[0], base.rgb[0])


def test_material_scale_one_is_the_default_and_other_scales_change_the_texture():
    rays, ok = pinhole_rays(60.0, 16, 16)
    base = render(_facing_plane(3.0), rays, ok)
    assert torch.equal(render(_facing_plane(3.0, material_scale=torch.ones(1)), rays, ok).rgb, base.rgb)
    assert not torch.equal(render(_facing_plane(3.0, material_scale=torch.full((1,), 2.0)), rays, ok).rgb, base.rgb)


def test_clouds_change_only_the_sky():
    rays, ok = pinhole_rays(90.0, 32, 32)
    scene = sample_scene("street", 0)
    clear, cloudy = render(scene, rays, ok), render(replace(scene, clouds=0.9), rays, ok)
    sky = ~clear.hit
    assert sky.any() and not torch.equal(clear.rgb[:, sky], cloudy.rgb[:, sky])
    assert torch.equal(clear.rgb[:, ~sky], cloudy.rgb[:, ~sky]) and float(cloudy.rgb.max()) <= 1


def test_register_family_adds_a_sampler_and_rejects_duplicates():
    def tiny(gen: torch.Generator):
        return replace(sample_scene("room", int(torch.randint(100, (), generator=gen))), family="tiny")

    register_family("tiny", tiny)
    try:
        assert "tiny" in family_names() and sample_scene("tiny", 1).family == "tiny"
        with pytest.raises(ValueError, match="'tiny' is already registered"):
            register_family("tiny", tiny)
    finally:
        del FAMILIES["tiny"]
    with pytest.raises(ValueError, match="'mixed'"):
        register_family("mixed", tiny)
    with pytest.raises(TypeError, match="callable"):
        register_family("other", "room")
