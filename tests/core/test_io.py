"""The token file: format, metadata, size, atomic save, and every failure mode."""

import json
import os
import struct

import pytest
import timm
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from safetensors.torch import save_file

import tokenadapt as ta
from tokenadapt.io import MAX_USER_METADATA, TokenFileError


def _vit(depth=3, dim=48):
    torch.manual_seed(0)
    return timm.create_model("vit_tiny_patch16_224", pretrained=False, img_size=32, depth=depth, embed_dim=dim, num_heads=2, num_classes=0).eval()


@pytest.fixture()
def saved(tmp_path):
    model = _vit()
    tokens = ta.add_calibration_tokens(model, layers=[0, 2], m=4, name="cam_a")
    path = tmp_path / "cam.safetensors"
    tokens.save(path, metadata={"camera": "fisheye 190"})
    return path


def _raw_header(path):
    data = path.read_bytes()
    (n,) = struct.unpack("<Q", data[:8])
    return json.loads(data[8 : 8 + n])


def test_file_is_self_describing(saved):
    header = _raw_header(saved)
    assert header["cam_a"]["shape"] == [2, 4, 48]
    meta = json.loads(header["__metadata__"]["tokenadapt"])
    assert meta["format_version"] == 2 and meta["tokenadapt_version"] == ta.__version__
    assert meta["num_blocks"] == 3 and meta["dim"] == 48
    assert meta["model_class"] == "timm.models.vision_transformer.VisionTransformer"
    assert meta["sets"]["cam_a"] == {
        "name": "cam_a", "mode": "layerwise", "layers": [0, 2], "m": 4, "dim": 48, "num_blocks": 3,
        "init": "normal", "init_std": 0.02, "dtype": "float32", "tokens": True, "decoder": None,
    }
    assert meta["user"] == {"camera": "fisheye 190"}


def test_version_1_files_still_load(tmp_path):
    # A file as tokenadapt wrote it before decoder adapters: format_version 1, no "tokens"/"decoder" entries.
    values = torch.randn(2, 4, 48)
    header = {"format_version": 1, "tokenadapt_version": "0.1.0", "family": "timm",
              "model_class": "timm.models.vision_transformer.VisionTransformer",
              "num_blocks": 3, "dim": 48, "user": {},
              "sets": {"old": {"name": "old", "mode": "layerwise", "layers": [0, 2], "m": 4, "dim": 48,
                               "num_blocks": 3, "init": "normal", "init_std": 0.02, "dtype": "float32"}}}
    path = tmp_path / "v1.safetensors"
    save_file({"old": values}, path, metadata={"format": "tokenadapt.calibration_tokens", "tokenadapt": json.dumps(header)})
    tokens = ta.load_calibration_tokens(_vit(), path)
    assert torch.equal(tokens["old"].detach(), values) and tokens.decoder is None


def test_unknown_format_version_is_refused(tmp_path, saved):
    header = _raw_header(saved)
    meta = json.loads(header["__metadata__"]["tokenadapt"])
    meta["format_version"] = 3
    tensors = ta.read_token_file(saved)[1]
    path = tmp_path / "v3.safetensors"
    save_file(tensors, path, metadata={"format": "tokenadapt.calibration_tokens", "tokenadapt": json.dumps(meta)})
    with pytest.raises(TokenFileError, match=r"format_version 3.*reads versions \[1, 2\]"):
        ta.read_token_file(path)


def test_size_is_payload_plus_at_most_4_kib(tmp_path):
    tokens = ta.add_calibration_tokens(_vit(), m=8)
    big = {"note": "x" * (MAX_USER_METADATA - 20)}
    size = tokens.save(tmp_path / "t.safetensors", metadata=big)
    payload = tokens.num_parameters() * 4
    assert size == os.path.getsize(tmp_path / "t.safetensors")
    assert payload < size <= payload + 4096
    with pytest.raises(ValueError, match="at most 2048"):
        tokens.save(tmp_path / "u.safetensors", metadata={"note": "x" * MAX_USER_METADATA})
    with pytest.raises(TypeError, match="JSON-serialisable"):
        tokens.save(tmp_path / "u.safetensors", metadata={"t": torch.zeros(1)})
    assert not (tmp_path / "u.safetensors").exists()


