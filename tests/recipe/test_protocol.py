"""The protocol's geometry and settings: ray angles, depth conversion, options and their errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from tokenadapt.fisheye import KannalaBrandt, Pinhole, UnifiedCamera
from tokenadapt.recipe.protocol import (
    DEFAULT_ANGLE_BINS,
    ScoreOptions,
    angle_bin_labels,
    default_depth,
    pixel_angles,
    to_depth,
)


def _equidistant_theta(width: int, height: int, fov_deg: float) -> np.ndarray:
    # Independently of the library: an equidistant lens maps radius r (pixels) to theta = r / f.
    f = (width / 2) / (math.radians(fov_deg) / 2)
    v, u = np.mgrid[:height, :width]
    return np.hypot(u - (width - 1) / 2, v - (height - 1) / 2) / f


def test_angles_of_a_lens_past_180_degrees() -> None:
    camera = KannalaBrandt.equidistant(240.0, 12, 10)
    cos, degrees, has_ray = pixel_angles(camera)
    theta = _equidistant_theta(12, 10, 240.0)
    inside = theta <= math.pi  # the equidistant table reaches max_theta = pi
    assert has_ray.numpy().tolist() == inside.tolist()
    np.testing.assert_allclose(degrees.numpy()[inside], np.degrees(theta[inside]), atol=1e-6)
    np.testing.assert_allclose(cos.numpy()[inside], np.cos(theta[inside]), atol=1e-6)  # float32 camera
    assert degrees.max() > 90


def test_angles_from_rays_match_the_camera_and_broadcast() -> None:
    camera = Pinhole(5.0, 4.0, 2.0, 1.5, 5, 4)
    v, u = np.mgrid[:4, :5]
    rays = np.stack([(u - 2.0) / 5.0, (v - 1.5) / 4.0, np.ones((4, 5))], -1) * 3.0  # not unit length
    _cos, degrees, ok = pixel_angles(rays=torch.from_numpy(rays), batch=2)
    expected = np.degrees(np.arctan(np.hypot((u - 2.0) / 5.0, (v - 1.5) / 4.0)))
    assert degrees.shape == (2, 4, 5) and bool(ok.all())
    np.testing.assert_allclose(degrees[1].numpy(), expected, atol=1e-9)
    np.testing.assert_allclose(pixel_angles(camera)[1].numpy(), expected, atol=1e-6)
    zero = torch.zeros(1, 1, 3)
    assert not bool(pixel_angles(rays=zero)[2].any())  # a zero ray is "no ray"


def test_batched_and_listed_cameras() -> None:
    cams = [KannalaBrandt.equidistant(fov, 6, 6) for fov in (120.0, 200.0)]
    listed = pixel_angles(cams)[1]
    np.testing.assert_allclose(listed[1].numpy(), np.degrees(_equidistant_theta(6, 6, 200.0)), atol=1e-6)
    assert listed.shape == (2, 6, 6)
    with pytest.raises(ValueError, match="2 cameras/rays for a batch of 3"):
        pixel_angles(cams, batch=3)
    with pytest.raises(ValueError, match="the camera is 6x6 .* images are 6x7"):
        pixel_angles(cams[0], size=(6, 7))
    with pytest.raises(TypeError, match="expected a tokenadapt.fisheye camera"):
        pixel_angles("kb")
    with pytest.raises(ValueError, match="exactly one of camera= and rays="):
        pixel_angles()
    with pytest.raises(ValueError, match=r"rays has shape \(4, 2\)"):
        pixel_angles(rays=torch.ones(4, 2))


def test_ray_distance_and_zdepth_conversion_by_hand() -> None:
    # Pixels at 0, 60, 90 and 120 degrees from the axis; ray distance 2 m everywhere.
    cos = torch.tensor([1.0, 0.5, 0.0, -0.5], dtype=torch.float64)
    r = torch.full((4,), 2.0)
    z, ok = to_depth(r, gt_kind="raydist", depth="zdepth", cos=cos)
    assert z.tolist() == [2.0, 1.0, 0.0, 0.0] and ok.tolist() == [True, True, False, False]
    back, ok = to_depth(torch.tensor([2.0, 1.0, 1.0, 1.0]), gt_kind="zdepth", depth="raydist", cos=cos)
    assert back.tolist() == [2.0, 2.0, 0.0, 0.0] and ok.tolist() == [True, True, False, False]
    same, ok = to_depth(r, gt_kind="raydist", depth="raydist", cos=cos)
    assert same.tolist() == [2.0] * 4 and bool(ok.all())  # ray distance is defined at every angle
    _, ok = to_depth(torch.ones(4), gt_kind="zdepth", depth="zdepth", cos=cos)
    assert ok.tolist() == [True, True, False, False]  # z-depth said to exist past 90 degrees is not trusted
    with pytest.raises(ValueError, match="converting needs each pixel's ray"):
        to_depth(r, gt_kind="raydist", depth="zdepth", cos=None)
    with pytest.raises(ValueError, match="depth='z'"):
        to_depth(r, gt_kind="raydist", depth="z", cos=cos)  # type: ignore[arg-type]


def test_pinhole_conversion_matches_the_pinhole_formula() -> None:
    camera = Pinhole(20.0, 18.0, 20.5, 13.5, 42, 28)
    rng = np.random.default_rng(0)
    z = rng.uniform(1, 5, (28, 42))
    v, u = np.mgrid[:28, :42]
    r = z * np.sqrt(((u - 20.5) / 20.0) ** 2 + ((v - 13.5) / 18.0) ** 2 + 1.0)
    cos, _, has_ray = pixel_angles(camera)
    dist, ok = to_depth(torch.from_numpy(z), gt_kind="zdepth", depth="raydist", cos=cos, has_ray=has_ray)
    np.testing.assert_allclose(dist.numpy(), r, rtol=1e-9)
    assert bool(ok.all())


def test_default_depth_by_lens() -> None:
    assert default_depth(Pinhole.from_fov(60.0, 8, 8)) == "zdepth"
    assert default_depth(KannalaBrandt.equidistant(160.0, 8, 8)) == "raydist"
    assert default_depth(UnifiedCamera.from_fov(180.0, 8, 8)) == "raydist"
    assert default_depth([Pinhole.from_fov(60.0, 8, 8), KannalaBrandt.equidistant(160.0, 8, 8)]) == "raydist"
    assert default_depth(None, "raydist") == "raydist"


def test_bin_labels_and_checks() -> None:
    assert angle_bin_labels(DEFAULT_ANGLE_BINS) == ["0-30", "30-60", "60-90", ">90"]
    assert angle_bin_labels((0, 22.5, 45)) == ["0-22.5", "22.5-45"]
    for bad in [(30, 0), (0,), (0, math.inf, 200), (-5, 10), "0-30", (0, float("nan"))]:
        with pytest.raises(ValueError, match="angle_bins="):
            ScoreOptions(angle_bins=bad)  # type: ignore[arg-type]
    assert ScoreOptions(angle_bins=()).angle_bins == ()


def test_options_validate_and_round_trip() -> None:
    opts = ScoreOptions(depth="raydist", alignment="scale", angle_bins=(0, 45, math.inf), max_angle=100.0)
    assert ScoreOptions.from_dict(opts.to_dict()) == opts
    assert opts.to_dict()["angle_bins"] == [0.0, 45.0, "inf"]  # JSON has no infinity
    cases = [
        (dict(depth="z"), "depth='z'"), (dict(alignment="mean"), "alignment='mean'"),
        (dict(protocol="midas"), "protocol='midas'"), (dict(max_angle=0), "max_angle=0"),
        (dict(depth_cap=-1.0), "depth_cap=-1.0"), (dict(min_depth=-1), "min_depth=-1"),
        (dict(protocol="legacy-zdisparity", depth="raydist"), "legacy-zdisparity' compares z-depth"),
    ]
    for kwargs, message in cases:
        with pytest.raises(ValueError, match=message):
            ScoreOptions(**kwargs)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"score options have unknown keys \['depth_space'\]"):
        ScoreOptions.from_dict({"depth_space": "native"})
    with pytest.raises(TypeError, match=r"unknown score options \['bins'\]"):
        ScoreOptions().with_overrides(bins=(0, 90))


def test_resolved_defaults() -> None:
    kb = KannalaBrandt.equidistant(160.0, 8, 8)
    sound, legacy = ScoreOptions(), ScoreOptions(protocol="legacy-zdisparity")
    assert sound.resolved_depth(kb, "zdepth") == "raydist" and legacy.resolved_depth(kb, "raydist") == "zdepth"
    assert sound.resolved_alignment("depth") == "scale" and legacy.resolved_alignment("depth") == "none"
    assert sound.resolved_alignment("depth", intrinsics=True) == "none"
    assert ScoreOptions(alignment="median").resolved_alignment("disparity") == "median"
