"""Random fisheye cameras: reproducibility, the paper's ranges, monotonicity, the fov option."""

import math

import pytest
import torch

from tokenadapt.fisheye import KannalaBrandt, Pinhole, sample_fisheye_cameras, turning_angle

SRC = Pinhole(419.9, 419.9, 258.5, 258.5, 518, 518)  # NYUv2's intrinsics scaled to 518 px


def test_reproducible_with_generator():
    a = sample_fisheye_cameras(5, SRC, torch.Generator().manual_seed(3))
    b = sample_fisheye_cameras(5, SRC, torch.Generator().manual_seed(3))
    c = sample_fisheye_cameras(5, SRC, torch.Generator().manual_seed(4))
    for name in KannalaBrandt.param_names:
        torch.testing.assert_close(getattr(a, name), getattr(b, name))
    assert not torch.equal(a.k1, c.k1)


def test_paper_coefficients_in_range_and_monotonic_over_source():
    cams = sample_fisheye_cameras(32, SRC, torch.Generator().manual_seed(0))
    assert isinstance(cams, KannalaBrandt) and cams.batch_shape == (32,)
    k = torch.stack([cams.k1, cams.k2, cams.k3, cams.k4])
    assert ((k >= -1.0) & (k <= -0.01)).all()
    corner = float(SRC.max_angle())
    assert (turning_angle(*k) > corner).all()
    # Numerically: theta_d increases on a fine grid up to the corner angle.
    theta = torch.linspace(0, corner, 2000, dtype=torch.float64)[:, None]
    kd = k.double()
    td = theta * (1 + kd[0] * theta**2 + kd[1] * theta**4 + kd[2] * theta**6 + kd[3] * theta**8)
    assert (td.diff(dim=0) > 0).all()


def test_fov_kind():
    cams = sample_fisheye_cameras(8, SRC, torch.Generator().manual_seed(0), kind="fov", fov_range=(120.0, 200.0))
    fov = cams.fov_deg()
    assert ((fov >= 120.0 - 1e-3) & (fov <= 200.0 + 1e-3)).all()
    assert (cams.k1.abs() < 0.05).all()


def test_errors():
    with pytest.raises(ValueError, match="kind"):
        sample_fisheye_cameras(2, SRC, kind="random")
    with pytest.raises(ValueError, match="n=0"):
        sample_fisheye_cameras(0, SRC)
    with pytest.raises(TypeError, match="unbatched Pinhole"):
        sample_fisheye_cameras(2, KannalaBrandt.equidistant(180.0, 10, 10))
    wide = Pinhole.from_fov(170.0, 64, 64)
    with pytest.raises(ValueError, match="narrow coeff_range"):
        sample_fisheye_cameras(2, wide, torch.Generator().manual_seed(0), max_rounds=2)
    assert math.isfinite(float(SRC.max_angle()))
