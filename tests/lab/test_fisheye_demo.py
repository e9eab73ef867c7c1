"""examples/fisheye_demo.py --weights: another sandbox file, refused before anything is written when unreadable."""

import importlib.util
from pathlib import Path

import pytest

from tokenadapt.synthetic.sandbox import SandboxConfig, SandboxDepthModel, save_sandbox_model

DEMO = Path(__file__).resolve().parents[2] / "examples" / "fisheye_demo.py"


@pytest.fixture
def demo():
    spec = importlib.util.spec_from_file_location("fisheye_demo", DEMO)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_weights_names_the_sandbox_the_demo_runs_on(tmp_path, demo):
    config = SandboxConfig(img_size=32, embed_dim=32, depth=2, num_heads=2, taps=(0, 0, 1, 1), features=8,
                           stem="hybrid", decoder="unet", patch_size=16, stem_widths=(4, 8, 8, 8))
    path = save_sandbox_model(SandboxDepthModel(config), tmp_path / "hybrid.safetensors")
    assert demo.ensure_sandbox(path).config == config


@pytest.mark.parametrize("content, message", [(None, "no sandbox weights at"),
                                              (b"\x10\x00\x00\x00\x00\x00\x00\x00{not json", "not a readable safetensors")])
def test_unreadable_weights_are_a_usage_error_before_anything_is_written(tmp_path, demo, capsys, content, message):
    weights = tmp_path / "w.safetensors"
    if content is not None:
        weights.write_bytes(content)
    out = tmp_path / "demo_out"
    with pytest.raises(SystemExit) as info:
        demo.main(["--weights", str(weights), "--out", str(out)])
    err = capsys.readouterr().err
    assert info.value.code == 2 and message in err and str(weights) in err and "Traceback" not in err
    assert not out.exists()
    assert content is None or weights.read_bytes() == content


def test_missing_shipped_weights_are_trained_once_by_the_shipped_recipe_resumably(tmp_path, demo, monkeypatch):
    import tokenadapt.synthetic.sandbox as sandbox
    import tokenadapt_lab.sandbox_train as sandbox_train

    shipped = tmp_path / "weights" / "sandbox.safetensors"
    config = SandboxConfig(img_size=32, embed_dim=32, depth=2, num_heads=2, taps=(0, 0, 1, 1), features=8)
    calls = []

    def train(cfg, **kwargs):  # stands in for hours of training: records the call, writes a tiny model
        calls.append((cfg, kwargs))
        shipped.parent.mkdir()
        save_sandbox_model(SandboxDepthModel(config), shipped)

    monkeypatch.setattr(sandbox, "default_weights_path", lambda: shipped)
    monkeypatch.setattr(demo, "default_weights_path", lambda: shipped)
    monkeypatch.setattr(sandbox_train, "train_sandbox", train)
    assert demo.ensure_sandbox().config == config
    assert demo.ensure_sandbox().config == config  # the second call loads what the first trained
    (cfg, kwargs), = calls
    assert cfg == sandbox_train.RECIPES[sandbox_train.SHIPPED_RECIPE]
    assert kwargs["resume"] is True and 0 < kwargs["snapshot_every"] < cfg.steps
