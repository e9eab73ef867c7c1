"""Warps: agreement with cv2.fisheye.initUndistortRectifyMap, warp-then-undo identity, modes, batches."""

import math

import cv2
import numpy as np
import pytest
import torch

from tokenadapt.fisheye import (
    KannalaBrandt,
    Pinhole,
    WarpGrid,
    fisheye_to_perspective,
    perspective_to_fisheye,
    sample_fisheye_cameras,
    warp_grid,
)


def _smooth_image(c, h, w):
    v, u = torch.meshgrid(torch.linspace(0, 1, h), torch.linspace(0, 1, w), indexing="ij")
    chans = [0.5 + 0.25 * torch.sin(2 * math.pi * (1.5 + i) * u) * torch.cos(2 * math.pi * (1.0 + i) * v)
             + 0.2 * u * v for i in range(c)]
    return torch.stack(chans)


def test_grid_matches_cv2_init_undistort_rectify_map():
    fx, fy, cx, cy, k = 200.0, 205.0, 259.0, 257.5, (-0.08, 0.01, -0.002, 0.0003)
    fish = KannalaBrandt(*[torch.tensor(v, dtype=torch.float64) for v in (fx, fy, cx, cy, *k)], width=518, height=518)
    pin = Pinhole(*[torch.tensor(v, dtype=torch.float64) for v in (300.0, 300.0, 258.5, 258.5)], 518, 518)
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    P = np.array([[300.0, 0, 258.5], [0, 300.0, 258.5], [0, 0, 1]])
    map_x, map_y = cv2.fisheye.initUndistortRectifyMap(K, np.array(k), np.eye(3), P, (518, 518), cv2.CV_32FC1)
    grid = WarpGrid(fish, pin)
    assert grid.valid.all()
    # OpenCV only writes float32 maps: the tolerance is their rounding (half an ulp at ~518 px).
    np.testing.assert_allclose(grid.pixels[..., 0].numpy(), map_x, atol=6e-5, rtol=0)
    np.testing.assert_allclose(grid.pixels[..., 1].numpy(), map_y, atol=6e-5, rtol=0)


def test_warp_then_undo_is_identity_inside_valid_region():
    src = Pinhole.from_fov(70.0, 518, 518)
    fish = KannalaBrandt(290.0, 290.0, 258.5, 258.5, -0.05, -0.01, -0.01, -0.01, 518, 518)  # mild
    image = _smooth_image(3, 518, 518)[None]
    fisheye, valid = perspective_to_fisheye(image, src, fish)
    back, valid_back = fisheye_to_perspective(fisheye, fish, src, mode="bilinear", valid=valid)
    assert valid_back.float().mean() > 0.8
    mse = ((back - image) ** 2).mean(1)[valid_back].mean()
    assert 10 * torch.log10(1.0 / mse) >= 35.0


def test_sampled_fill_and_fit_cameras():
    src = Pinhole.from_fov(70.0, 96, 80)
    fill = sample_fisheye_cameras(4, src, torch.Generator().manual_seed(1), fit="fill")
    assert WarpGrid(src, fill).valid.all()  # every fisheye pixel reads inside the source
    fit = sample_fisheye_cameras(4, src, torch.Generator().manual_seed(1), fit="fit")
    assert WarpGrid(fit, src).valid.all()  # every source pixel lands inside the fisheye frame
    assert not WarpGrid(src, fit).valid.all()  # and the fisheye frame has an empty border


def test_gradients_flow_to_maps():
    fish, pin = KannalaBrandt.equidistant(120.0, 12, 10), Pinhole.from_fov(90.0, 12, 10)
    fish, pin = fish.to(dtype=torch.float64), pin.to(dtype=torch.float64)
    maps = torch.rand(2, 10, 12, dtype=torch.float64, requires_grad=True)
    mask = torch.rand(2, 10, 12) > 0.2
    for mode in ("nearest", "bilinear", "masked_bilinear"):
        assert torch.autograd.gradcheck(
            lambda m, mode=mode: fisheye_to_perspective(m, fish, pin, mode=mode, valid=mask)[0], (maps,))


