"""The cost benchmarks' command lines: --device and its defaults, sizes, and the errors they give."""

import argparse

import pytest
import torch

pytest.importorskip("transformers")

import devices
import overhead
import train_cost


@pytest.fixture
def no_gpu(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)


@pytest.fixture
def gpu(monkeypatch):  # only parsing is under test: nothing here touches a GPU
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)


def test_size_arg_parses_hxw_and_rejects_the_rest():
    assert devices.size_arg("462x616") == (462, 616)
    for bad in ("518", "518x", "axb", "0x518", "1x2x3"):
        with pytest.raises(argparse.ArgumentTypeError, match="HxW|>= 1"):
            devices.size_arg(bad)


def test_overhead_defaults_follow_the_device(no_gpu, monkeypatch):
    args = overhead.parse_args([])
    assert (args.device, args.rounds, args.batch) == ("cpu", 8, [1])  # the CPU run as before
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    args = overhead.parse_args([])
    assert (args.device, args.rounds, args.batch) == ("cuda", 30, [1, 8])
    assert args.dtypes == ["fp32", "bf16"] and args.modes == ["eager", "compile"]


@pytest.mark.parametrize("argv, message", [
    (["--device", "cuda"], "no CUDA device visible"),
    (["--dtypes", "bf16"], "apply to --device cuda"),
    (["--modes", "compile"], "apply to --device cuda"),
    (["--batch", "1", "8"], "one batch size per CPU run"),
    (["--rounds", "0"], "must be >= 1"),
    (["--sizes", "518"], "expected HxW"),
])
def test_overhead_refuses_bad_arguments(no_gpu, capsys, argv, message):
    with pytest.raises(SystemExit) as exc:
        overhead.parse_args(argv)
    assert exc.value.code == 2 and message in capsys.readouterr().err


def test_overhead_cuda_options_parse(gpu):
    args = overhead.parse_args(["--device", "cuda", "--dtypes", "bf16", "--modes", "eager", "--batch", "8"])
    assert (args.dtypes, args.modes, args.batch) == (["bf16"], ["eager"], [8])


@pytest.mark.parametrize("argv, message", [
    (["--device", "cuda"], "no CUDA device visible"),
    (["--amp", "fp16"], "--amp fp16 needs --device cuda"),
    (["--size", "5x"], "expected HxW"),
    (["--variants", "tokenz"], "invalid choice"),
    (["--ddp-steps", "0"], "must be >= 1"),
])
def test_train_cost_refuses_bad_arguments(no_gpu, capsys, argv, message):
    with pytest.raises(SystemExit) as exc:
        train_cost.parse_args(argv)
    assert exc.value.code == 2 and message in capsys.readouterr().err


def test_train_cost_defaults(no_gpu, monkeypatch):
    args = train_cost.parse_args([])
    assert (args.device, args.amp, args.size, args.ddp_size) == ("cpu", "none", (518, 518), (266, 266))
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert train_cost.parse_args(["--amp", "fp16"]).device == "cuda"
