"""Depth conversions against ray-cast geometry."""

import math

import pytest
import torch

from tokenadapt.fisheye import (
    KannalaBrandt,
    Pinhole,
    depth_to_disparity,
    disparity_to_depth,
    pixel_rays,
    raydist_to_zdepth,
    zdepth_to_raydist,
)


def test_plane_depths():
    # A fronto-parallel plane at z = 2 seen by a pinhole: z-depth is 2 everywhere, ray distance 2 / cos.
    cam = Pinhole.from_fov(90.0, 9, 7)
    rays, _ = pixel_rays(cam)
    dist, valid = zdepth_to_raydist(torch.full((7, 9), 2.0), cam)
    assert valid.all()
    torch.testing.assert_close(dist, 2.0 / rays[..., 2])
    z, valid = raydist_to_zdepth(dist, cam)
    torch.testing.assert_close(z, torch.full((7, 9), 2.0))


def test_beyond_90_degrees():
    cam = KannalaBrandt.equidistant(200.0, 11, 11)
    z, valid = raydist_to_zdepth(torch.ones(2, 11, 11), cam)
    assert valid.all() and (z[:, 5, 0] < 0).all()  # behind the camera
    # Pixel 0's centre is 5 of the 5.5 px to the edge, which sits at 100 degrees.
    theta = math.radians(100.0 * 5 / 5.5)
    torch.testing.assert_close(z[0, 5, 0], torch.tensor(math.cos(theta)), atol=1e-6, rtol=0)
    dist, valid = zdepth_to_raydist(z, cam)
    assert valid.all()
    torch.testing.assert_close(dist, torch.ones(2, 11, 11))
    # A positive z-depth on a backward ray is no point at all.
    assert not zdepth_to_raydist(-z, cam)[1][0, 5, 0]


def test_disparity_and_errors():
    disp, valid = depth_to_disparity(torch.tensor([0.5, 4.0, -1.0]), scale=2.0)
    assert disp.tolist() == [4.0, 0.5, 0.0] and valid.tolist() == [True, True, False]
    depth, _ = disparity_to_depth(disp[:2], scale=2.0)
    assert depth.tolist() == [0.5, 4.0]
    with pytest.raises(ValueError, match=r"\(H, W\) or \(B, H, W\)"):
        zdepth_to_raydist(torch.ones(5, 5), Pinhole.from_fov(90.0, 6, 5))
