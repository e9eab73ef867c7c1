"""The unified camera with MEI distortion against OpenCV's cv2.omnidir and KITTI-360's projection formulas."""

import math

import cv2
import numpy as np
import pytest
import torch

from tokenadapt.fisheye import UnifiedCamera, pixel_grid, pixel_rays

# (fx, fy, cx, cy, xi, k1, k2, p1, p2): xi < 1; a KITTI-360-like xi > 1 with a strong k2; negative k1.
CASES = [
    (300.0, 305.0, 250.0, 240.0, 0.8, 0.05, -0.02, 1e-3, -5e-4),
    (700.0, 702.0, 700.5, 699.0, 2.2, 0.017, 1.65, 4e-4, 4e-4),
    (250.0, 250.0, 260.0, 250.0, 1.3, -0.1, 0.03, -2e-3, 1e-3),
]
SIZE = 1400


def _camera(case, **overrides):
    names = ("fx", "fy", "cx", "cy", "xi", "k1", "k2", "p1", "p2")
    values = dict(zip(names, case)) | overrides
    return UnifiedCamera(**{n: torch.tensor(v, dtype=torch.float64) for n, v in values.items()},
                         width=SIZE, height=SIZE)


def _points(n, max_deg, seed=0):
    rng = np.random.default_rng(seed)
    theta = np.deg2rad(rng.uniform(0, max_deg, n))
    phi = rng.uniform(-np.pi, np.pi, n)
    unit = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)
    return unit * rng.uniform(1.0, 20.0, (n, 1))


def _cv(case):
    fx, fy, cx, cy, xi, *d = case
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), np.array([d], dtype=np.float64), xi


@pytest.mark.parametrize("case", CASES)
def test_project_matches_cv2_omnidir(case):
    cam = _camera(case)
    pts = _points(500, 88.0)
    K, D, xi = _cv(case)
    expected = cv2.omnidir.projectPoints(pts[:, None], np.zeros(3), np.zeros(3), K, xi, D)[0][:, 0]
    pixels, valid = cam.project(torch.from_numpy(pts))
    assert valid.all()
    np.testing.assert_allclose(pixels.numpy(), expected, atol=1e-6, rtol=0)


@pytest.mark.parametrize("case", CASES)
def test_unproject_matches_cv2_omnidir(case):
    cam = _camera(case)
    K, D, xi = _cv(case)
    pixels = cam.project(torch.from_numpy(_points(500, 85.0, seed=1)))[0].numpy()
    # OpenCV returns the ray on the z = 1 plane, so only rays in front of the camera compare.
    expected = cv2.omnidir.undistortPoints(pixels[:, None], K, D, np.array([[xi]]), np.eye(3))[:, 0]
    rays, valid = cam.unproject(torch.from_numpy(pixels))
    assert valid.all()
    ours = (rays[:, :2] / rays[:, 2:]).numpy()
    np.testing.assert_allclose(ours * case[0], expected * case[0], atol=1e-6, rtol=0)


def _kitti360_cam2image(points, xi, k1, k2, gamma1, gamma2, u0, v0):
    """KITTI-360's documented fisheye projection (CameraFisheye.cam2image), re-derived: unit sphere,
    division by z + xi, radial factor 1 + k1 rho^2 + k2 rho^4 (no tangential terms), then gamma, u0."""
    norm = np.sqrt((points ** 2).sum(-1))
    xs, ys, zs = (points / norm[:, None]).T
    x, y = xs / (zs + xi), ys / (zs + xi)
    rho2 = x * x + y * y
    factor = 1 + k1 * rho2 + k2 * rho2 * rho2
    return np.stack([gamma1 * x * factor + u0, gamma2 * y * factor + v0], -1), norm * np.sign(zs)


@pytest.mark.parametrize("case", CASES[1:])
def test_project_matches_kitti360_formulas(case):
    fx, fy, cx, cy, xi, k1, k2, *_ = case
    cam = _camera(case, p1=0.0, p2=0.0)  # the toolkit drops p1, p2
    pts = _points(400, 110.0 if xi > 1 else 88.0, seed=2)  # past 90 degrees for xi > 1
    expected, _ = _kitti360_cam2image(pts, xi, k1, k2, fx, fy, cx, cy)
    pixels, valid = cam.project(torch.from_numpy(pts))
    assert valid.all()
    np.testing.assert_allclose(pixels.numpy(), expected, atol=1e-6, rtol=0)
    # With p1, p2 the two differ, by the tangential term only.
    full = _camera(case).project(torch.from_numpy(pts))[0].numpy()
    assert np.abs(full - expected).max() > 1e-3


@pytest.mark.parametrize("case", CASES)
def test_whole_image_roundtrip_float64(case):
    cam = _camera(case)
    assert not cam.radial  # p1, p2 != 0: per-pixel path
    rays, valid = pixel_rays(cam)
    assert valid.sum() > 100_000  # of 1.96 M pixels; the rest lie past the turning radius or the lift limit
    torch.testing.assert_close(rays.norm(dim=-1)[valid], torch.ones(int(valid.sum()), dtype=torch.float64))
    pixels, valid_back = cam.project(rays)
    assert valid_back[valid].all()
    assert (pixels - pixel_grid(SIZE, SIZE, dtype=torch.float64))[valid].norm(dim=-1).max() < 1e-9


