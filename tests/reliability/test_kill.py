"""Red team, ``kill -9``: a training run killed mid-run resumes to the tokens of an uninterrupted run,
and a save killed mid-write (or failing inside it) leaves the old file intact and, after the next
save, no temporary file behind. The killed processes are real subprocesses sent SIGKILL."""

from __future__ import annotations

import errno
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from recipe_helpers import tiny_depth_anything, write_dataset

import tokenadapt as ta
from tokenadapt.cli import main
from tokenadapt.recipe.files import atomic_write

ROOT = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": "", "PYTHONPATH": str(ROOT)}
STEPS = 12


def _train_argv(model: Path, data: Path, out: Path, *extra: str) -> list[str]:
    return ["train", "--model", str(model), "--data", str(data), "--out", str(out), "--size", "28", "--steps",
            str(STEPS), "--batch-size", "2", "--tokens-per-block", "2", "--workers", "0", "--checkpoint-every", "1",
            "--log-every", "1", "--seed", "3", *extra]


def _stray(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(".") and p.name.endswith(".tmp"))


def test_a_run_killed_mid_run_resumes_to_the_uninterrupted_tokens(tmp_path):
    tiny_depth_anything().model.save_pretrained(tmp_path / "model")
    write_dataset(tmp_path / "data", n=6, size=(28, 28))
    model, images = tmp_path / "model", tmp_path / "data" / "images"
    killed = tmp_path / "killed"
    child = subprocess.Popen([sys.executable, "-m", "tokenadapt", *_train_argv(model, images, killed)], cwd=ROOT,
                             env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    log = killed / "log.jsonl"
    deadline = time.monotonic() + 120
    while child.poll() is None and time.monotonic() < deadline:
        if log.is_file() and log.read_text().count("\n") >= 3:  # a few steps and checkpoints done, many to go
            child.send_signal(signal.SIGKILL)
            break
        time.sleep(0.005)
    assert child.wait(timeout=60) == -signal.SIGKILL
    assert (killed / "checkpoint.pt").is_file() and not (killed / "tokens.safetensors").exists()  # truly mid-run

    # The resumed run and the uninterrupted reference, here, on one thread as the killed run was.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        assert main(_train_argv(model, images, killed, "--resume")) == 0
        assert main(_train_argv(model, images, tmp_path / "reference")) == 0
    finally:
        torch.set_num_threads(threads)
    _, resumed = ta.read_token_file(killed / "tokens.safetensors")
    _, reference = ta.read_token_file(tmp_path / "reference" / "tokens.safetensors")
    assert resumed.keys() == reference.keys()
    assert all(torch.equal(resumed[k], reference[k]) for k in reference)  # bit for bit
    assert ta.read_metadata(killed / "tokens.safetensors")["steps"] == STEPS
    assert _stray(killed) == []  # a checkpoint write the kill cut short was swept by the next save


SLOW_WRITE = """
import sys, time
from tokenadapt.recipe.files import atomic_write
from tokenadapt.cli import main

def write(file):
    for chunk in range(100_000):  # about 6 GB at full speed: the kill lands long before the end
        file.write(b"n" * 65536)
        file.flush()
        if chunk == 3:
            print("writing", flush=True)
        time.sleep(0.002)

atomic_write(sys.argv[1], write)
"""

STALLED_TOKEN_SAVE = """
import os, sys, time
import torch
import tokenadapt as ta

blocks = torch.nn.ModuleList(torch.nn.TransformerEncoderLayer(16, 2, 32, batch_first=True) for _ in range(2))
model = torch.nn.Sequential(*blocks)
tokens = ta.add_calibration_tokens(model, m=64, blocks=list(blocks), dim=16)
with torch.no_grad():
    tokens.parameters_of("default")[0].fill_(7.0)

def stall(fd):  # the data is written, the rename not yet done: the window a kill must not break
    print("writing", flush=True)
    time.sleep(600)

os.fsync = stall  # atomic_write calls os.fsync just before the rename
tokens.save(sys.argv[1])
"""


@pytest.mark.parametrize("script", [SLOW_WRITE, STALLED_TOKEN_SAVE], ids=["mid-data", "before-rename"])
def test_a_killed_save_keeps_the_old_file(tmp_path, script):
    target = tmp_path / "tokens.safetensors"
    blocks = torch.nn.ModuleList(torch.nn.TransformerEncoderLayer(16, 2, 32, batch_first=True) for _ in range(2))
    tokens = ta.add_calibration_tokens(torch.nn.Sequential(*blocks), m=64, blocks=list(blocks), dim=16)
    tokens.save(target)
    old = target.read_bytes()
    child = subprocess.Popen([sys.executable, "-c", script, str(target)], cwd=ROOT, env=ENV, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "writing", child.stderr.read()[-2000:]
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=30)
    assert target.read_bytes() == old
    ta.read_token_file(target)  # still a valid file
    assert len(_stray(tmp_path)) == 1  # the killed writer could not clean up ...
    tokens.save(target)  # ... the next save of the same file does
    assert _stray(tmp_path) == []
    _, saved = ta.read_token_file(target)
    assert torch.equal(saved["default"], tokens.parameters_of("default")[0].detach())


def test_a_failing_write_leaves_the_old_file_and_no_temp_file(tmp_path, monkeypatch):
    target = tmp_path / "result.json"
    target.write_text("old")
    target.chmod(0o640)

    def half_then_fail(file):
        file.write(b"new, but only half of i")
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(OSError, match="No space left"):
        atomic_write(target, half_then_fail)
    assert target.read_text() == "old" and _stray(tmp_path) == []
    def broken_disk(fd):
        raise OSError(errno.EIO, "EIO")

    monkeypatch.setattr(os, "fsync", broken_disk)
    with pytest.raises(OSError, match="EIO"):
        atomic_write(target, lambda f: f.write(b"new"))
    assert target.read_text() == "old" and _stray(tmp_path) == []
    monkeypatch.undo()
    atomic_write(target, lambda f: f.write(b"new"))
    assert target.read_text() == "new" and oct(target.stat().st_mode & 0o777) == "0o640"  # the old mode kept


def test_a_live_writers_temp_file_is_never_swept(tmp_path):
    target = tmp_path / "a.bin"
    host = re.sub(r"[^A-Za-z0-9-]", "-", socket.gethostname())[:32]  # the host as atomic_write's docstring writes it
    live = tmp_path / f".a.bin.{host}.{os.getppid()}.abc123.tmp"  # the parent process: alive
    dead = tmp_path / f".a.bin.{host}.999999999.abc123.tmp"
    old = tmp_path / ".a.bin.abc123.tmp"  # an older version's name, from who knows where
    for path in (live, dead, old):
        path.write_bytes(b"partial")
    os.utime(old, (time.time() - 2 * 86400,) * 2)
    atomic_write(target, lambda f: f.write(b"ok"))
    assert _stray(tmp_path) == [live.name]
