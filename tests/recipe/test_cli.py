"""The `tokenadapt` command end to end on a tiny local model: train, predict, eval, --help, torchrun."""

import argparse
import dataclasses
import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
from recipe_helpers import tiny_depth_anything, write_dataset

import tokenadapt as ta
from tokenadapt.cli import build_parser, main
from tokenadapt.recipe import TrainConfig

README = Path(__file__).resolve().parents[2] / "README.md"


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
                 "--steps", "2", "--batch-size", "2", "--size", "28", "--tokens-per-block", "2", "--workers", "0",
                 "--source-fov", "70"])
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

    flags = ["--depth", "zdepth", "--alignment", "scale", "--angle-bins", "0", "20", "inf", "--max-angle", "60",
             "--no-legacy"]
    assert main(["eval", "--model", str(model_dir), "--data", str(tmp_path / "data"), *flags]) == 2
    assert "pass camera=" in capsys.readouterr().err  # angle bins need the dataset's camera; one line, no traceback
    camera = {"model": "pinhole", "width": 28, "height": 28, "fx": 20.0, "fy": 20.0, "cx": 13.5, "cy": 13.5}
    write_dataset(tmp_path / "with_camera", n=2, size=(28, 28), meta={"camera": camera})
    assert main(["eval", "--model", str(model_dir), "--data", str(tmp_path / "with_camera"), *flags]) == 0
    table = capsys.readouterr().out
    assert "0-20" in table and ">20" in table and "legacy" not in table.lower()


def test_errors_are_reported_without_a_traceback(tmp_path, capsys):
    model_dir = tmp_path / "model"
    tiny_depth_anything().model.save_pretrained(model_dir)
    (tmp_path / "empty").mkdir()
    code = main(["train", "--model", str(model_dir), "--data", str(tmp_path / "empty"), "--out", str(tmp_path / "run"),
                 "--size", "28", "--workers", "0"])
    assert code == 3  # a missing input (the exit codes: tokenadapt.cli's docstring)
    assert "tokenadapt train: error: no readable images" in capsys.readouterr().err


def _train_flags() -> list[str]:
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return [flag for action in sub.choices["train"]._actions for flag in action.option_strings if flag.startswith("--")]


def test_every_train_option_comes_from_train_config():
    flags = set(_train_flags())
    for f in dataclasses.fields(TrainConfig):
        if f.metadata.get("cli"):
            assert (f.metadata.get("flag") or "--" + f.name.replace("_", "-")) in flags, f.name
    assert "--m" not in flags  # torchrun would read it (issue 18)


def test_every_train_flag_passes_through_torchrun_untouched():
    from torch.distributed.run import get_args_parser

    for flag in _train_flags():
        args = get_args_parser().parse_args(["--nproc_per_node", "2", "-m", "tokenadapt", "train", flag, "1"])
        assert args.training_script_args == ["train", flag, "1"], flag


def test_bad_options_fail_before_the_model_loads(tmp_path, capsys):
    code = main(["train", "--model", str(tmp_path / "missing"), "--data", str(tmp_path), "--out", str(tmp_path / "run"),
                 "--tokens-per-block", "0"])
    assert code == 2
    assert "m=0; expected an int >= 1" in capsys.readouterr().err  # not the missing model folder
    assert main(["train", "--model", "x", "--data", "x", "--out", "x", "--layers", "0,0"]) == 2
    assert "names a block twice" in capsys.readouterr().err


@pytest.mark.slow
def test_the_readme_torchrun_line_runs_on_two_processes(tmp_path):
    line = next(ln for ln in README.read_text().splitlines() if ln.startswith("torchrun "))
    argv = shlex.split(line.split("#")[0])
    values = {"--model": str(tmp_path / "model"), "--data": str(tmp_path / "data" / "images"),
              "--out": str(tmp_path / "run"), "--size": "28", "--steps": "2"}
    for i, word in enumerate(argv[:-1]):
        if word in values:
            argv[i + 1] = values[word]
        if word == "--nproc_per_node":
            argv[i + 1] = "2"
    assert "--tokens-per-block" in argv  # the token count is set, as in the failing command
    tiny_depth_anything().model.save_pretrained(tmp_path / "model")
    write_dataset(tmp_path / "data", n=16, size=(28, 28))  # 8 per rank at the default batch size
    torchrun = str(Path(sys.executable).parent / "torchrun")
    env = {"OMP_NUM_THREADS": "1", "PATH": str(Path(sys.executable).parent), "CUDA_VISIBLE_DEVICES": ""}
    out = subprocess.run([torchrun, *argv[1:]], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    summaries = [json.loads(ln) for ln in out.stdout.splitlines() if ln.startswith("{")]
    assert len(summaries) == 1  # only rank 0 prints
    rank1 = json.loads((tmp_path / "run" / "rank1.json").read_text())
    assert summaries[0]["trained_sha256"] == rank1["trained_sha256"]  # identical tokens on both ranks
    assert summaries[0]["steps"] == 2
    meta = ta.read_metadata(tmp_path / "run" / "tokens.safetensors")
    assert meta["world_size"] == 2 and meta["steps"] == 2
    header, _tensors = ta.read_token_file(tmp_path / "run" / "tokens.safetensors")
    assert header["sets"]["default"].m == 8
    assert len(re.findall(r"train: +0%", out.stderr)) == 1  # one progress bar (rank 0), not one per rank
    assert len(re.findall(r"Loading weights: +0%", out.stderr)) <= 1


def test_a_token_file_for_another_model_is_refused_by_eval_and_predict_unless_allowed(tmp_path, capsys):
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    model_dir = tmp_path / "model"
    adapter = tiny_depth_anything()
    adapter.model.save_pretrained(model_dir)
    write_dataset(tmp_path / "data", n=2, size=(28, 28))
    ta.add_calibration_tokens(adapter.model, m=2).save(tmp_path / "own.safetensors")
    with safe_open(tmp_path / "own.safetensors", "pt") as fh:
        meta = dict(fh.metadata())
    header = json.loads(meta["tokenadapt"])
    meta["tokenadapt"] = json.dumps({**header, "model_class": "someone.else.OtherModel"})  # same blocks, other model
    save_file(load_file(tmp_path / "own.safetensors"), tmp_path / "other.safetensors", metadata=meta)
    before = (tmp_path / "other.safetensors").read_bytes()

    commands = {
        "eval": ["eval", "--model", str(model_dir), "--data", str(tmp_path / "data"), "--tokens",
                 str(tmp_path / "other.safetensors")],
        "predict": ["predict", str(tmp_path / "data" / "images"), "--model", str(model_dir), "--out",
                    str(tmp_path / "pred"), "--tokens", str(tmp_path / "other.safetensors")],
    }
    for argv in commands.values():
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert "someone.else.OtherModel" in err and "--allow-other-model" in err and "Traceback" not in err
    assert not (tmp_path / "pred").exists() or not list((tmp_path / "pred").glob("*.npy"))
    for argv in commands.values():
        assert main([*argv, "--allow-other-model"]) == 0
    assert len(list((tmp_path / "pred").glob("*.npy"))) == 2
    assert (tmp_path / "other.safetensors").read_bytes() == before
