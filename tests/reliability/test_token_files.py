"""Red team, token files: a file for another model, a model with no weights (``meta``), metadata of every
malformed shape, a huge header, a huge junk file and an unwritable folder each get one clear message, and
the model is left as it was."""

from __future__ import annotations

import json
import os
import resource
import struct
import tempfile

import pytest
import timm
import torch
from safetensors import safe_open
from safetensors.torch import save as st_save

import tokenadapt as ta
from tokenadapt.patch import patched_forward

FORMAT = "tokenadapt.calibration_tokens"


def _vit(dim: int = 32, depth: int = 2, **kwargs):
    torch.manual_seed(0)
    return timm.create_model("vit_tiny_patch16_224", pretrained=False, img_size=32, depth=depth, embed_dim=dim,
                             num_heads=2, num_classes=0, **kwargs).eval()


def _hf_vit(dim: int = 32, depth: int = 2):
    from transformers import ViTConfig, ViTModel

    config = ViTConfig(hidden_size=dim, num_hidden_layers=depth, num_attention_heads=2, intermediate_size=4 * dim,
                       image_size=32, patch_size=16)
    return ViTModel(config).eval()


def _untouched(model) -> bool:
    return ta.get_calibration_tokens(model) is None and all(patched_forward(b) is None for b in model.modules()) \
        and all(p.requires_grad for p in model.parameters())


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    root = tmp_path_factory.mktemp("token_files")
    ta.add_calibration_tokens(_vit(), m=2).save(root / "timm.safetensors", metadata={"camera": "a"})
    explicit = _vit()
    ta.add_calibration_tokens(explicit, m=2, blocks=list(explicit.blocks)).save(root / "explicit.safetensors")
    return root


# ------------------------------------------------------------------ the model the file is for
def test_a_file_for_another_model_class_is_refused_and_names_both_and_the_opt_in(saved):
    model = _hf_vit()
    with pytest.raises(ValueError) as info:
        ta.load_calibration_tokens(model, saved / "timm.safetensors")
    message = str(info.value)
    assert "was saved from a timm.models.vision_transformer.VisionTransformer (family 'timm')" in message
    assert "this model is a transformers.models.vit.modeling_vit.ViTModel (family 'hf')" in message
    assert "allow_other_model=True" in message
    assert _untouched(model)
    tokens = ta.load_calibration_tokens(model, saved / "timm.safetensors", allow_other_model=True)  # a transfer
    _, tensors = ta.read_token_file(saved / "timm.safetensors")
    assert tokens.family == "hf" and torch.equal(tokens["default"].detach(), tensors["default"])


def test_the_opt_in_still_checks_depth_and_width(saved):
    for model, what in ((_hf_vit(depth=3), "3 blocks"), (_hf_vit(dim=16), "16 wide")):
        with pytest.raises(ValueError, match=what):
            ta.load_calibration_tokens(model, saved / "timm.safetensors", allow_other_model=True)
        assert _untouched(model)


def test_a_subclass_is_another_class(saved):
    class Mine(timm.models.vision_transformer.VisionTransformer):
        pass

    model = Mine(img_size=32, depth=2, embed_dim=32, num_heads=2, num_classes=0)
    with pytest.raises(ValueError, match=r"this model is a .*Mine"):
        ta.load_calibration_tokens(model, saved / "timm.safetensors", blocks=list(model.blocks))
    assert ta.get_calibration_tokens(model) is None


def test_explicit_blocks_files_load_back_into_the_same_class(saved):
    """A file saved with blocks= records family "explicit": compared by class alone, either way round."""
    assert ta.read_token_file(saved / "explicit.safetensors")[0]["family"] == "explicit"
    assert ta.load_calibration_tokens(_vit(), saved / "explicit.safetensors").family == "timm"
    model = _vit()
    assert ta.load_calibration_tokens(model, saved / "timm.safetensors", blocks=list(model.blocks)).family == "explicit"
    with pytest.raises(ValueError, match="allow_other_model=True"):
        ta.load_calibration_tokens(_hf_vit(), saved / "explicit.safetensors")


