"""Red team, property-based: random (mostly bad) arguments to the public calls either work or raise a
clear error (ValueError, TypeError, KeyError, OSError) and then leave everything exactly as before: the
model's state_dict, outputs, ``requires_grad`` flags, patch state, token sets and selection, and the files
on disk. Tiny models and modest ``max_examples`` keep the module fast on one core."""

from __future__ import annotations

import math

import pytest
import timm
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from reliability_helpers import snapshot
from torch import nn

import tokenadapt as ta
from tokenadapt import fisheye
from tokenadapt.patch import patched_forward
from tokenadapt.recipe import TrainConfig

CLEAR = (ValueError, TypeError, KeyError, OSError)
FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                       HealthCheck.too_slow])
X = torch.rand(2, 3, 32, 32, generator=torch.Generator().manual_seed(0))


def _vit(dim: int = 32, depth: int = 2) -> nn.Module:
    torch.manual_seed(0)
    return timm.create_model("vit_tiny_patch16_224", pretrained=False, img_size=32, depth=depth, embed_dim=dim,
                             num_heads=2, num_classes=0).eval()


def _state(model: nn.Module) -> dict[str, object]:
    """Everything "nothing changed" compares."""
    tokens = ta.get_calibration_tokens(model)
    with torch.no_grad():
        out = model(X)
    return {
        "state_dict": {k: v.clone() for k, v in model.state_dict().items()},
        "flags": [(n, p.requires_grad) for n, p in model.named_parameters()],
        "output": out,
        "patched": [patched_forward(b) is not None for b in model.blocks],
        "sets": None if tokens is None else (tokens.names, tokens.active, {k: v.clone() for k, v in
                                                                         tokens.state_dict().items()}),
        "training": model.training,
    }


def _same(a: dict[str, object], b: dict[str, object]) -> bool:
    def equal(x: object, y: object) -> bool:
        if isinstance(x, torch.Tensor):
            return isinstance(y, torch.Tensor) and torch.equal(x, y)
        if isinstance(x, dict):
            return isinstance(y, dict) and x.keys() == y.keys() and all(equal(x[k], y[k]) for k in x)
        if isinstance(x, (list, tuple)):
            return isinstance(y, (list, tuple)) and len(x) == len(y) and all(map(equal, x, y))
        return x == y

    return equal(a, b)


def _pick(*values: object) -> st.SearchStrategy[object]:
    return st.sampled_from(values)


def _draw(data: st.DataObject, pools: dict[str, st.SearchStrategy[object]]) -> dict[str, object]:
    """A few of the arguments (the rest left at their defaults), so each bad value gets its turn."""
    keys = data.draw(st.lists(st.sampled_from(sorted(pools)), max_size=3, unique=True), label="arguments")
    return {k: data.draw(pools[k], label=k) for k in keys}


BAD_FLOATS = (math.nan, math.inf, -1.0, 1e300, "x", None, True, [0.1])


# ------------------------------------------------------------------ add_calibration_tokens
ADD_ARGS = {
    "layers": _pick(None, 0, -1, 2, -3, [], [0, 0], "0", 1.5, [True], (0, 1), [0, 9]),
    "m": _pick(1, 2, 0, -1, 1.5, "2", True, None, 10**12),
    "mode": _pick("layerwise", "single", "shared", "x", None, 5),
    "name": _pick("default", "b", "", "a b", 5, None, "x" * 70, "a"),
    "init": _pick("normal", "zeros", "x", None),
    "init_std": _pick(0.02, 0.0, *BAD_FLOATS),
    "freeze_base": _pick(True, False, "no", None),
    "generator": _pick(None, "x", 5),
    "decoder_kind": _pick(None, "affine", "x"),
    "decoder": _pick(None, "x", [nn.Conv2d(3, 3, 1)]),
    "with_tokens": _pick(True, False, "x"),
    "dim": _pick(None, -1, "x", 32),
    "blocks": _pick(None, "x", 5, [], [nn.Linear(2, 2)]),
}


@pytest.fixture(scope="module")
def with_a_set():
    model = _vit()
    ta.add_calibration_tokens(model, m=2, name="a", generator=torch.Generator().manual_seed(1))
    return model


@pytest.mark.parametrize("start", ["bare", "with a set"])
@FAST
@given(data=st.data())
def test_add_calibration_tokens_fails_cleanly(start, data, with_a_set):
    model = with_a_set if start == "with a set" else _BARE
    kwargs = _draw(data, ADD_ARGS)
    before = _state(model)
    names = [] if ta.get_calibration_tokens(model) is None else ta.get_calibration_tokens(model).names
    try:
        tokens = ta.add_calibration_tokens(model, **kwargs)
    except (*CLEAR, RuntimeError) as err:
        assert not isinstance(err, RuntimeError) or "allocate" in str(err)  # m=10**12: out of memory, up front
        assert _same(_state(model), before)
        return
    assert all(torch.isfinite(p).all() for p in tokens.parameters())
    new = [n for n in tokens.names if n not in names]  # undo the success so the next example starts clean
    if names:
        tokens.delete_set(*new)
        tokens.use(before["sets"][1])  # type: ignore[index]
    else:
        tokens.remove()
    assert _same(_state(model), before)