def test_masked_bilinear_never_blends_invalid_values():
    fish, pin = KannalaBrandt.equidistant(150.0, 64, 48), Pinhole.from_fov(100.0, 64, 48)
    depth = torch.full((1, 48, 64), 2.0)
    valid = torch.zeros(1, 48, 64, dtype=torch.bool)
    valid[:, :, :32] = True
    depth[~valid] = 1e6
    for mode in ("masked_bilinear", "nearest", "bilinear"):
        out, ok = fisheye_to_perspective(depth, fish, pin, mode=mode, valid=valid)
        assert ok.any() and torch.allclose(out[ok], torch.tensor(2.0)), mode
        assert (out[~ok] == 0).all()


def test_nearest_returns_input_values():
    src, dst = Pinhole.from_fov(90.0, 40, 30), KannalaBrandt.equidistant(100.0, 40, 30)
    img = torch.randint(0, 5, (2, 30, 40)).float()
    out, ok = fisheye_to_perspective(img, dst, src, mode="nearest")
    assert set(out[ok].unique().tolist()) <= set(img.unique().tolist())


def test_batched_cameras_warp_each_sample_with_its_own():
    src = Pinhole.from_fov(70.0, 48, 40)
    cams = sample_fisheye_cameras(3, src, torch.Generator().manual_seed(0))
    images = torch.rand(3, 2, 40, 48)
    out, ok = perspective_to_fisheye(images, src, cams)
    assert out.shape == (3, 2, 40, 48) and ok.shape == (3, 40, 48)
    one = KannalaBrandt(**{n: p[1] for n, p in cams.params().items()}, width=48, height=40)
    torch.testing.assert_close(out[1], perspective_to_fisheye(images[1], src, one)[0])
    with pytest.raises(ValueError, match="batch of 2"):
        perspective_to_fisheye(images[:2], src, cams)


def test_unbatched_inputs_and_cache():
    src, dst = Pinhole.from_fov(90.0, 20, 16), KannalaBrandt.equidistant(120.0, 20, 16)
    out, ok = perspective_to_fisheye(torch.rand(3, 16, 20), src, dst)
    assert out.shape == (3, 16, 20) and ok.shape == (16, 20)
    assert warp_grid(src, dst) is warp_grid(src, dst)
    assert warp_grid(src, dst) is not warp_grid(src, dst.to(dtype=torch.float64))


def test_errors():
    src, dst = Pinhole.from_fov(90.0, 20, 16), KannalaBrandt.equidistant(120.0, 20, 16)
    with pytest.raises(ValueError, match=r"expected \(N, C, 16, 20\)"):
        perspective_to_fisheye(torch.rand(1, 3, 16, 21), src, dst)
    with pytest.raises(ValueError, match="mode"):
        perspective_to_fisheye(torch.rand(1, 3, 16, 20), src, dst, mode="cubic")
    with pytest.raises(ValueError, match="bool mask"):
        fisheye_to_perspective(torch.rand(1, 16, 20), dst, src, valid=torch.ones(1, 16, 20))
    with pytest.raises(TypeError, match="Camera"):
        WarpGrid(src, "fisheye")


@pytest.mark.parametrize("mode", ["bilinear", "nearest", "masked_bilinear"])
def test_invalid_pixels_get_fill_and_borders_replicate(mode):
    src = Pinhole.from_fov(70.0, 40, 30)
    fit = sample_fisheye_cameras(2, src, torch.Generator().manual_seed(3), fit="fit")  # an empty border
    warp = WarpGrid(src, fit)
    x = 1 + torch.rand(2, 2, 30, 40)
    for fill in (0.0, -7.0):
        out, valid = warp.apply(x, mode, fill=fill)
        assert (~valid).any() and torch.all(out[:, :, ~valid[0]][0] == fill)
        assert torch.all(out[valid[:, None].expand_as(out)] >= 1)  # valid pixels read real values only
    # Between the outer pixel centres and the image edge the border value is replicated (cv2 BORDER_REPLICATE).
    src, edge = Pinhole(40.0, 40.0, 19.5, 14.5, 40, 30), Pinhole(40.0, 40.0, 19.5 + 0.4, 14.5, 40, 30)
    out, valid = WarpGrid(src, edge).apply(x, "bilinear")  # shifted 0.4 px: the first column reads u = -0.4
    assert valid[:, :, 0].all()
    torch.testing.assert_close(out[..., 0], x[..., 0], rtol=1e-5, atol=1e-5)