def test_a_model_that_already_has_tokens_is_compared_by_its_own_class(saved):
    model = _hf_vit()
    ta.add_calibration_tokens(model, m=2, name="mine")
    with pytest.raises(ValueError, match="ViTModel"):
        ta.load_calibration_tokens(model, saved / "timm.safetensors")
    assert ta.get_calibration_tokens(model).names == ["mine"]


# ------------------------------------------------------------------ a model without weights
def test_a_meta_model_is_refused_on_load_and_on_add(saved):
    with torch.device("meta"):
        model = _vit()
    for call in (lambda: ta.load_calibration_tokens(model, saved / "timm.safetensors"),
                 lambda: ta.add_calibration_tokens(model, m=2)):
        with pytest.raises(ValueError, match=r"weights on the 'meta' device .*Materialise the model first"):
            call()
        assert ta.get_calibration_tokens(model) is None and all(patched_forward(b) is None for b in model.blocks)


def test_a_model_moved_to_meta_after_adding_is_refused_too(saved):
    model = _vit()
    ta.add_calibration_tokens(model, m=2, name="a").save(saved / "a.safetensors")
    model.to("meta")
    with pytest.raises(ValueError, match="'meta' device"):
        ta.load_calibration_tokens(model, saved / "timm.safetensors")
    assert ta.get_calibration_tokens(model).names == ["a"]


# ------------------------------------------------------------------ malformed metadata
def _header(path):
    with safe_open(str(path), "pt") as handle:
        return json.loads(handle.metadata()["tokenadapt"])


def _edit(header, **changes):
    return json.dumps({**header, **changes})


def _set(header, **changes):
    return _edit(header, sets={"default": {**header["sets"]["default"], **changes}})


METADATA = [  # (id, the "tokenadapt" metadata as a function of the good header, a part of the message)
    ("a number", lambda h: "5", "the tokenadapt metadata is a number 5; expected a JSON object"),
    ("a nested list", lambda h: "[[1]]", "the tokenadapt metadata is a list [[1]]; expected a JSON object"),
    ("null", lambda h: "null", "the tokenadapt metadata is null; expected a JSON object"),
    ("a string", lambda h: '"x"', "the tokenadapt metadata is a string 'x'"),
    ("not JSON", lambda h: "{", "the tokenadapt metadata is not valid JSON"),
    ("keys missing", lambda h: '{"format_version": 2}', "lacks ['dim', 'model_class', 'num_blocks', 'sets']"),
    ("user a string", lambda h: _edit(h, user="hello"), "has user='hello'; expected a JSON object"),
    ("user a list", lambda h: _edit(h, user=[1]), "has user=[1]; expected a JSON object"),
    ("sets a list", lambda h: _edit(h, sets=[1]), "has sets=[1]; expected a non-empty JSON object"),
    ("sets empty", lambda h: _edit(h, sets={}), "has sets={}; expected a non-empty JSON object"),
    ("num_blocks a string", lambda h: _edit(h, num_blocks="2"), "has num_blocks='2'; expected an int >= 1"),
    ("dim a float", lambda h: _edit(h, dim=32.0), "has dim=32.0; expected an int >= 1"),
    ("model_class a number", lambda h: _edit(h, model_class=5), "has model_class=5; expected a class name"),
    ("family a list", lambda h: _edit(h, family=[1]), "has family=[1]; expected a backend name"),
    ("version a string", lambda h: _edit(h, tokenadapt_version=3), "has tokenadapt_version=3; expected a version"),
    ("format_version a bool", lambda h: _edit(h, format_version=True), "format_version True; this tokenadapt"),
    ("format_version 3", lambda h: _edit(h, format_version=3), "format_version 3; this tokenadapt"),
    ("set a list", lambda h: _edit(h, sets={"default": [1]}), "set 'default' config is a list [1]"),
    ("set dtype a number", lambda h: _set(h, dtype=5), "set 'default' has dtype 5; expected one of"),
    ("set m a string", lambda h: _set(h, m="2"), "set 'default' has an invalid config: m='2'"),
    ("set layers a dict", lambda h: _set(h, layers={"a": 1}), "layers={'a': 1}; expected a list of ints"),
    ("set dim disagrees", lambda h: _set(h, dim=16), "set 'default' has dim=16 but the file header says 32"),
    ("set decoder a string", lambda h: _set(h, decoder="x"), "invalid decoder adapter config"),
    ("set tokens a string", lambda h: _set(h, tokens="yes"), "set 'default' has tokens='yes'"),
]


