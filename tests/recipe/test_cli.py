"""The `tokenadapt` command end to end on a tiny local model: train, predict, eval, --help."""

import json

import pytest
from recipe_helpers import tiny_depth_anything, write_dataset

import tokenadapt as ta
from tokenadapt.cli import main


@pytest.mark.parametrize("command", ["train", "eval", "predict"])
def test_help_reads_well(command, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main([command, "--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    assert f"usage: tokenadapt {command}" in text and "--model" in text


def test_train_predict_eval_on_a_local_model(tmp_path, capsys):
    model_dir = tmp_path / "model"
    tiny_depth_anything().model.save_pretrained(model_dir)
    write_dataset(tmp_path / "data", n=4, size=(28, 28))
    run = tmp_path / "run"
    code = main(["train", "--model", str(model_dir), "--data", str(tmp_path / "data" / "images"), "--out", str(run),
                 "--steps", "2", "--batch-size", "2", "--size", "28", "--m", "2", "--workers", "0", "--source-fov", "70"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["steps"] == 2 and summary["skipped_images"] == 0
    assert ta.read_metadata(run / "tokens.safetensors")["steps"] == 2

    assert main(["predict", str(tmp_path / "data" / "images"), "--model", str(model_dir), "--out", str(tmp_path / "pred"),
                 "--tokens", str(run / "tokens.safetensors")]) == 0
    assert len(list((tmp_path / "pred").glob("*.npy"))) == 4

    assert main(["eval", "--model", str(model_dir), "--data", str(tmp_path / "data"), "--tokens",
                 str(run / "tokens.safetensors"), "--out", str(tmp_path / "eval")]) == 0
    table = capsys.readouterr().out
    assert "base" in table and "+tokens" in table


def test_errors_are_reported_without_a_traceback(tmp_path, capsys):
    model_dir = tmp_path / "model"
    tiny_depth_anything().model.save_pretrained(model_dir)
    (tmp_path / "empty").mkdir()
    code = main(["train", "--model", str(model_dir), "--data", str(tmp_path / "empty"), "--out", str(tmp_path / "run"),
                 "--size", "28", "--workers", "0"])
    assert code == 2
    assert "tokenadapt train: error: no readable images" in capsys.readouterr().err
