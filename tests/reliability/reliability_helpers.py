"""A folder of everything a careless or hostile user hands the CLI: a tiny model, data, a finished
run, and broken or malicious copies of each. Built once per test module."""

from __future__ import annotations

import hashlib
import os
import pickle
import shutil
from pathlib import Path

import numpy as np
from PIL import Image
from recipe_helpers import tiny_depth_anything, write_dataset

from tokenadapt.cli import main

TRAIN = ["--size", "28", "--steps", "2", "--batch-size", "2", "--tokens-per-block", "2", "--workers", "0"]


class Evil:
    """Unpickling this runs a shell command: a loader that executes code would create the marker file."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def build(root: Path) -> dict[str, str]:
    """The world's paths by name (for the cases' ``{name}`` placeholders)."""
    import torch

    paths = {name: root / name for name in (
        "model", "data", "run", "marker", "afile", "badjson_model", "no_weights_model", "truncated_model",
        "evil_bin_model", "truncated_run", "evil_run", "nan_set", "badjson_set", "object_set", "twins", "bad_image")}
    tiny_depth_anything().model.save_pretrained(paths["model"])
    write_dataset(paths["data"], n=4, size=(28, 28))
    code = main(["train", "--model", str(paths["model"]), "--data", str(paths["data"] / "images"),
                 "--out", str(paths["run"]), *TRAIN])
    assert code == 0
    paths["afile"].write_text("not a folder")

    def model_copy(name, change):
        shutil.copytree(paths["model"], paths[name])
        change(paths[name])

    weights = "model.safetensors"
    model_copy("badjson_model", lambda d: (d / "config.json").write_text("{not json"))
    model_copy("no_weights_model", lambda d: (d / weights).unlink())
    model_copy("truncated_model", lambda d: (d / weights).write_bytes((d / weights).read_bytes()[:600]))

    def evil_bin(d):
        (d / weights).unlink()
        (d / "pytorch_model.bin").write_bytes(pickle.dumps({"w": Evil(paths["marker"])}, protocol=2))

    model_copy("evil_bin_model", evil_bin)
    for name in ("truncated_run", "evil_run"):
        shutil.copytree(paths["run"], paths[name])
    checkpoint = paths["truncated_run"] / "checkpoint.pt"
    checkpoint.write_bytes(checkpoint.read_bytes()[: checkpoint.stat().st_size // 2])
    torch.save({"step": Evil(paths["marker"])}, paths["evil_run"] / "checkpoint.pt")

    write_dataset(paths["nan_set"], n=2, size=(28, 28), transform=lambda z: np.full_like(z, np.nan))
    write_dataset(paths["badjson_set"], n=2, size=(28, 28))
    (paths["badjson_set"] / "dataset.json").write_text('{"depth_kind": "zdepth",}')
    write_dataset(paths["object_set"], n=2, size=(28, 28))
    np.save(paths["object_set"] / "depth" / "001.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)

    paths["twins"].mkdir()
    image = Image.fromarray(np.zeros((28, 28, 3), np.uint8))
    image.save(paths["twins"] / "x.png")
    image.save(paths["twins"] / "x.jpg")
    paths["bad_image"].mkdir()
    (paths["bad_image"] / "y.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"junk" * 10)
    return {name: str(path) for name, path in paths.items()}


def snapshot(root: Path) -> dict[str, str]:
    """Every file and folder under ``root`` with a hash of its content and its mode: what "nothing changed" compares."""
    found = {}
    for path in sorted(root.rglob("*")):
        rel = path.relative_to(root).as_posix()
        mode = oct(path.stat().st_mode)
        found[rel] = f"dir {mode}" if path.is_dir() else f"{hashlib.sha256(path.read_bytes()).hexdigest()} {mode}"
    return found


def one_error_line(err: str, command: str) -> str:
    """The stderr of a failed command: no traceback, and its last line the one error line."""
    assert "Traceback" not in err, err[-2000:]
    lines = [line for line in err.replace("\r", "\n").splitlines() if line.strip()]
    errors = [line for line in lines if line.startswith(f"tokenadapt {command}: error:")]
    assert len(errors) == 1 and lines[-1] == errors[0], lines[-5:]
    return errors[0]


__all__ = ["TRAIN", "build", "one_error_line", "snapshot"]