@pytest.mark.parametrize("case", METADATA, ids=[c[0] for c in METADATA])
def test_malformed_metadata_gets_a_clear_message(saved, tmp_path, case):
    _, make, message = case
    _, tensors = ta.read_token_file(saved / "timm.safetensors")
    path = tmp_path / "bad.safetensors"
    path.write_bytes(st_save(tensors, metadata={"format": FORMAT, "tokenadapt": make(_header(saved /
                                                                                            "timm.safetensors"))}))
    model = _vit()
    for call in (ta.read_token_file, ta.read_metadata, lambda p: ta.load_calibration_tokens(model, p)):
        with pytest.raises(ta.TokenFileError) as info:
            call(path)
        assert str(info.value).startswith(f"{path}: ") and message in str(info.value)
    assert _untouched(model)


def test_a_10_mb_header_is_refused_for_its_size(saved, tmp_path):
    _, tensors = ta.read_token_file(saved / "timm.safetensors")
    path = tmp_path / "big.safetensors"
    metadata = {"format": FORMAT, "tokenadapt": json.dumps(_header(saved / "timm.safetensors")), "pad": "x" * (10 << 20)}
    path.write_bytes(st_save(tensors, metadata=metadata))
    with pytest.raises(ta.TokenFileError, match=r"header claims 104\d{5} bytes; token file headers are under 1048576"):
        ta.read_token_file(path)


def test_a_400_mb_junk_file_is_refused_without_reading_it(tmp_path):
    path = tmp_path / "junk.safetensors"
    with path.open("wb") as handle:  # a sparse file: 400 MB on paper, nothing on the disk
        handle.write(struct.pack("<Q", 2) + b"{}")
        handle.truncate(400 << 20)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with pytest.raises(ta.TokenFileError, match=r"has 419430390 data bytes but its tensors use 0"):
        ta.read_token_file(path)
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - peak < 50 << 10  # KiB: far below 400 MB


# ------------------------------------------------------------------ save
def test_save_refuses_a_string_for_names(tmp_path):
    tokens = ta.add_calibration_tokens(_vit(), m=2)
    with pytest.raises(TypeError, match=r"names='default' is one string; pass a list .* names=\['default'\]"):
        tokens.save(tmp_path / "t.safetensors", names="default")
    assert list(tmp_path.iterdir()) == []


def test_save_refuses_non_finite_tokens_and_writes_nothing(tmp_path):
    tokens = ta.add_calibration_tokens(_vit(), m=2)
    with torch.no_grad():
        tokens["default"][0, 0, 0] = float("inf")
    with pytest.raises(ValueError, match="holds NaN or infinite values; nothing was written"):
        tokens.save(tmp_path / "t.safetensors")
    assert list(tmp_path.iterdir()) == []


def test_an_unwritable_folder_names_the_target_not_the_temp_file(tmp_path, monkeypatch):
    target = tmp_path / "ro" / "tokens.safetensors"
    target.parent.mkdir()
    tokens = ta.add_calibration_tokens(_vit(), m=2)
    if os.geteuid() == 0:  # root writes anywhere: make the temporary file fail as a read-only folder would
        def refuse(*args, **kwargs):
            raise PermissionError(13, "Permission denied", str(target.parent / ".tokens.safetensors.x.tmp"))

        monkeypatch.setattr(tempfile, "mkstemp", refuse)
    else:
        target.parent.chmod(0o555)
    try:
        with pytest.raises(PermissionError) as info:
            tokens.save(target)
    finally:
        target.parent.chmod(0o755)
    assert info.value.filename == str(target) and ".tmp" not in str(info.value)
    assert f"the folder {str(target.parent)!r} must be writable" in str(info.value)
    assert list(target.parent.iterdir()) == []
