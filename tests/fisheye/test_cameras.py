"""Every camera model: one test body, a list of cases (round trip, batches, gradients, errors)."""

import math

import cv2
import numpy as np
import pytest
import torch

from tokenadapt.fisheye import BrownConrady, KannalaBrandt, Pinhole, UnifiedCamera, pixel_grid, pixel_rays

FACTORIES = {
    "pinhole": lambda: Pinhole(300.0, 310.0, 100.3, 80.7, 200, 160),
    "kannala_brandt": lambda: KannalaBrandt(90.0, 92.0, 99.5, 79.5, -0.05, 0.01, -0.002, 0.0003, 200, 160),
    "unified": lambda: UnifiedCamera(150.0, 152.0, 99.5, 79.5, 0.9, 200, 160),
    "unified_xi_gt_1": lambda: UnifiedCamera(250.0, 250.0, 99.5, 79.5, 1.6, 200, 160),
    "unified_mei": lambda: UnifiedCamera(150.0, 152.0, 99.5, 79.5, 0.9, 200, 160, k1=0.05, k2=-0.01, p1=1e-3,
                                         p2=-5e-4),
    "brown_conrady": lambda: BrownConrady(300.0, 310.0, 100.3, 80.7, 200, 160, k1=0.02, k2=0.001, k3=0.0,
                                          p1=1e-3, p2=-2e-3),
}
NAMES = list(FACTORIES)


def _batched(name, b):
    """A batch of ``b`` cameras: the base camera with focal lengths scaled per sample."""
    cam = FACTORIES[name]()
    params = {n: p.expand(b).clone() for n, p in cam.params().items()}
    params["fx"] = params["fx"] * torch.linspace(0.9, 1.1, b)
    params["fy"] = params["fy"] * torch.linspace(0.9, 1.1, b)
    return type(cam)(**params, width=cam.width, height=cam.height)


@pytest.mark.parametrize("name", NAMES)
def test_roundtrip_float32(name):
    cam = FACTORIES[name]()
    rays, valid = pixel_rays(cam)
    assert valid.any()
    torch.testing.assert_close(rays.norm(dim=-1)[valid], torch.ones(int(valid.sum())))
    pixels, valid_back = cam.project(rays)
    assert valid_back[valid].all()
    assert (pixels - pixel_grid(cam.width, cam.height))[valid].norm(dim=-1).max() < 1e-4


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("batch", [None, 1, 3])
def test_batch_cardinality(name, batch):
    cam = FACTORIES[name]() if batch is None else _batched(name, batch)
    lead = () if batch is None else (batch,)
    assert cam.batch_shape == lead
    pts = torch.randn(*lead, 5, 7, 3, generator=torch.Generator().manual_seed(0)) + torch.tensor([0.0, 0.0, 3.0])
    pixels, valid = cam.project(pts)
    assert pixels.shape == lead + (5, 7, 2) and valid.shape == lead + (5, 7)
    rays, valid = cam.unproject(pixels)
    assert rays.shape == lead + (5, 7, 3)
    torch.testing.assert_close(rays, pts / pts.norm(dim=-1, keepdim=True), atol=1e-5, rtol=0)
    if batch == 3:  # sample i uses camera i
        one = type(cam)(**{n: p[2] for n, p in cam.params().items()}, width=cam.width, height=cam.height)
        torch.testing.assert_close(cam.project(pts)[0][2], one.project(pts[2])[0])


@pytest.mark.parametrize("name", NAMES)
def test_gradcheck_float64(name):
    cam = FACTORIES[name]().to(dtype=torch.float64)
    pts = torch.tensor([[0.2, -0.1, 1.0], [-0.3, 0.25, 1.5]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: cam.project(x)[0], (pts,))
    uv = cam.project(pts)[0].detach().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: cam.unproject(x)[0], (uv,))


@pytest.mark.parametrize("name", NAMES)
def test_to_returns_a_new_camera(name):
    cam = FACTORIES[name]()
    cam64 = cam.to(dtype=torch.float64)
    assert cam64 is not cam and cam64.dtype == torch.float64 and cam.dtype == torch.float32
    assert (cam64.width, cam64.height) == (cam.width, cam.height)


@pytest.mark.parametrize("name", NAMES)
def test_shape_errors(name):
    cam = FACTORIES[name]()
    with pytest.raises(ValueError, match=r"expected \(\.\.\., 3\)"):
        cam.project(torch.zeros(4, 2))
    with pytest.raises(ValueError, match=r"expected \(\.\.\., 2\)"):
        cam.unproject(torch.zeros(4, 3))
    with pytest.raises(TypeError, match="floating"):
        cam.unproject(torch.zeros(4, 2, dtype=torch.int64))
    with pytest.raises(ValueError, match="batch of 3"):
        _batched(name, 3).project(torch.zeros(2, 5, 3))


def test_parameter_errors():
    with pytest.raises(ValueError, match="fx"):
        Pinhole(-1.0, 1.0, 0.0, 0.0, 10, 10)
    with pytest.raises(ValueError, match="width"):
        Pinhole(1.0, 1.0, 0.0, 0.0, 0, 10)
    with pytest.raises(ValueError, match="batch size"):
        Pinhole(torch.ones(2), torch.ones(3), 0.0, 0.0, 10, 10)
    with pytest.raises(ValueError, match=r"expected \(\) or \(B,\)"):
        Pinhole(torch.ones(2, 2), 1.0, 0.0, 0.0, 10, 10)
    with pytest.raises(TypeError, match="fx"):
        Pinhole("1", 1.0, 0.0, 0.0, 10, 10)
    with pytest.raises(ValueError, match="xi"):
        UnifiedCamera(1.0, 1.0, 0.0, 0.0, -0.5, 10, 10)
    with pytest.raises(ValueError, match="max_theta"):
        KannalaBrandt(1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 10, 10, max_theta=4.0)


