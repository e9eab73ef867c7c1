"""Inference: folders in, .npy + .png out, any image size, with or without a token file."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image
from recipe_helpers import oracle_adapter

import tokenadapt as ta
from tokenadapt.recipe import colorize, infer, predict


def _images(root, sizes) -> None:
    for i, (h, w) in enumerate(sizes):
        folder = root / ("sub" if i else "")
        folder.mkdir(parents=True, exist_ok=True)
        Image.fromarray(np.random.default_rng(i).integers(0, 256, (h, w, 3), dtype=np.uint8)).save(folder / f"{i}.png")


def test_predict_writes_npy_and_png_at_the_image_size(adapter, tmp_path) -> None:
    _images(tmp_path / "in", [(28, 42), (30, 45)])  # 30x45 is no multiple of the patch size 14
    records = predict(adapter, tmp_path / "in", tmp_path / "out")
    assert [r["npy"].relative_to(tmp_path / "out").as_posix() for r in records] == ["0.npy", "sub/1.npy"]
    for record, shape in zip(records, [(28, 42), (30, 45)]):
        depth = np.load(record["npy"])
        assert depth.shape == shape and depth.dtype == np.float32 and np.isfinite(depth).all()
        assert np.asarray(Image.open(record["png"])).shape == (*shape, 3)
    assert not list((tmp_path / "out").rglob("*.tmp"))  # atomic writes leave no temporaries


def test_predict_with_a_token_file_differs_and_leaves_the_model_clean(adapter, tmp_path) -> None:
    _images(tmp_path / "in", [(28, 28)])
    tokens = ta.add_calibration_tokens(adapter.model, m=2, blocks=adapter.blocks, init_std=1.0)
    tokens.save(tmp_path / "t.safetensors")
    tokens.remove()
    base = np.load(predict(adapter, tmp_path / "in", tmp_path / "a")[0]["npy"])
    tuned = np.load(predict(adapter, tmp_path / "in", tmp_path / "b", tokens=tmp_path / "t.safetensors")[0]["npy"])
    assert not np.allclose(base, tuned)
    assert ta.get_calibration_tokens(adapter.model) is None


def test_infer_resizes_to_a_valid_size_and_back() -> None:
    oracle = oracle_adapter("disparity")  # patch size 2: 5x7 runs at 6x8
    images = torch.rand(1, 3, 5, 7)
    out = infer(oracle, images)
    assert out.shape == (1, 5, 7)
    torch.testing.assert_close(infer(oracle, torch.rand(2, 3, 6, 8), size=(6, 8)).shape, torch.Size([2, 6, 8]))


def test_predict_refuses_to_overwrite_inputs_and_missing_inputs(tmp_path) -> None:
    _images(tmp_path, [(8, 8)])
    with pytest.raises(ValueError, match="would overwrite input 0.png"):
        predict(oracle_adapter(), tmp_path / "0.png", tmp_path)
    with pytest.raises(FileNotFoundError, match="neither an image file nor a folder"):
        predict(oracle_adapter(), tmp_path / "nope.png", tmp_path / "out")


def test_colorize_puts_near_bright() -> None:
    rgb = colorize(np.array([[1.0, 10.0]]), kind="depth", cmap="gray")
    assert rgb.shape == (1, 2, 3) and rgb[0, 0].sum() > rgb[0, 1].sum()
