"""Every supported depth adapter runs the fisheye recipe end to end through the CLI: train a few
steps from a local ``save_pretrained`` folder, predict, eval (one body, a case per adapter)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from adapter_cases import CASES, Case
from PIL import Image

import tokenadapt as ta
from tokenadapt.cli import main
from tokenadapt.io import read_token_file

RECIPE = [c for c in CASES if c.recipe is not None]


def _dataset(root, n: int, side: int) -> None:
    """Images and z-depths (metres) in the layout `tokenadapt eval` reads."""
    rng = np.random.default_rng(0)
    (root / "images").mkdir(parents=True)
    (root / "depth").mkdir()
    for i in range(n):
        Image.fromarray(rng.integers(0, 256, (side, side, 3), dtype=np.uint8)).save(root / "images" / f"{i:03d}.png")
        np.save(root / "depth" / f"{i:03d}.npy", rng.uniform(1.0, 5.0, (side, side)).astype(np.float32))


@pytest.mark.parametrize("case", RECIPE, ids=lambda c: c.name)
def test_train_predict_eval_through_the_cli(case: Case, tmp_path, capsys) -> None:
    model_dir, data, run = tmp_path / "model", tmp_path / "data", tmp_path / "run"
    case.make().save_pretrained(model_dir)
    side = case.recipe
    _dataset(data, n=4, side=side)
    assert main(["train", "--model", str(model_dir), "--data", str(data / "images"), "--out", str(run), "--steps", "2",
                 "--batch-size", "2", "--size", str(side), "--tokens-per-block", "2", "--workers", "0",
                 "--source-fov", "70"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["steps"] == 2
    losses = [json.loads(line).get("loss") for line in (run / "log.jsonl").read_text().splitlines()]
    assert any(v is not None for v in losses) and all(np.isfinite(v) for v in losses if v is not None)
    header = read_token_file(run / "tokens.safetensors")[0]
    assert header["family"] == "hf"  # the backend found the blocks, not blocks= from the recipe
    assert ta.read_metadata(run / "tokens.safetensors")["steps"] == 2

    assert main(["predict", str(data / "images"), "--model", str(model_dir), "--out", str(tmp_path / "pred"),
                 "--tokens", str(run / "tokens.safetensors")]) == 0
    predictions = sorted((tmp_path / "pred").glob("*.npy"))
    assert len(predictions) == 4 and np.load(predictions[0]).shape == (side, side)

    assert main(["eval", "--model", str(model_dir), "--data", str(data), "--tokens", str(run / "tokens.safetensors"),
                 "--out", str(tmp_path / "eval")]) == 0
    table = capsys.readouterr().out
    assert "base" in table and "+tokens" in table
