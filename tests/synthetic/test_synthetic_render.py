"""Renderer: analytic scenes, validity semantics, determinism, every camera model."""

import math

import pytest
import torch

from tokenadapt.synthetic.raycast import render, render_camera
from tokenadapt.synthetic.scenes import sample_scene

from .conftest import empty_scene, pinhole_rays, with_materials


def _rays_fisheye(fov_deg: float, size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Equidistant rays written independently: theta = radius / f, image circle inscribed."""
    f = (size / 2) / math.radians(fov_deg / 2)
    v, u = torch.meshgrid(torch.arange(size).double(), torch.arange(size).double(), indexing="ij")
    x, y = (u - (size - 1) / 2) / f, (v - (size - 1) / 2) / f
    theta, phi = torch.sqrt(x * x + y * y), torch.atan2(y, x)
    rays = torch.stack([theta.sin() * phi.cos(), theta.sin() * phi.sin(), theta.cos()], -1).float()
    return rays, theta <= math.radians(fov_deg / 2)


def _facing_plane(d: float):
    """Camera at the origin looking along +z at the plane z = d."""
    kw = empty_scene()
    kw.update(plane_normal=torch.tensor([[0.0, 0.0, -1.0]]), plane_offset=torch.tensor([-d]),
              plane_u=torch.tensor([[1.0, 0.0, 0.0]]), plane_v=torch.tensor([[0.0, 1.0, 0.0]]))
    return with_materials(kw, 1)


def test_plane_at_distance_d_has_zdepth_d_everywhere():
    rays, ok = pinhole_rays(70.0, 32, 24)
    out = render(_facing_plane(3.0), rays, ok)
    assert out.valid.all()
    torch.testing.assert_close(out.zdepth, torch.full((24, 32), 3.0))
    torch.testing.assert_close(out.raydist, 3.0 / rays[..., 2])  # distance along the ray = d / cos(theta)


def test_sphere_and_box_distances_on_the_axis():
    rays, ok = pinhole_rays(30.0, 9, 9)  # centre pixel (4, 4) looks straight down +z
    kw = empty_scene()
    kw.update(sphere_center=torch.tensor([[0.0, 0.0, 5.0]]), sphere_radius=torch.tensor([1.0]))
    assert render(with_materials(kw, 1), rays, ok).raydist[4, 4] == pytest.approx(4.0, abs=1e-4)
    kw = empty_scene()
    kw.update(box_lo=torch.tensor([[-1.0, -1.0, 2.5]]), box_hi=torch.tensor([[1.0, 1.0, 3.0]]))
    out = render(with_materials(kw, 1), rays, ok)
    torch.testing.assert_close(out.zdepth, torch.full((9, 9), 2.5))
    kw = empty_scene()
    kw.update(cyl_base=torch.tensor([[0.0, -1.0, 6.0]]), cyl_radius=torch.tensor([0.5]), cyl_height=torch.tensor([2.0]))
    assert render(with_materials(kw, 1), rays, ok).raydist[4, 4] == pytest.approx(5.5, abs=1e-4)


def test_fisheye_beyond_180_rays_behind_are_hit_but_invalid():
    rays, ok = _rays_fisheye(200.0, 41)
    out = render(sample_scene("room", 0), rays, ok)  # a closed room: every ray hits a surface
    assert bool((out.hit == ok).all())
    behind = ok & (rays[..., 2] <= 0)
    assert behind.any()
    assert not out.valid[behind].any() and bool((out.zdepth[behind] <= 0).all())
    assert bool((out.valid == (ok & (rays[..., 2] > 0))).all())
    outside = ~ok
    assert bool((out.rgb[:, outside] == 0).all()) and bool((out.raydist[outside] == 0).all())


@pytest.mark.parametrize("family", ["room", "street"])
def test_zdepth_is_raydist_times_ray_z(family):
    rays, ok = _rays_fisheye(180.0, 33)
    out = render(sample_scene(family, 5), rays, ok)
    torch.testing.assert_close(out.zdepth, out.raydist * rays[..., 2])
    assert bool((out.raydist[out.hit] > 0).all())
    assert out.rgb.shape == (3, 33, 33) and float(out.rgb.min()) >= 0 and float(out.rgb.max()) <= 1


def test_street_sky_is_visible_but_invalid():
    rays, ok = pinhole_rays(90.0, 32, 32)
    skies = 0
    for seed in range(4):
        out = render(sample_scene("street", seed), rays, ok)
        sky = ok & ~out.hit
        skies += int(sky.sum())
        assert not out.valid[sky].any() and bool((out.zdepth[sky] == 0).all())
        assert bool((out.rgb[:, sky] > 0.3).all())  # drawn as sky, not black
    assert skies > 0


def test_render_is_deterministic_by_seed():
    rays, ok = pinhole_rays(60.0, 24, 24)
    a, b = render(sample_scene("street", 11), rays, ok), render(sample_scene("street", 11), rays, ok)
    assert torch.equal(a.rgb, b.rgb) and torch.equal(a.zdepth, b.zdepth)
    c = render(sample_scene("street", 12), rays, ok)
    assert not torch.equal(a.rgb, c.rgb)


def test_bad_inputs_raise_with_shapes():
    scene = sample_scene("room", 0)
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        render(scene, torch.zeros(4, 4, 2), torch.ones(4, 4, dtype=torch.bool))
    with pytest.raises(ValueError, match="ray_valid"):
        render(scene, torch.ones(4, 4, 3), torch.ones(4, 5, dtype=torch.bool))
    with pytest.raises(ValueError, match="family"):
        sample_scene("forest", 0)
    with pytest.raises(TypeError, match="tokenadapt.fisheye camera"):
        render_camera(scene, object())


@pytest.mark.parametrize("name", ["pinhole", "kb200", "unified"])
def test_render_camera_for_every_camera_model(cameras, name):
    camera = cameras[name]
    out = render_camera(sample_scene("room", 2), camera)
    assert out.rgb.shape == (3, 48, 48) and out.zdepth.shape == (48, 48)
    assert out.valid.any() and bool((out.zdepth[out.valid] > 0).all())
    if name == "kb200":
        assert not out.valid.all()  # corners look behind the camera


def test_pinhole_camera_matches_independent_rays(cameras):
    scene = _facing_plane(2.0)
    out = render_camera(scene, cameras["pinhole"])
    torch.testing.assert_close(out.zdepth, torch.full((48, 48), 2.0))