_BARE = _vit()


def test_a_failure_after_patching_is_undone(monkeypatch, with_a_set, tmp_path):
    """Out of memory (or anything) inside the call, after the model was patched: rolled back."""
    tokens = ta.get_calibration_tokens(with_a_set)
    tokens.save(tmp_path / "a.safetensors")
    other = _vit()
    ta.add_calibration_tokens(other, m=2, name="b").save(tmp_path / "ab.safetensors")  # two files, two sets
    ta.load_calibration_tokens(other, tmp_path / "a.safetensors").save(tmp_path / "two.safetensors")

    def oom(*args, **kwargs):
        raise MemoryError("simulated out of memory")

    monkeypatch.setattr(ta.CalibrationTokens, "register_parameter", oom)
    for model in (_BARE, with_a_set):
        before = _state(model)
        with pytest.raises(MemoryError):
            ta.add_calibration_tokens(model, m=2, name="c")
        assert _same(_state(model), before)
        with pytest.raises(MemoryError):
            ta.load_calibration_tokens(model, tmp_path / "two.safetensors", rename={"a": "x", "b": "y"})
        assert _same(_state(model), before)


# ------------------------------------------------------------------ load_calibration_tokens
@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("files")
    ta.add_calibration_tokens(_vit(), m=2, layers=[1]).save(root / "ok.safetensors")
    ta.add_calibration_tokens(_vit(dim=16), m=2).save(root / "narrow.safetensors")
    ta.add_calibration_tokens(_vit(depth=3), m=2).save(root / "deep.safetensors")
    ta.add_calibration_tokens(_vit(), m=2, name="a").save(root / "a.safetensors")
    (root / "junk.safetensors").write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json at all}")
    (root / "folder").mkdir()
    return root


LOAD_ARGS = {
    "names": _pick(None, [], ["nope"], "default", [5], ["default", "default"], ["default"], 5),
    "rename": _pick(None, {"default": "x y"}, {"default": 5}, "x", {"nope": "b"}, {"default": "c"}, {5: "c"}),
    "blocks": _pick(None, [], "x"),
    "expect": _pick(None, {"mode": "single"}, {"bad": 1}, 5, {"m": 2}, {"layers": 5}, {"layers": [1]}),
    "freeze_base": _pick(True, False, "yes"),
    "allow_other_model": _pick(False, True, "yes"),
    "decoder": _pick(None, "x"),
}
FILES = ("ok", "narrow", "deep", "a", "junk", "folder", "missing")


@pytest.mark.parametrize("start", ["bare", "with a set"])
@FAST
@given(data=st.data())
def test_load_calibration_tokens_fails_cleanly(start, data, files, with_a_set):
    model = with_a_set if start == "with a set" else _BARE
    name = data.draw(st.sampled_from(FILES), label="file")
    path = files / (name if name == "folder" else f"{name}.safetensors")
    kwargs = _draw(data, LOAD_ARGS)
    before, disk = _state(model), snapshot(files)
    names = [] if ta.get_calibration_tokens(model) is None else ta.get_calibration_tokens(model).names
    try:
        tokens = ta.load_calibration_tokens(model, path, **kwargs)
    except CLEAR:
        assert _same(_state(model), before)
        assert snapshot(files) == disk
        return
    assert name in ("ok", "a")
    new = [n for n in tokens.names if n not in names]
    if names:
        for n in new:
            tokens.delete_set(n)
        tokens.use(before["sets"][1])  # type: ignore[index]
    else:
        tokens.remove()
    assert _same(_state(model), before)


# ------------------------------------------------------------------ use and save
@FAST
@given(selection=_pick(5, [], ["nope"], ("a", "nope"), {"a"}, b"x", [5], "nope", ["a", 3], 1.5, [[None]], "A"))
def test_use_fails_cleanly(selection, with_a_set):
    tokens = ta.get_calibration_tokens(with_a_set)
    tokens.use(["a", None])
    before = _state(with_a_set)
    with pytest.raises(CLEAR):
        tokens.use(selection)
    assert _same(_state(with_a_set), before)


SAVE_ARGS = {
    "metadata": _pick(None, 5, "x", {"a": math.nan}, {1: 2}, {"a": "x" * 5000}, {"a": object()}, {"ok": [1, 2]}),
    "names": _pick(None, "a", [], ["nope"], [5], ["a"], ("a", "a")),
}
TARGETS = ("existing", "new", "folder", "in a missing folder", "under a file", "")


