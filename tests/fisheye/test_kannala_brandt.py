"""Kannala-Brandt against OpenCV's cv2.fisheye and kornia, plus its branch and validity checks."""

import math

import cv2
import numpy as np
import pytest
import torch

from tokenadapt.fisheye import KannalaBrandt, pixel_grid, pixel_rays, turning_angle

# (fx, fy, cx, cy, k1, k2, k3, k4): mild, strong, and a real-calibration-like set.
CASES = [
    (300.0, 310.0, 259.3, 250.1, -0.05, 0.01, -0.002, 0.0003),
    (180.0, 180.0, 258.5, 258.5, -0.2, 0.02, 0.0, 0.0),
    (250.0, 251.0, 255.0, 262.0, 0.08, -0.02, 0.004, -0.0005),
]


def _cv(case):
    fx, fy, cx, cy, *k = case
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), np.array(k, dtype=np.float64)


def _rays(n, max_deg, seed=0):
    rng = np.random.default_rng(seed)
    theta = np.deg2rad(rng.uniform(0, max_deg, n))
    phi = rng.uniform(-np.pi, np.pi, n)
    return np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)


@pytest.mark.parametrize("case", CASES)
def test_project_matches_cv2_distort_points(case):
    cam = KannalaBrandt(*[torch.tensor(v, dtype=torch.float64) for v in case], width=518, height=518)
    rays = _rays(500, 80.0)
    K, D = _cv(case)
    expected = cv2.fisheye.distortPoints((rays[:, None, :2] / rays[:, None, 2:]), K, D)[:, 0]
    pixels, valid = cam.project(torch.from_numpy(rays))
    assert valid.all()
    np.testing.assert_allclose(pixels.numpy(), expected, atol=1e-6, rtol=0)


@pytest.mark.parametrize("case", CASES)
def test_unproject_matches_cv2_undistort_points(case):
    cam = KannalaBrandt(*[torch.tensor(v, dtype=torch.float64) for v in case], width=518, height=518)
    K, D = _cv(case)
    pixels = cam.project(torch.from_numpy(_rays(500, 80.0, seed=1)))[0].numpy()
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-13)
    expected = cv2.fisheye.undistortPoints(pixels[:, None], K, D, criteria=crit)[:, 0]
    rays, valid = cam.unproject(torch.from_numpy(pixels))
    assert valid.all()
    ok = np.abs(expected).max(-1) < 1e5  # OpenCV's failure marker is (-1e6, -1e6)
    assert ok.mean() > 0.99
    ours = (rays[:, :2] / rays[:, 2:]).numpy()
    # Compare in pixels: the normalized difference times the focal length.
    np.testing.assert_allclose(ours[ok] * case[0], expected[ok] * case[0], atol=1e-6, rtol=0)


def test_matches_kornia():
    kornia_kb = pytest.importorskip("kornia.geometry.camera")
    case = CASES[0]
    cam = KannalaBrandt(*[torch.tensor(v, dtype=torch.float64) for v in case], width=518, height=518)
    rays = torch.from_numpy(_rays(200, 80.0, seed=2))
    expected = kornia_kb.distort_points_kannala_brandt(rays[:, :2] / rays[:, 2:], torch.tensor(case, dtype=torch.float64))
    torch.testing.assert_close(cam.project(rays)[0], expected, atol=1e-6, rtol=0)


def test_roundtrip_float32_over_valid_region():
    cam = KannalaBrandt(165.0, 165.0, 258.5, 258.5, -0.05, 0.01, -0.002, 0.0003, 518, 518)  # ~198 deg
    rays, valid = pixel_rays(cam)
    assert rays.dtype == torch.float32 and valid.float().mean() > 0.99
    assert (rays[..., 2] < 0).any()  # beyond 180 degrees: rays behind the camera are valid
    pixels, valid_back = cam.project(rays)
    assert valid_back[valid].all()
    err = (pixels - pixel_grid(518, 518))[valid].norm(dim=-1)
    assert err.max() < 1e-4


def test_equidistant_fov_beyond_180():
    cam = KannalaBrandt.equidistant(200.0, 101, 101)
    edge = torch.tensor([[-0.5, 50.0], [100.5, 50.0]])
    rays, valid = cam.unproject(edge)
    assert valid.all()
    torch.testing.assert_close(torch.rad2deg(torch.acos(rays[:, 2])), torch.tensor([100.0, 100.0]))
    assert abs(float(cam.fov_deg()) - 200.0) < 1e-3