def test_beyond_90_degrees_for_xi_above_1():
    cam = _camera(CASES[1])
    pts = torch.tensor([[math.sin(t), 0.0, math.cos(t)] for t in np.deg2rad([60.0, 100.0, 115.0])],
                       dtype=torch.float64)
    pixels, valid = cam.project(pts)
    assert valid.all()  # the limit is z_s > -1 / xi, 117 degrees for xi = 2.2
    assert not cam.project(torch.tensor([math.sin(2.1), 0.0, math.cos(2.1)], dtype=torch.float64))[1]
    rays, ok = cam.unproject(pixels)
    assert ok.all() and rays[1:, 2].lt(0).all()
    torch.testing.assert_close(rays, pts, atol=1e-12, rtol=0)


def test_zero_distortion_is_the_closed_form():
    base = UnifiedCamera(150.0, 152.0, 99.5, 79.5, torch.tensor(1.2, dtype=torch.float64), 200, 160)
    zeros = {n: torch.zeros((), dtype=torch.float64, requires_grad=True) for n in ("k1", "k2", "p1", "p2")}
    iterative = UnifiedCamera(150.0, 152.0, 99.5, 79.5, 1.2, 200, 160, **zeros)  # gradients force the solver
    grid = pixel_grid(200, 160, dtype=torch.float64)
    (r0, v0), (r1, v1) = base.unproject(grid), iterative.unproject(grid)
    assert torch.equal(v0, v1)
    torch.testing.assert_close(r1.detach()[v0], r0[v0], atol=1e-12, rtol=0)
    torch.testing.assert_close(iterative.project(r0)[0].detach(), base.project(r0)[0], atol=1e-12, rtol=0)


def test_radial_distortion_keeps_the_fast_table():
    cam = UnifiedCamera(150.0, 150.0, 99.5, 79.5, 1.2, 200, 160, k1=0.1, k2=-0.01).to(dtype=torch.float64)
    assert cam.radial
    fast, valid = pixel_rays(cam)
    exact, valid_exact = cam.unproject(pixel_grid(200, 160, dtype=torch.float64))
    assert torch.equal(valid, valid_exact)
    torch.testing.assert_close(fast[valid], exact[valid], atol=1e-8, rtol=0)


def test_validity_ends_at_the_turning_radius():
    # r (1 - r^2 / 3): turns at r = 1, where the distorted radius is 2/3.
    cam = UnifiedCamera(100.0, 100.0, 0.0, 0.0, 0.0, 10, 10, k1=-1 / 3).to(dtype=torch.float64)
    pts = torch.tensor([[0.9, 0.0, 1.0], [1.1, 0.0, 1.0]], dtype=torch.float64)
    assert cam.project(pts)[1].tolist() == [True, False]
    pixels = torch.tensor([[60.0, 0.0], [66.0, 0.0], [67.5, 0.0]], dtype=torch.float64)
    rays, valid = cam.unproject(pixels)
    assert valid.tolist() == [True, True, False]
    back = cam.project(rays[:2])[0]
    torch.testing.assert_close(back, pixels[:2], atol=1e-9, rtol=0)


def test_batched_distortion():
    k1 = torch.tensor([0.0, 0.05, 0.1], dtype=torch.float64)
    cam = UnifiedCamera(300.0, 300.0, 250.0, 240.0, 0.9, 500, 480, k1=k1, p1=1e-3)
    assert cam.batch_shape == (3,)
    pts = torch.from_numpy(_points(20, 70.0)).expand(3, 20, 3)
    pixels, valid = cam.project(pts)
    assert valid.all()
    one = UnifiedCamera(300.0, 300.0, 250.0, 240.0, 0.9, 500, 480, k1=0.1, p1=1e-3).to(dtype=torch.float64)
    torch.testing.assert_close(pixels[2], one.project(pts[2])[0])
    rays, ok = cam.unproject(pixels)
    assert ok.all()
    torch.testing.assert_close(rays, pts / pts.norm(dim=-1, keepdim=True), atol=1e-12, rtol=0)


def test_gradcheck_through_the_iterative_inverse():
    params = {n: torch.tensor(v, dtype=torch.float64) for n, v in zip(("k1", "k2", "p1", "p2"), CASES[0][5:])}
    cam = UnifiedCamera(*[torch.tensor(v, dtype=torch.float64) for v in CASES[0][:5]], SIZE, SIZE, **params)
    uv = torch.tensor([[260.0, 250.0], [400.0, 100.0]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: cam.unproject(x)[0], (uv,))
    k1 = torch.tensor(0.05, dtype=torch.float64, requires_grad=True)

    def rays_of(k):
        return UnifiedCamera(300.0, 305.0, 250.0, 240.0, 0.8, SIZE, SIZE, k1=k, p1=1e-3).unproject(uv.detach())[0]

    assert torch.autograd.gradcheck(rays_of, (k1,))


def test_distortion_errors():
    with pytest.raises(ValueError, match="k2"):
        UnifiedCamera(1.0, 1.0, 0.0, 0.0, 1.0, 10, 10, k2=float("nan"))
    with pytest.raises(TypeError, match="p1"):
        UnifiedCamera(1.0, 1.0, 0.0, 0.0, 1.0, 10, 10, p1="0.1")
