"""`tokenadapt eval --dataset kitti360|scannetpp` and `tokenadapt train --dataset perspective` on
miniature trees in the owners' layouts and a tiny local Depth Anything model."""

from __future__ import annotations

import json

import numpy as np
import pytest
from dataset_trees import SEQUENCE, write_kitti360, write_scannetpp
from PIL import Image
from recipe_helpers import tiny_depth_anything

import tokenadapt as ta
from tokenadapt.cli import main
from tokenadapt.recipe.datasets import load_dataset


@pytest.fixture
def model_dir(tmp_path):
    path = tmp_path / "model"
    tiny_depth_anything().model.save_pretrained(path)
    return str(path)


def test_eval_kitti360_end_to_end(tmp_path, model_dir, capsys):
    root = write_kitti360(tmp_path / "KITTI-360")
    out = tmp_path / "eval"
    code = main(["eval", "--model", model_dir, "--dataset", "kitti360", "--root", str(root), "--sequence", SEQUENCE,
                 "--frames", "0:2", "--camera", "image_02", "--size", "28x28", "--out", str(out), "--max-angle", "150"])
    assert code == 0, capsys.readouterr().err
    table = capsys.readouterr().out
    assert "base" in table and ">90" in table  # a KITTI-360 fisheye is scored past 90 degrees too
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["variants"]["base"]["mean"]["images"] == 2


def test_eval_scannetpp_end_to_end(tmp_path, model_dir, capsys):
    root = tmp_path / "scannetpp"
    write_scannetpp(root)
    code = main(["eval", "--model", model_dir, "--dataset", "scannetpp", "--root", str(root), "--split", "nvs_sem_val",
                 "--size", "28x28", "--no-legacy"])
    assert code == 0, capsys.readouterr().err
    assert "base" in capsys.readouterr().out


@pytest.mark.parametrize("extra, message", [
    (["--scenes", "a"], "--dataset kitti360 does not take --scenes"),
    (["--data", "somewhere"], "either --data FOLDER or --dataset NAME"),
])
def test_dataset_mistakes_are_one_line(tmp_path, model_dir, capsys, extra, message):
    root = write_kitti360(tmp_path / "KITTI-360")
    code = main(["eval", "--model", model_dir, "--dataset", "kitti360", "--root", str(root), "--sequence", SEQUENCE,
                 *extra])
    err = capsys.readouterr().err
    assert code == 2 and message in err and "Traceback" not in err


def test_eval_dataset_without_root(model_dir, capsys):
    assert main(["eval", "--model", model_dir, "--dataset", "kitti360", "--sequence", "0"]) == 2
    assert "needs --root" in capsys.readouterr().err


def test_train_on_a_perspective_folder_with_its_fov(tmp_path, model_dir, capsys):
    rng = np.random.default_rng(0)
    for i in range(4):
        Image.fromarray(rng.integers(0, 256, (40, 56, 3), dtype=np.uint8)).save(tmp_path / f"{i}.png")
    run = tmp_path / "run"
    code = main(["train", "--model", model_dir, "--dataset", "perspective", "--root", str(tmp_path),
                 "--fov-deg", "70", "--out", str(run), "--size", "28", "--steps", "1", "--batch-size", "2",
                 "--tokens-per-block", "1"])
    assert code == 0, capsys.readouterr().err
    fov = ta.read_metadata(run / "tokens.safetensors")["camera_sampler"]["source_fov"]
    # The FOV of the images as delivered (resized to cover 28x28, centre-cropped), not the default 60.
    delivered = load_dataset("perspective", tmp_path, size=(28, 28), fov_deg=70.0).source_fov
    assert fov == pytest.approx(delivered) and 45 < fov < 60