def test_pinhole_matches_cv2_project_points():
    cam = Pinhole(*[torch.tensor(v, dtype=torch.float64) for v in (300.0, 310.0, 100.3, 80.7)], 200, 160)
    pts = np.random.default_rng(0).normal(size=(50, 3)) + [0, 0, 4.0]
    K = np.array([[300.0, 0, 100.3], [0, 310.0, 80.7], [0, 0, 1]])
    expected = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, None)[0][:, 0]
    np.testing.assert_allclose(cam.project(torch.from_numpy(pts))[0].numpy(), expected, atol=1e-6, rtol=0)
    assert not cam.project(torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64))[1]


def test_unified_special_cases():
    # xi = 1 is the stereographic projection: m = sin(theta) / (cos(theta) + 1) = tan(theta / 2).
    cam = UnifiedCamera(100.0, 100.0, 0.0, 0.0, 1.0, 10, 10).to(dtype=torch.float64)
    for theta in (0.3, 1.2, 2.5):
        px = cam.project(torch.tensor([math.sin(theta), 0.0, math.cos(theta)], dtype=torch.float64))[0]
        assert abs(float(px[0]) - 100.0 * math.tan(theta / 2)) < 1e-9
    # xi = 0 is a pinhole.
    pin, uni = Pinhole(100.0, 90.0, 5.0, 4.0, 10, 10), UnifiedCamera(100.0, 90.0, 5.0, 4.0, 0.0, 10, 10)
    pts = torch.tensor([[0.3, -0.2, 1.0], [1.0, 2.0, 3.0]])
    torch.testing.assert_close(pin.project(pts)[0], uni.project(pts)[0])
    # xi > 1: pixels beyond r^2 = 1 / (xi^2 - 1) have no ray, points beyond z_s = -1 / xi are invalid.
    wide = UnifiedCamera(100.0, 100.0, 0.0, 0.0, 2.0, 10, 10)
    assert wide.unproject(torch.tensor([[50.0, 0.0], [60.0, 0.0]]))[1].tolist() == [True, False]
    assert wide.project(torch.tensor([[1.0, 0.0, -0.4], [1.0, 0.0, -0.7]]))[1].tolist() == [True, False]
    assert abs(float(UnifiedCamera.from_fov(180.0, 64, 64).fov_deg()) - 180.0) < 1e-3


BROWN_CASES = [  # (fx, fy, cx, cy, k1, k2, p1, p2, k3): barrel, pincushion, radial only
    (300.0, 310.0, 100.3, 80.7, -0.2, 0.05, 1e-3, -2e-3, -0.01),
    (500.0, 500.0, 320.0, 240.0, 0.1, 0.02, -5e-4, 1e-3, 0.0),
    (400.0, 400.0, 319.5, 239.5, -0.05, 0.0, 0.0, 0.0, 0.0),
]


@pytest.mark.parametrize("case", BROWN_CASES)
def test_brown_conrady_matches_cv2(case):
    fx, fy, cx, cy, k1, k2, p1, p2, k3 = case
    cam = BrownConrady(*[torch.tensor(v, dtype=torch.float64) for v in (fx, fy, cx, cy)], 640, 480,
                       **{n: torch.tensor(v, dtype=torch.float64) for n, v in
                          dict(k1=k1, k2=k2, k3=k3, p1=p1, p2=p2).items()})
    K, D = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), np.array([k1, k2, p1, p2, k3])
    pts = np.random.default_rng(0).uniform(-0.5, 0.5, (300, 3)) + [0, 0, 1.5]
    expected = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, D)[0][:, 0]
    pixels, valid = cam.project(torch.from_numpy(pts))
    assert valid.all()
    np.testing.assert_allclose(pixels.numpy(), expected, atol=1e-6, rtol=0)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-15)
    normalized = cv2.undistortPoints(expected[:, None], K, D, criteria=crit)[:, 0]
    rays, ok = cam.unproject(torch.from_numpy(expected))
    assert ok.all()
    np.testing.assert_allclose((rays[:, :2] / rays[:, 2:]).numpy() * fx, normalized * fx, atol=1e-6, rtol=0)
    assert cam.radial == (p1 == p2 == 0)


def test_brown_conrady_validity_and_pinhole_case():
    cam = BrownConrady(100.0, 100.0, 0.0, 0.0, 10, 10, k1=-1 / 3).to(dtype=torch.float64)  # turns at r = 1
    assert cam.project(torch.tensor([[0.9, 0.0, 1.0], [1.1, 0.0, 1.0], [0.1, 0.0, -1.0]],
                                    dtype=torch.float64))[1].tolist() == [True, False, False]
    assert cam.unproject(torch.tensor([[66.0, 0.0], [67.5, 0.0]], dtype=torch.float64))[1].tolist() == [True, False]
    pts = torch.tensor([[0.3, -0.2, 1.0], [1.0, 2.0, 3.0]])
    torch.testing.assert_close(BrownConrady(100.0, 90.0, 5.0, 4.0, 10, 10).project(pts)[0],
                               Pinhole(100.0, 90.0, 5.0, 4.0, 10, 10).project(pts)[0])
    with pytest.raises(ValueError, match="k3"):
        BrownConrady(1.0, 1.0, 0.0, 0.0, 10, 10, k3=float("inf"))
