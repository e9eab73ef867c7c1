"""The evaluation harness: exact scores for an oracle model, ray distance, token files, report files."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from recipe_helpers import oracle_adapter, write_dataset

import tokenadapt as ta
from tokenadapt.recipe import DepthDataset, evaluate, evaluate_adapter

PERFECT = {"abs_rel": 0.0, "rmse": 0.0, "delta1": 1.0, "delta2": 1.0, "delta3": 1.0}


@pytest.mark.parametrize(
    ("kind", "alignment"),
    [("disparity", None), ("disparity", "median"), ("depth", None), ("depth", "scale_shift")],
)
def test_oracle_scores_perfectly(tmp_path, kind: str, alignment: str | None) -> None:
    write_dataset(tmp_path, n=3)
    report = evaluate(oracle_adapter(kind), tmp_path, alignment=alignment, depth_cap=100)
    mean = report.variants["base"]["mean"]
    assert {k: mean[k] for k in PERFECT} == pytest.approx(PERFECT, abs=1e-5)
    assert mean["images"] == 3 and len(report.variants["base"]["images"]) == 3


def _pinhole_raydist(z: np.ndarray, fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    v, u = np.mgrid[: z.shape[0], : z.shape[1]]
    return z * np.sqrt(((u - cx) / fx) ** 2 + ((v - cy) / fy) ** 2 + 1.0)


def test_ray_distance_ground_truth_is_scored_as_zdepth(tmp_path) -> None:
    camera = {"model": "pinhole", "fx": 20.0, "fy": 18.0, "cx": 20.5, "cy": 13.5, "width": 42, "height": 28}
    intrinsics = (20.0, 18.0, 20.5, 13.5)
    write_dataset(tmp_path, meta={"depth_kind": "raydist", "camera": camera},
                  transform=lambda z: _pinhole_raydist(z, *intrinsics).astype(np.float32))
    oracle = oracle_adapter("depth")  # predicts z-depth exactly
    zspace = evaluate(oracle, tmp_path, depth_cap=100).variants["base"]["mean"]
    assert {k: zspace[k] for k in PERFECT} == pytest.approx(PERFECT, abs=1e-5)
    # A pinhole defaults to z-depth; compared as ray distance, a z-depth prediction is off towards the
    # corners (no scale fixes that), so it is no longer perfect.
    for alignment in ("none", "scale"):
        raydist = evaluate(oracle, tmp_path, depth_cap=100, depth="raydist", alignment=alignment)
        assert raydist.variants["base"]["mean"]["abs_rel"] > 0.05
        assert raydist.settings["depth"] == "raydist"


def test_ray_distance_without_camera(tmp_path) -> None:
    # Updated with the sound protocol: ray-distance ground truth without a camera is scored as ray
    # distance (no bins); only asking for z-depth needs the camera, and that error says so.
    depths = write_dataset(tmp_path, n=1, meta={"depth_kind": "raydist"})
    report = evaluate(oracle_adapter(), tmp_path, depth_cap=100)
    assert report.settings["depth"] == "raydist" and report.variants["base"]["mean"]["bins"] == {}
    assert report.variants["base"]["mean"]["valid_pixels"] == int((depths[0] > 1e-3).sum())
    with pytest.raises(ValueError, match="converting needs each pixel's ray; pass camera="):
        evaluate(oracle_adapter(), tmp_path, depth="zdepth")


def test_report_files_and_token_variants(adapter, tmp_path) -> None:
    write_dataset(tmp_path / "data", n=2)
    tokens = ta.add_calibration_tokens(adapter.model, m=2, blocks=adapter.blocks, init_std=1.0)
    tokens.save(tmp_path / "cam_a.safetensors")
    tokens.remove()
    out = tmp_path / "out"
    report = evaluate(adapter, tmp_path / "data", tokens=[tmp_path / "cam_a.safetensors"], out_dir=out,
                      num_figures=1)
    assert list(report.variants) == ["base", "+tokens:cam_a"]
    assert report.variants["base"]["mean"]["rmse"] != report.variants["+tokens:cam_a"]["mean"]["rmse"]
    assert ta.get_calibration_tokens(adapter.model) is None  # the model is left as it came
    saved = json.loads((out / "metrics.json").read_text())
    assert saved["variants"]["base"]["mean"]["rmse"] == pytest.approx(report.variants["base"]["mean"]["rmse"])
    assert saved["settings"]["alignment"] == "scale_shift"
    # Updated: a caption line states the protocol first, and the legacy column is on by default.
    table = (out / "metrics.md").read_text().splitlines()
    assert table[0].startswith("Depth compared: zdepth") and "legacy z-disparity AbsRel" in table[2]
    assert len(table) == 6 and table[4].startswith("| base |") and table[5].startswith("| +tokens:cam_a |")
    assert sorted(p.name for p in (out / "figures").iterdir()) == ["000.png"]


def test_attached_tokens_are_scored_with_and_without(adapter, tmp_path) -> None:
    write_dataset(tmp_path, n=1)
    ta.add_calibration_tokens(adapter.model, m=2, blocks=adapter.blocks, init_std=1.0)
    report = evaluate(adapter, tmp_path)
    assert list(report.variants) == ["base", "+tokens"]
    with pytest.raises(ValueError, match="already carries calibration tokens"):
        torch.save({}, tmp_path / "t.safetensors")
        evaluate(adapter, tmp_path, tokens=tmp_path / "t.safetensors")


def test_evaluate_argument_errors(tmp_path) -> None:
    write_dataset(tmp_path, n=1)
    with pytest.raises(FileNotFoundError, match="token file .*missing.safetensors"):
        evaluate(oracle_adapter(), tmp_path, tokens=tmp_path / "missing.safetensors")
    with pytest.raises(ValueError, match=r"baselines=\['undistort'\]"):
        evaluate(oracle_adapter(), tmp_path, baselines=["undistort"])
    with pytest.raises(ValueError, match="rectify baseline needs the dataset's camera"):
        evaluate(oracle_adapter(), tmp_path, baselines=["rectify"])
    with pytest.raises(ValueError, match="batch_size=0"):
        evaluate_adapter(oracle_adapter(), DepthDataset(tmp_path), batch_size=0)


def test_batches_give_the_same_scores(adapter, tmp_path) -> None:
    write_dataset(tmp_path, n=3)
    one, _ = evaluate_adapter(adapter, DepthDataset(tmp_path), batch_size=1)
    three, _ = evaluate_adapter(adapter, DepthDataset(tmp_path), batch_size=3)
    for a, b in zip(one, three):
        assert a["rmse"] == pytest.approx(b["rmse"], rel=1e-4)


def test_rectify_baseline_reports_the_uncovered_share(tmp_path) -> None:
    height, width, fov = 28, 42, 120.0
    f = (width / 2) / (math.pi / 2)  # equidistant fisheye spanning 180 degrees across the width
    cx, cy = (width - 1) / 2, (height - 1) / 2
    camera = {"model": "kannala_brandt", "fx": f, "fy": f, "cx": cx, "cy": cy,
              "k1": 0.0, "k2": 0.0, "k3": 0.0, "k4": 0.0, "width": width, "height": height}
    write_dataset(tmp_path, n=1, meta={"camera": camera})
    report = evaluate(oracle_adapter(), tmp_path, baselines=["rectify"], depth_cap=100)
    uncovered = report.variants["rectify"]["mean"]["uncovered"]
    # Independently: a fisheye pixel is covered when its ray lands inside the 120-degree pinhole view.
    v, u = np.mgrid[:height, :width]
    r = np.hypot(u - cx, v - cy)
    theta = r / f
    x, y = np.sin(theta) * (u - cx) / np.maximum(r, 1e-9), np.sin(theta) * (v - cy) / np.maximum(r, 1e-9)
    z = np.cos(theta)
    fp = (width / 2) / math.tan(math.radians(fov / 2))
    with np.errstate(divide="ignore", invalid="ignore"):
        pu, pv = fp * x / z + cx, fp * y / z + cy
    inside = (z > 0) & (pu >= -0.5) & (pu <= width - 0.5) & (pv >= -0.5) & (pv <= height - 0.5)
    assert uncovered == pytest.approx(1 - inside.mean(), abs=0.06)
    assert 0.1 < uncovered < 0.9
    assert "uncovered" in report.to_markdown()


def _wide_camera(fov: float, height: int = 28, width: int = 42) -> dict:
    f = (width / 2) / (math.radians(fov) / 2)  # equidistant, fov across the width
    return {"model": "kannala_brandt", "fx": f, "fy": f, "cx": (width - 1) / 2, "cy": (height - 1) / 2,
            "k1": 0.0, "k2": 0.0, "k3": 0.0, "k4": 0.0, "width": width, "height": height, "max_theta": math.pi}


def _theta(camera: dict) -> np.ndarray:
    v, u = np.mgrid[: camera["height"], : camera["width"]]
    return np.hypot(u - camera["cx"], v - camera["cy"]) / camera["fx"]


def test_fisheye_past_180_degrees_is_scored_in_ray_distance_with_bins(tmp_path) -> None:
    # The stored depth is ray distance and the oracle predicts its inverse exactly: perfect in ray
    # distance at every angle; in z-depth the pixels from 90 degrees on are left out and counted.
    camera = _wide_camera(220.0)
    depths = write_dataset(tmp_path, n=2, meta={"depth_kind": "raydist", "camera": camera})
    theta = _theta(camera)
    measured = depths[0] > 1e-3
    report = evaluate(oracle_adapter(), tmp_path, depth_cap=100)
    mean = report.variants["base"]["mean"]
    assert report.settings["depth"] == "raydist" and report.settings["alignment"] == "scale_shift"
    assert {k: mean[k] for k in PERFECT} == pytest.approx(PERFECT, abs=1e-5)
    assert list(mean["bins"]) == ["0-30", "30-60", "60-90", ">90"]
    assert mean["bins"][">90"]["valid_pixels"] == sum(int(((d > 1e-3) & (theta > math.pi / 2)).sum()) for d in depths)
    assert mean["bins"][">90"]["abs_rel"] == pytest.approx(0.0, abs=1e-5)
    z = evaluate(oracle_adapter(), tmp_path, depth_cap=100, depth="zdepth").variants["base"]["mean"]
    past_90 = measured & (np.cos(theta) <= 1e-6)
    assert z["bins"][">90"]["images"] == 0 and z["undefined_pixels"] >= int(past_90.sum()) > 0
    text = report.to_markdown()
    assert "AbsRel ↓ by angle from the optical axis" in text and "| base | 0.0000 (2) |" in text
    assert "legacy z-disparity AbsRel" in text  # the old protocol, labelled, for comparison
    assert mean["legacy"]["abs_rel"] > 0.01  # perfect in ray distance is not perfect in z-disparity


def test_options_reach_the_evaluator(tmp_path) -> None:
    camera = _wide_camera(180.0)
    write_dataset(tmp_path, n=1, meta={"depth_kind": "raydist", "camera": camera})
    report = evaluate(oracle_adapter(), tmp_path, depth_cap=100, angle_bins=(0, 45, 90), max_angle=80.0,
                      legacy=False, alignment="scale_shift")
    mean = report.variants["base"]["mean"]
    assert list(mean["bins"]) == ["0-45", "45-90"] and mean["beyond_max_angle"] > 0 and "legacy" not in mean
    assert report.settings["max_angle"] == 80.0 and report.settings["averaging"].startswith("per image")
    old = evaluate(oracle_adapter(), tmp_path, depth_cap=100, protocol="legacy-zdisparity")
    assert old.settings["depth"] == "zdepth" and old.settings["protocol"] == "legacy-zdisparity"
    rows, _ = evaluate_adapter(oracle_adapter(), DepthDataset(tmp_path), meta=DepthDataset(tmp_path).meta,
                               alignment="median", depth_cap=50.0, angle_bins=())
    assert rows[0]["bins"] == {} and rows[0]["scored"]
    with pytest.raises(TypeError, match=r"unknown score options \['depth_space'\]"):
        evaluate_adapter(oracle_adapter(), DepthDataset(tmp_path), depth_space="native")
    with pytest.raises(ValueError, match="depth='ray'"):
        evaluate(oracle_adapter(), tmp_path, depth="ray")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="angle_bins="):
        evaluate(oracle_adapter(), tmp_path, angle_bins=(90, 0))


def test_angle_bins_without_a_camera_are_an_error(tmp_path) -> None:
    write_dataset(tmp_path, n=1)
    assert evaluate(oracle_adapter(), tmp_path).settings["angle_bins_note"].startswith("no camera")
    with pytest.raises(ValueError, match="angle_bins needs each pixel's angle"):
        evaluate(oracle_adapter(), tmp_path, angle_bins=(0, 30, 90))


def test_all_invalid_ground_truth_is_refused(tmp_path) -> None:
    write_dataset(tmp_path, n=2, transform=lambda z: np.zeros_like(z))
    with pytest.raises(ValueError, match="no pixel of the 2 image"):
        evaluate(oracle_adapter(), tmp_path)
