"""The 1-D-table warp grid against the per-pixel maps it replaces: same pixels, same validity."""

import pytest
import torch

from tokenadapt.fisheye import (
    KannalaBrandt,
    Pinhole,
    UnifiedCamera,
    pixel_grid,
    pixel_rays,
    sample_fisheye_cameras,
)
from tokenadapt.fisheye.radial import radial_grid, radial_rays

_SRC = Pinhole(120.0, 120.0, 79.5, 59.5, 160, 120)


def _per_pixel(src, dst):
    grid = pixel_grid(dst.width, dst.height, dtype=dst.dtype)
    rays, valid = dst.unproject(grid.expand(dst.batch_shape + grid.shape))  # not pixel_rays: that is a table too
    if src.batch_shape and not dst.batch_shape:
        rays, valid = rays.expand(src.batch_shape + rays.shape), valid.expand(src.batch_shape + valid.shape)
    pixels, in_model = src.project(rays)
    return pixels, valid & in_model & src.in_image(pixels)


CASES = {
    "pinhole_to_paper_fill": lambda: (_SRC, sample_fisheye_cameras(3, _SRC, torch.Generator().manual_seed(0))),
    "paper_fill_to_pinhole": lambda: (sample_fisheye_cameras(3, _SRC, torch.Generator().manual_seed(0)), _SRC),
    "pinhole_to_paper_fit": lambda: (_SRC, sample_fisheye_cameras(3, _SRC, torch.Generator().manual_seed(2),
                                                                  fit="fit")),
    "pinhole_to_fov_220": lambda: (_SRC, sample_fisheye_cameras(3, _SRC, torch.Generator().manual_seed(1),
                                                                kind="fov", fov_range=(180.0, 220.0))),
    "kb_to_unified_xi_gt_1": lambda: (KannalaBrandt.equidistant(200.0, 150, 100),
                                      UnifiedCamera.from_fov(190.0, 140, 110, xi=1.3)),
    "unified_to_kb": lambda: (UnifiedCamera.from_fov(190.0, 140, 110, xi=0.8),
                              KannalaBrandt.equidistant(200.0, 150, 100)),
    "off_centre_non_square": lambda: (Pinhole(150.0, 160.0, 70.2, 50.9, 150, 110),
                                      KannalaBrandt(100.0, 95.0, 80.3, 61.7, -0.05, 0.01, 0.0, 0.0, 170, 130)),
}


@pytest.mark.parametrize("name", list(CASES))
def test_matches_per_pixel_maps_in_float64(name):
    src, dst = (c.to(dtype=torch.float64) for c in CASES[name]())
    pixels, valid = radial_grid(src, dst)
    ref, ref_valid = _per_pixel(src, dst)
    valid = valid & src.in_image(pixels)
    assert torch.equal(valid, ref_valid) and valid.any()
    assert (pixels - ref)[valid].abs().max() < 1e-7


@pytest.mark.parametrize("name", ["pinhole_to_paper_fill", "paper_fill_to_pinhole"])
def test_float32_within_two_roundings(name):
    src, dst = CASES[name]()
    pixels, _ = radial_grid(src, dst)
    ref, valid = _per_pixel(src.to(dtype=torch.float64), dst.to(dtype=torch.float64))
    assert pixels.dtype == torch.float32
    assert (pixels.double() - ref)[valid].abs().max() < 2 * 160 * torch.finfo(torch.float32).eps


def test_declines_cameras_that_need_gradients():
    fx = torch.tensor(100.0, requires_grad=True)
    fish = KannalaBrandt(fx, 100.0, 79.5, 59.5, 0.0, 0.0, 0.0, 0.0, 160, 120)
    assert radial_grid(_SRC, fish) is None


RAY_CAMERAS = {
    "paper_fill": lambda: sample_fisheye_cameras(3, _SRC, torch.Generator().manual_seed(0)),
    "fov_220": lambda: sample_fisheye_cameras(3, _SRC, torch.Generator().manual_seed(1), kind="fov",
                                              fov_range=(180.0, 220.0)),
    "unified_xi_gt_1": lambda: UnifiedCamera.from_fov(190.0, 140, 110, xi=1.3),
    "pinhole_off_centre": lambda: Pinhole(150.0, 160.0, 70.2, 50.9, 150, 110),
    "kb_off_centre": lambda: KannalaBrandt(100.0, 95.0, 80.3, 61.7, -0.05, 0.01, 0.0, 0.0, 170, 130),
}


@pytest.mark.parametrize("name", list(RAY_CAMERAS))
def test_pixel_rays_table_matches_unproject_in_float64(name):
    cam = RAY_CAMERAS[name]().to(dtype=torch.float64)
    rays, valid = radial_rays(cam)
    grid = pixel_grid(cam.width, cam.height, dtype=torch.float64)
    ref, ref_valid = cam.unproject(grid.expand(cam.batch_shape + grid.shape))
    assert torch.equal(valid, ref_valid) and valid.any()
    assert (rays - ref)[valid].abs().max() * max(cam.fx.max(), cam.fy.max()) < 1e-7  # in pixels
    axis = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    assert torch.isfinite(rays).all() and torch.equal(rays[~valid], axis.expand_as(rays[~valid]))
    assert torch.equal(pixel_rays(cam)[0], rays)  # pixel_rays takes the table


def test_pixel_rays_keep_the_per_pixel_path_for_cameras_with_gradients():
    fx = torch.tensor(100.0, dtype=torch.float64, requires_grad=True)
    fish = KannalaBrandt(fx, 100.0, 7.5, 5.5, -0.05, 0.0, 0.0, 0.0, 16, 12)
    assert radial_rays(fish) is None
    rays, valid = pixel_rays(fish)
    rays[valid][..., 0].sum().backward()
    assert fx.grad is not None and torch.isfinite(fx.grad)