def test_save_is_atomic(tmp_path, monkeypatch):
    tokens = ta.add_calibration_tokens(_vit())
    path = tmp_path / "t.safetensors"
    tokens.save(path)
    before = path.read_bytes()
    with torch.no_grad():
        tokens["default"].add_(1)

    def broken_replace(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", broken_replace)
    with pytest.raises(OSError, match="disk full"):
        tokens.save(path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["t.safetensors"]  # no temp file left


def test_save_errors(tmp_path):
    tokens = ta.add_calibration_tokens(_vit())
    with pytest.raises(FileNotFoundError, match="does not exist; create it first"):
        tokens.save(tmp_path / "nope" / "t.safetensors")
    with pytest.raises(KeyError, match="no token set named 'x'"):
        tokens.save(tmp_path / "t.safetensors", names=["x"])


def _assert_untouched(model, images, before):
    assert ta.get_calibration_tokens(model) is None
    assert all("forward" not in b.__dict__ for b in model.blocks)
    with torch.no_grad():
        assert torch.equal(model(images), before)


@pytest.mark.parametrize(
    "model_kw, expect, match",
    [
        (dict(depth=4), None, "3-block model.*this model has 4 blocks"),
        (dict(dim=32), None, "width 48.*32 wide"),
        ({}, {"mode": "single"}, "mode='layerwise'; expected mode='single'"),
        ({}, {"layers": [0, 1]}, r"layers=\[0, 2\]; expected layers=\[0, 1\]"),
    ],
)
def test_mismatch_errors_name_expected_and_actual(saved, model_kw, expect, match):
    model, images = _vit(**model_kw), torch.rand(1, 3, 32, 32)
    with torch.no_grad():
        before = model(images)
    with pytest.raises(ValueError, match=match):
        ta.load_calibration_tokens(model, saved, expect=expect)
    _assert_untouched(model, images, before)


def test_name_conflict_and_rename(saved):
    model = _vit()
    tokens = ta.add_calibration_tokens(model, name="cam_a")
    with pytest.raises(ValueError, match="already has a token set named 'cam_a'.*rename="):
        ta.load_calibration_tokens(model, saved)
    assert tokens.names == ["cam_a"]
    ta.load_calibration_tokens(model, saved, rename={"cam_a": "cam_b"})
    assert tokens.names == ["cam_a", "cam_b"] and tokens.config("cam_b").layers == (0, 2)


def test_foreign_and_missing_files(tmp_path):
    model = _vit()
    with pytest.raises(FileNotFoundError, match="does not exist"):
        ta.load_calibration_tokens(model, tmp_path / "missing.safetensors")
    plain = tmp_path / "plain.safetensors"
    save_file({"w": torch.zeros(1, 2, 48)}, plain)
    with pytest.raises(TokenFileError, match="not a tokenadapt token file"):
        ta.load_calibration_tokens(model, plain)
    text = tmp_path / "notes.txt"
    text.write_text("hello, I am not safetensors at all")
    with pytest.raises(TokenFileError):
        ta.load_calibration_tokens(model, text)
    pickled = tmp_path / "tokens.pt"
    torch.save({"default": torch.zeros(3, 8, 48)}, pickled)
    with pytest.raises(TokenFileError):
        ta.load_calibration_tokens(model, pickled)
    assert ta.get_calibration_tokens(model) is None


def test_nan_tokens_are_refused(tmp_path):
    tokens = ta.add_calibration_tokens(_vit())
    path = tmp_path / "t.safetensors"
    tokens.save(path)
    before = path.read_bytes()
    with torch.no_grad():
        tokens["default"][0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN or infinite"):
        tokens.save(path)
    assert path.read_bytes() == before  # nothing written
    # A file whose values were damaged after saving is refused on load.
    (size,) = struct.unpack("<Q", before[:8])
    body = 8 + size
    path.write_bytes(before[:body] + struct.pack("<f", float("nan")) + before[body + 4 :])
    with pytest.raises(TokenFileError, match="NaN"):
        ta.load_calibration_tokens(_vit(), path)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_mutated_and_truncated_files_raise_only_documented_errors(saved, tmp_path, data):
    original = saved.read_bytes()
    blob = bytearray(original)
    if data.draw(st.booleans(), label="truncate"):
        blob = blob[: data.draw(st.integers(0, len(blob) - 1), label="length")]
    else:
        for _ in range(data.draw(st.integers(1, 8), label="flips")):
            pos = data.draw(st.integers(0, len(blob) - 1), label="pos")
            blob[pos] = data.draw(st.integers(0, 255), label="byte")
    path = tmp_path / "mutated.safetensors"
    path.write_bytes(bytes(blob))
    model, images, before = _SHARED_MODEL
    try:
        tokens = ta.load_calibration_tokens(model, path)
    except (TokenFileError, ValueError):  # documented: TokenFileError, or a mismatch ValueError
        _assert_untouched(model, images, before)
    else:  # a flip that only changed token values (or changed nothing)
        assert tokens.config(tokens.names[0]).shape[2] == 48
        tokens.remove()


def _shared_model():
    model = _vit()
    images = torch.rand(1, 3, 32, 32, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        return model, images, model(images)


_SHARED_MODEL = _shared_model()
