"""Red team: ``--resume`` refuses a run folder started on other data or another model, naming what
differs, and changes nothing (needs the fingerprint lines in recipe/run.py, see tokenadapt.recipe.fingerprint)."""

from __future__ import annotations

import shutil

import pytest
import torch
from recipe_helpers import tiny_depth_anything, write_dataset
from reliability_helpers import TRAIN, one_error_line, snapshot

from tokenadapt.cli import main


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    root = tmp_path_factory.mktemp("resume")
    tiny_depth_anything().model.save_pretrained(root / "model")
    write_dataset(root / "data", n=4, size=(28, 28))
    assert main(["train", "--model", str(root / "model"), "--data", str(root / "data" / "images"),
                 "--out", str(root / "run"), *TRAIN]) == 0
    return root


def _other_data(root):
    shutil.copytree(root / "data" / "images", root / "more")
    (root / "more" / "004.png").write_bytes((root / "more" / "000.png").read_bytes())
    return root / "model", root / "more"


def _other_model(root):
    model = tiny_depth_anything().model
    with torch.no_grad():
        next(model.parameters()).add_(1e-3)
    model.save_pretrained(root / "other_model")  # same config, other weights
    return root / "other_model", root / "data" / "images"


@pytest.mark.parametrize("change, message", [
    (_other_data, "the data has 1 file(s) more: 004.png"),
    (_other_model, "the model's weights differ"),
], ids=["data", "model"])
def test_resume_refuses_another_run(finished, change, message, capsys):
    model, data = change(finished)
    before = snapshot(finished / "run")
    capsys.readouterr()
    code = main(["train", "--model", str(model), "--data", str(data), "--out", str(finished / "run"), *TRAIN,
                 "--steps", "3", "--resume"])
    line = one_error_line(capsys.readouterr().err, "train")
    assert code == 2 and "checkpoint.pt was written by another run" in line and message in line
    assert snapshot(finished / "run") == before


def test_resume_of_the_same_run_goes_on(finished):
    shutil.copytree(finished / "run", finished / "again")
    assert main(["train", "--model", str(finished / "model"), "--data", str(finished / "data" / "images"),
                 "--out", str(finished / "again"), *TRAIN, "--steps", "3", "--resume"]) == 0