def _yaw(deg: float, dtype=torch.float64) -> torch.Tensor:
    a = math.radians(deg)
    return torch.tensor([[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0], [-math.sin(a), 0.0, math.cos(a)]], dtype=dtype)


def test_rotation_identity_matches_the_shared_axis_grid():
    src = Pinhole.from_fov(70.0, 24, 20).to(dtype=torch.float64)
    dst = KannalaBrandt.equidistant(150.0, 24, 20).to(dtype=torch.float64)
    plain, turned = WarpGrid(src, dst), WarpGrid(src, dst, torch.eye(3, dtype=torch.float64))
    assert torch.equal(plain.valid, turned.valid)
    torch.testing.assert_close(turned.pixels[turned.valid], plain.pixels[plain.valid], atol=1e-6, rtol=0)


def test_rotation_moves_the_axis_where_trigonometry_says():
    # A pinhole looking 20 degrees to the right of another: its centre pixel reads the source at
    # cx + f * tan(20 deg) (written here from the pinhole formula, not from the library).
    cam = Pinhole.from_fov(90.0, 41, 41).to(dtype=torch.float64)
    grid = WarpGrid(cam, cam, _yaw(20.0))
    f = 20.5 / math.tan(math.radians(45.0))
    u, v = grid.pixels[20, 20].tolist()
    assert u == pytest.approx(20.0 + f * math.tan(math.radians(20.0)), abs=1e-6) and v == pytest.approx(20.0, abs=1e-9)


def test_rotated_synthesis_and_undo_round_trip():
    src = Pinhole.from_fov(70.0, 32, 32)
    fish = KannalaBrandt.equidistant(180.0, 32, 32)
    rot = torch.stack([_yaw(40.0, torch.float32), _yaw(-40.0, torch.float32)])  # (2, 3, 3)
    images = torch.linspace(0, 1, 32).expand(2, 3, 32, 32).contiguous()
    out, valid = perspective_to_fisheye(images, src, fish, rotation=rot)
    # the fisheye looks 40 degrees right of the source, so the source lands left of its axis (and
    # right of it for the -40 degree sample)
    assert valid[0, :, :16].sum() > 2 * valid[0, :, 16:].sum()
    assert valid[1, :, 16:].sum() > 2 * valid[1, :, :16].sum()
    back, back_valid = fisheye_to_perspective(out, fish, src, rotation=rot.transpose(-1, -2), valid=valid)
    inner = back_valid & (torch.arange(32) > 2) & (torch.arange(32) < 29)[:, None]
    assert inner.sum() > 100
    err = (back[:, 0][inner] - images[:, 0][inner]).abs()
    assert err.median() < 0.005 and (err < 0.03).float().mean() > 0.95  # resampled twice; edges blur


def test_bad_rotations_are_refused():
    cam = Pinhole.from_fov(60.0, 8, 8)
    with pytest.raises(ValueError, match=r"expected \(3, 3\) or \(B, 3, 3\)"):
        WarpGrid(cam, cam, torch.eye(4))
    with pytest.raises(ValueError, match="not orthonormal"):
        WarpGrid(cam, cam, 2 * torch.eye(3))
    two = sample_fisheye_cameras(2, cam, torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match="3 matrices for a batch of 2"):
        WarpGrid(cam, two, torch.eye(3).expand(3, 3, 3))