@FAST
@given(data=st.data())
def test_save_fails_cleanly(data, with_a_set, tmp_path_factory):
    root = tmp_path_factory.mktemp("save")
    (root / "existing.safetensors").write_bytes(b"the old file")
    (root / "existing.safetensors").chmod(0o640)
    (root / "folder").mkdir()
    (root / "afile").write_text("x")
    where = data.draw(st.sampled_from(TARGETS), label="target")
    path = {"existing": root / "existing.safetensors", "new": root / "new.safetensors", "folder": root / "folder",
            "in a missing folder": root / "no" / "t.safetensors", "under a file": root / "afile" / "t.safetensors",
            "": ""}[where]
    kwargs = _draw(data, SAVE_ARGS)
    tokens = ta.get_calibration_tokens(with_a_set)
    before, disk = _state(with_a_set), snapshot(root)
    try:
        tokens.save(path, **kwargs)
    except CLEAR:
        assert snapshot(root) == disk
        assert _same(_state(with_a_set), before)
        return
    assert where in ("existing", "new")
    assert _same(_state(with_a_set), before)
    assert ta.read_token_file(path)[0]["sets"].keys() == {"a"}
    assert oct(path.stat().st_mode & 0o777) == ("0o640" if where == "existing" else oct(0o666 & ~_umask()))


def _umask() -> int:
    import os

    mask = os.umask(0)
    os.umask(mask)
    return mask


# ------------------------------------------------------------------ cameras and TrainConfig
NUMBER = _pick(100.0, 16.0, 0.0, -5.0, 0.1, *BAD_FLOATS, torch.tensor([50.0, 60.0]), torch.tensor([[1.0]]),
               torch.tensor([1.0, 2.0, 3.0]), torch.tensor(3), torch.tensor(math.nan))
SIZE = _pick(32, 0, -1, 32.0, "32", None, True, 10**9)
CAMERAS = {
    fisheye.Pinhole: ("fx", "fy", "cx", "cy"),
    fisheye.KannalaBrandt: ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4"),
    fisheye.UnifiedCamera: ("fx", "fy", "cx", "cy", "xi", "k1", "k2", "p1", "p2"),
    fisheye.BrownConrady: ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "p1", "p2"),
}


@settings(max_examples=120, deadline=None)
@given(data=st.data())
def test_camera_constructors_fail_cleanly(data):
    cls = data.draw(st.sampled_from(list(CAMERAS)), label="camera")
    values = {n: data.draw(NUMBER, label=n) for n in CAMERAS[cls]}
    values.update(width=data.draw(SIZE, label="width"), height=data.draw(SIZE, label="height"))
    given_tensors = {n: v.clone() for n, v in values.items() if isinstance(v, torch.Tensor)}
    try:
        camera = cls(**values)
    except (ValueError, TypeError) as err:
        assert str(err)  # a message, and (below) nothing the caller passed was modified
    else:
        assert all(torch.isfinite(p).all() for p in camera.params().values())
        assert bool((camera.fx > 0).all() and (camera.fy > 0).all())
    assert all(torch.equal(values[n], v) for n, v in given_tensors.items() if not v.isnan().any())


@settings(max_examples=60, deadline=None)
@given(fov=_pick(90.0, 0.0, 180.0, 400.0, -1.0, *BAD_FLOATS), cls=_pick(fisheye.Pinhole, fisheye.UnifiedCamera),
       size=SIZE)
def test_camera_from_fov_fails_cleanly(fov, cls, size):
    try:
        camera = cls.from_fov(fov, size, size)
    except (ValueError, TypeError):
        return
    assert all(torch.isfinite(p).all() for p in camera.params().values())


FINITE_BAD = tuple(v for v in BAD_FLOATS if v != 1e300)  # a huge lr or cache size is odd, not wrong
TRAIN_VALUES = {
    "steps": _pick(0, -1, 1.5, "10", True), "batch_size": _pick(0, "2", None), "lr": _pick(0.0, *FINITE_BAD),
    "betas": _pick((0.9,), (2.0, 0.5), "ab", (0.9, math.nan), None), "size": _pick((28,), 5, (28, 28.0), (0, 28)),
    "m": _pick(0, "8", True), "layers": _pick([], ("a",), 5.0, [0, 0]), "mode": _pick("x", None),
    "init_std": _pick(*BAD_FLOATS), "source_fov": _pick(0.0, 180.0, *BAD_FLOATS),
    "fov_range": _pick((200.0, 100.0), (100.0,), 5, (math.nan, 1.0)), "coeff_range": _pick((1.0, -1.0), "x"),
    "axis_tilt": _pick((0.0, 40.0), (-1.0, 0.0)), "teacher_cache_gb": _pick(-1.0, *FINITE_BAD),
    "seed": _pick("x", 1.5, None), "set_name": _pick("a b", 5, ""), "supervised": _pick("yes", 1, None),
    "num_workers": _pick(-1, 1.5), "decoder_rank": _pick(0, "4"), "amp": _pick("fp32", None),
}


@settings(max_examples=150, deadline=None)
@given(data=st.data())
def test_train_config_names_the_bad_option(data):
    key = data.draw(st.sampled_from(sorted(TRAIN_VALUES)), label="option")
    value = data.draw(TRAIN_VALUES[key], label="value")
    with pytest.raises(ValueError) as info:
        TrainConfig(**{key: value})
    assert f"{key}=" in str(info.value)