def test_turnover_pixels_are_invalid_where_opencv_answers_unflagged():
    # d(theta_d)/d(theta) = 1 - 0.9 theta^2 turns at theta = 1.054 rad, where theta_d peaks at 0.703.
    k = (-0.3, 0.0, 0.0, 0.0)
    cam = KannalaBrandt(200.0, 200.0, 250.0, 250.0, *k, width=501, height=501)
    assert math.isclose(float(turning_angle(*k)), 1 / math.sqrt(0.9), rel_tol=1e-9)
    peak = 200.0 * 0.7027
    pixels = torch.tensor([[250.0 + 0.6 * 200.0, 250.0], [250.0 + peak * 1.1, 250.0], [250.0 + 200.0 * 0.9, 250.0]])
    rays, valid = cam.unproject(pixels)
    assert valid.tolist() == [True, False, False]
    theta = torch.acos(rays[0, 2])
    assert theta < 1.054  # the increasing branch
    # OpenCV returns some point for the pixels with no preimage, without a flag.
    K, D = np.array([[200.0, 0, 250.0], [0, 200.0, 250.0], [0, 0, 1]]), np.array(k)
    cv_out = cv2.fisheye.undistortPoints(pixels.numpy()[:, None].astype(np.float64), K, D)[:, 0]
    assert np.isfinite(cv_out).all()


def test_rejects_non_monotonic_polynomial_with_the_turning_angle():
    with pytest.raises(ValueError, match=r"k1=-0\.3.*stop increasing at theta=60\.4"):
        KannalaBrandt(200.0, 200.0, 250.0, 250.0, -0.3, 0.0, 0.0, 0.0, 501, 501, max_theta=1.2)
    batched = torch.tensor([-0.01, -0.3])
    with pytest.raises(ValueError, match="batch index 1"):
        KannalaBrandt(200.0, 200.0, 250.0, 250.0, batched, 0.0, 0.0, 0.0, 501, 501, max_theta=1.2)


def test_gradcheck_float64():
    pts = torch.tensor([[0.3, -0.2, 1.0], [0.5, 0.4, -0.3], [1e-3, 0.0, 2.0]], dtype=torch.float64, requires_grad=True)
    params = torch.tensor([300.0, 280.0, -0.05, 0.01], dtype=torch.float64, requires_grad=True)

    def project(p, x):
        cam = KannalaBrandt(p[0], p[1], 250.0, 240.0, p[2], p[3], 0.0, 0.0, 500, 480)
        return cam.project(x)[0]

    def unproject(p, uv):
        cam = KannalaBrandt(p[0], p[1], 250.0, 240.0, p[2], p[3], 0.0, 0.0, 500, 480)
        return cam.unproject(uv)[0]

    assert torch.autograd.gradcheck(project, (params, pts))
    uv = torch.tensor([[100.0, 300.0], [450.0, 20.0], [250.5, 240.0]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(unproject, (params, uv))


def test_safe_on_axis():
    cam = KannalaBrandt(300.0, 300.0, 250.0, 250.0, -0.05, 0.01, 0.0, 0.0, 501, 501).to(dtype=torch.float64)
    pts = torch.tensor([[0.0, 0.0, 2.0]], dtype=torch.float64, requires_grad=True)
    px, valid = cam.project(pts)
    px.sum().backward()
    assert valid.all() and torch.isfinite(pts.grad).all()
    torch.testing.assert_close(px, torch.tensor([[250.0, 250.0]], dtype=torch.float64))
    uv = torch.tensor([[250.0, 250.0]], dtype=torch.float64, requires_grad=True)
    rays, valid = cam.unproject(uv)
    rays.sum().backward()
    assert valid.all() and torch.isfinite(uv.grad).all()
    torch.testing.assert_close(rays, torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64))
    # The origin and the backward axis have no pixel.
    assert cam.project(torch.tensor([[0.0, 0, 0], [0, 0, -1.0]], dtype=torch.float64))[1].tolist() == [False, False]


def test_max_theta_limits_the_valid_region():
    cam = KannalaBrandt.equidistant(180.0, 101, 101, max_theta=math.radians(60.0))
    pts = torch.tensor([[math.sin(math.radians(a)), 0.0, math.cos(math.radians(a))] for a in (59.0, 61.0)])
    assert cam.project(pts)[1].tolist() == [True, False]
    assert cam.unproject(cam.project(pts)[0])[1].tolist() == [True, False]


def test_from_paper_matches_opencv_form():
    cam = KannalaBrandt.from_paper(1.5, -0.3, 0.06, -0.003, 100.0, 50.0, 50.0, 101, 101)
    theta = 0.7
    r_paper = 100.0 * (1.5 * theta - 0.3 * theta**3 + 0.06 * theta**5 - 0.003 * theta**7)
    px = cam.project(torch.tensor([math.sin(theta), 0.0, math.cos(theta)], dtype=torch.float64))[0]
    assert abs(float(px[0]) - 50.0 - r_paper) < 1e-3
