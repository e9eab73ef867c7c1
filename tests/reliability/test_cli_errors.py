"""Red team: each mistake ends in one line and a documented exit code, and changes nothing on disk.

One test body, a table of cases. Placeholders ``{name}`` are the world's paths (reliability_helpers.py);
``{new}`` is a folder that does not exist before the call and must not exist after it.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from pathlib import Path

import pytest
from reliability_helpers import TRAIN, build, one_error_line, snapshot

from tokenadapt.cli import describe_error, main

BAD_TRAIN = ["train", "--data", "{data}/images", "--out", "{new}", *TRAIN]


@dataclass(frozen=True)
class Case:
    id: str
    argv: tuple[str, ...]
    code: int  # tokenadapt.cli's docstring: 2 bad input, 3 missing or unreadable file, 4 stopped
    message: str  # a part of the one error line


def _train(*extra: str, model: str = "{model}") -> tuple[str, ...]:
    return (*BAD_TRAIN, "--model", model, *extra)


CASES = [
    # broken or hostile files
    Case("truncated checkpoint", ("train", "--model", "{model}", "--data", "{data}/images", "--out", "{truncated_run}",
                                  *TRAIN, "--steps", "3", "--resume"), 3,
         "checkpoint '{truncated_run}/checkpoint.pt' cannot be read: not a complete PyTorch zip file"),
    Case("malicious checkpoint", ("train", "--model", "{model}", "--data", "{data}/images", "--out", "{evil_run}",
                                  *TRAIN, "--steps", "3", "--resume"), 3,
         "it is a pickle that asks to call posix.system; refused, loading never executes code"),
    Case("config.json not JSON", _train(model="{badjson_model}"), 3,
         "model folder '{badjson_model}' cannot be read: It looks like the config file at"),
    Case("no weights", _train(model="{no_weights_model}"), 3,
         "model folder '{no_weights_model}' cannot be read: Error no file named model.safetensors"),
    Case("truncated weights", _train(model="{truncated_model}"), 3,
         "its model.safetensors is truncated or corrupt"),
    Case("malicious pytorch_model.bin", _train(model="{evil_bin_model}"), 3,
         "it is a pickle that asks to call posix.system; refused"),
    Case("model folder missing", _train(model="{data}/nothing"), 3, "is not a model directory with a config.json"),
    # bad values
    Case("device bogus", _train("--device", "bogus"), 2, "--device 'bogus' is not a device; use cpu, cuda"),
    Case("out is a file", ("train", "--model", "{model}", "--data", "{data}/images", "--out", "{afile}", *TRAIN), 2,
         "out_dir '{afile}' is a file"),
    Case("resume with fewer steps", ("train", "--model", "{model}", "--data", "{data}/images", "--out", "{run}",
                                     *TRAIN, "--steps", "1", "--resume"), 2,
         "--resume --steps 1: the run in '{run}' already did 2 steps; --steps is the total, so pass --steps 3 or more"),
    Case("fov range reversed", _train("--camera-kind", "fov", "--fov-range", "200", "100"), 2,
         "fov_range=(200.0, 100.0); expected (low, high) with 0.0 <= low <= high <= 360.0"),
    Case("size off the patch grid", _train("--size", "30"), 2, "both sides must be multiples of the patch size 14"),
    Case("layer out of range", _train("--layers", "7"), 2, "layers=[7] has 7, out of range for a 2-block model"),
    Case("batch larger than the data", _train("--batch-size", "9"), 2, "4 training images for 1 process(es) at "
         "batch_size=9"),
    Case("resume without a checkpoint", _train("--resume"), 3, "--resume: no checkpoint at {new}/checkpoint.pt"),
    Case("nested new out", ("train", "--model", "{model}", "--data", "{data}/images", "--out", "{new}/a/b", *TRAIN,
                            "--size", "30"), 2, "multiples of the patch size"),
    # evaluation inputs
    Case("all-NaN depth", ("eval", "--model", "{model}", "--data", "{nan_set}"), 2,
         "no pixel of the 2 image(s) of DepthDataset '{nan_set}' can be scored (e.g. 000, 001"),
    Case("dataset.json not JSON", ("eval", "--model", "{model}", "--data", "{badjson_set}"), 3,
         "'{badjson_set}/dataset.json' is not valid JSON (Expecting property name enclosed in double quotes at line 1"),
    Case("object-dtype depth", ("eval", "--model", "{model}", "--data", "{object_set}"), 3,
         "depth file '{object_set}/depth/001.npy' holds Python objects (a pickled object array), not numbers"),
    Case("eval out is a file", ("eval", "--model", "{model}", "--data", "{data}", "--out", "{afile}"), 2,
         "out_dir '{afile}' is a file"),
    Case("eval device bogus", ("eval", "--model", "{model}", "--data", "{data}", "--device", "cuda:x"), 2,
         "--device 'cuda:x' is not a device"),
    # prediction inputs
    Case("two inputs, one output", ("predict", "{twins}", "--model", "{model}", "--out", "{new}"), 2,
         "inputs '{twins}/x.jpg' and '{twins}/x.png' would both write x.npy/.png"),
    Case("predict out is a file", ("predict", "{data}/images", "--model", "{model}", "--out", "{afile}"), 2,
         "out_dir '{afile}' is a file"),
    Case("unreadable image", ("predict", "{bad_image}", "--model", "{model}", "--out", "{new}"), 2,
         "cannot read image '{bad_image}/y.png'"),
    Case("predict missing input", ("predict", "{data}/nothing.png", "--model", "{model}", "--out", "{new}"), 3,
         "input '{data}/nothing.png' is neither an image file nor a folder"),
]


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> tuple[Path, dict[str, str]]:
    root = tmp_path_factory.mktemp("world")
    return root, build(root)


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_a_mistake_is_one_line_and_changes_nothing(world, case, capsys):
    root, paths = world
    names = {**paths, "new": str(root / "new")}
    before = snapshot(root)
    capsys.readouterr()
    code = main([part.format(**names) for part in case.argv])
    line = one_error_line(capsys.readouterr().err, case.argv[0])
    assert case.message.format(**names) in line
    assert code == case.code, line
    assert snapshot(root) == before  # no new --out folder, no file touched
    assert not Path(paths["marker"]).exists()  # no pickle ran its code


def test_a_bug_says_so_and_debug_shows_the_traceback(world, capsys, monkeypatch):
    root, paths = world

    def broken(*args, **kwargs):
        raise KeyError("boom")

    monkeypatch.setattr(importlib.import_module("tokenadapt.recipe.predict"), "plan_outputs", broken)
    argv = ["predict", f"{paths['data']}/images", "--model", paths["model"], "--out", str(root / "new")]
    assert main(argv) == 1
    line = one_error_line(capsys.readouterr().err, "predict")
    assert line.endswith("unexpected KeyError: 'boom'. This is likely a bug in tokenadapt; rerun with --debug for "
                         "the traceback and report it")
    with pytest.raises(KeyError, match="boom"):
        main([*argv, "--debug"])


@pytest.mark.parametrize("error, code, text", [
    (KeyboardInterrupt(), 4, "interrupted"),
    (MemoryError(), 4, "out of memory (MemoryError); lower --batch-size or --size"),
    (RuntimeError("[enforce fail at alloc_cpu.cpp:127] err == 0. DefaultCPUAllocator: can't allocate memory: you "
                  "tried to allocate 1536000000000 bytes."), 4, "out of memory (the CPU allocator refused); lower"),
    (PermissionError(13, "Permission denied", "/x/tokens.safetensors"), 3,
     "cannot use '/x/tokens.safetensors': Permission denied"),
    (ValueError("line one\n  line two"), 2, "line one line two"),
    (ImportError("install tokenadapt[hf]"), 2, "install tokenadapt[hf]"),
    (AttributeError("x"), 1, "unexpected AttributeError: x. This is likely a bug"),
], ids=["interrupt", "memory", "cpu allocator", "permission", "multi-line", "missing extra", "bug"])
def test_each_error_type_has_its_code(error, code, text):
    got_code, got_text = describe_error(error)
    assert (got_code, got_text[: len(text)]) == (code, text)


def test_a_training_stop_exits_4(world, capsys, monkeypatch):
    from tokenadapt.recipe.run import TrainingError

    root, paths = world

    def diverge(self, batch):
        raise TrainingError("loss is nan at step 1; stopped without updating")

    monkeypatch.setattr("tokenadapt.recipe.run.TrainingRun.train_step", diverge)
    before = snapshot(root)
    code = main(["train", "--model", paths["model"], "--data", f"{paths['data']}/images", "--out", str(root / "new"),
                 *TRAIN])
    assert code == 4
    assert "loss is nan at step 1" in one_error_line(capsys.readouterr().err, "train")
    assert snapshot(root) == before  # stopped before the first checkpoint: the new folder is gone again


def test_ctrl_c_exits_4_and_keeps_a_resumable_checkpoint(world, capsys, monkeypatch):
    import os
    import signal

    from tokenadapt.recipe.run import TrainingRun

    root, paths = world
    step = TrainingRun.train_step

    def interrupted(self, batch):
        os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C during the first step: the run stops after it
        return step(self, batch)

    monkeypatch.setattr(TrainingRun, "train_step", interrupted)
    out = root / "interrupted"
    argv = ["train", "--model", paths["model"], "--data", f"{paths['data']}/images", "--out", str(out), *TRAIN]
    assert main(argv) == 4
    assert capsys.readouterr().err.rstrip().endswith(
        f"tokenadapt train: interrupted at step 1 of 2; the checkpoint in {out} is kept, rerun with --resume to continue")
    monkeypatch.undo()
    assert main([*argv, "--resume"]) == 0
