"""Sandbox training resumes exactly: a run stopped after a snapshot and resumed writes the same weights."""

import dataclasses

import pytest
import torch
from safetensors.torch import load_file

from tokenadapt.synthetic.sandbox import SandboxConfig, load_sandbox_model
from tokenadapt_lab import sandbox_train
from tokenadapt_lab.augment import AugmentConfig
from tokenadapt_lab.sandbox_train import (
    SandboxTrainConfig,
    checkpoint_path,
    load_checkpoint,
    renders_path,
    train_sandbox,
)

CFG = SandboxTrainConfig(train_images=8, val_images=4, steps=6, batch_size=2, warmup=2, log_every=3,
                         augment=AugmentConfig(), families=("room", "clutter"),
                         model=SandboxConfig(embed_dim=32, depth=2, num_heads=2, taps=(0, 0, 1, 1), features=8))


class Stop(Exception):
    pass


def _stop_after_first_checkpoint(monkeypatch):
    real = sandbox_train.save_checkpoint

    def save_then_stop(*args, **kwargs):
        real(*args, **kwargs)
        raise Stop  # the process dies right after its checkpoint is on disk

    monkeypatch.setattr(sandbox_train, "save_checkpoint", save_then_stop)


@pytest.mark.parametrize("cfg", [CFG, dataclasses.replace(CFG, precision="bf16", model=dataclasses.replace(
    CFG.model, stem="hybrid", stem_widths=(8, 8, 16), decoder="unet"))], ids=["fp32-augment", "bf16-hybrid-unet"])
def test_a_stopped_run_resumed_writes_the_weights_of_an_uninterrupted_one(tmp_path, monkeypatch, cfg):
    whole, _ = train_sandbox(cfg, progress=False, log=lambda m: None, out=tmp_path / "a.safetensors", snapshot_every=3)
    out = tmp_path / "b.safetensors"
    with monkeypatch.context() as patch:
        _stop_after_first_checkpoint(patch)
        with pytest.raises(Stop):
            train_sandbox(cfg, progress=False, log=lambda m: None, out=out, snapshot_every=3)
    assert checkpoint_path(out).is_file() and renders_path(out).is_file() and not out.exists()
    recipe, weights, state = load_checkpoint(checkpoint_path(out))
    assert state.step == 3 and recipe["steps"] == 6 and weights["pos_embed"].dtype == torch.float32
    assert state.optimizer["state"]
    lines = []
    resumed, summary = train_sandbox(cfg, progress=False, log=lines.append, out=out, snapshot_every=3, resume=True)
    assert any("resuming" in line and "step 3 of 6" in line for line in lines)
    assert any(line.startswith(f"loaded 8 training renders from {renders_path(out)}") for line in lines)
    a, b = load_file(str(tmp_path / "a.safetensors")), load_file(str(out))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert all(torch.equal(p, q) for p, q in zip(whole.state_dict().values(), resumed.state_dict().values()))
    assert not checkpoint_path(out).exists() and not checkpoint_path(tmp_path / "a.safetensors").exists()
    assert not renders_path(out).exists() and not renders_path(tmp_path / "a.safetensors").exists()
    assert summary["train_seconds"] > 0


def test_a_checkpoint_of_another_recipe_is_refused_and_left_as_it_was(tmp_path, monkeypatch, load_script):
    out = tmp_path / "s.safetensors"
    with monkeypatch.context() as patch:
        _stop_after_first_checkpoint(patch)
        with pytest.raises(Stop):
            train_sandbox(CFG, progress=False, log=lambda m: None, out=out, snapshot_every=3)
    before = checkpoint_path(out).read_bytes()
    with pytest.raises(ValueError, match=r"another recipe, \{'lr': \(0.0004, 0.001\)\}"):
        train_sandbox(dataclasses.replace(CFG, lr=1e-3), progress=False, log=lambda m: None, out=out, resume=True)
    assert checkpoint_path(out).read_bytes() == before and not out.exists()
    with pytest.raises(ValueError, match="not a tokenadapt sandbox model"):
        load_sandbox_model(checkpoint_path(out))  # a checkpoint is not a model file, and says so


def test_a_checkpoint_from_before_an_option_existed_resumes_as_its_default(tmp_path, monkeypatch):
    # a run started before stem_stride and target were options: its recipe has neither, and it used what their
    # defaults do now (stride 1, z-depth); resuming it with today's code must not call that another recipe
    out = tmp_path / "s.safetensors"
    with monkeypatch.context() as patch:
        _stop_after_first_checkpoint(patch)
        with pytest.raises(Stop):
            train_sandbox(CFG, progress=False, log=lambda m: None, out=out, snapshot_every=3)
    recipe, weights, state = load_checkpoint(checkpoint_path(out))
    del recipe["model"]["stem_stride"], recipe["target"]
    monkeypatch.setattr(sandbox_train, "load_checkpoint", lambda path: (recipe, weights, state))
    lines = []
    train_sandbox(CFG, progress=False, log=lines.append, out=out, snapshot_every=3, resume=True)
    assert any("step 3 of 6" in line for line in lines) and out.is_file()
    recipe["model"]["stem_stride"] = 2  # a saved option that differs is still another recipe
    checkpoint_path(out).touch()  # the finished run removed its checkpoint; the patched loader reads none
    with pytest.raises(ValueError, match=r"another recipe, \{'model'"):
        sandbox_train.resume_point(CFG, out)


def test_the_script_refuses_another_recipes_checkpoint_without_a_traceback(tmp_path, monkeypatch, capsys, load_script):
    out = tmp_path / "s.safetensors"
    argv = ["--recipe", "first", "--steps", "4", "--train-images", "6", "--embed-dim", "32", "--depth", "2", "--heads", "2", "--features", "8",
            "--snapshot-every", "2", "--out", str(out)]
    with monkeypatch.context() as patch:
        _stop_after_first_checkpoint(patch)
        with pytest.raises(Stop):
            load_script("train_sandbox").main(argv)
    with pytest.raises(SystemExit) as info:
        load_script("train_sandbox").main([*argv, "--lr", "1e-3", "--resume"])
    err = capsys.readouterr().err
    assert info.value.code == 2
    assert "another recipe" in err and "'lr'" in err and not out.exists()
    assert load_script("train_sandbox").main([*argv, "--resume"]) == 0  # the same options go on
    assert out.is_file() and not checkpoint_path(out).exists()
    assert "resuming" in capsys.readouterr().out


def test_resume_without_a_checkpoint_starts_at_step_zero_and_a_model_file_is_no_checkpoint(tmp_path):
    lines = []
    train_sandbox(dataclasses.replace(CFG, steps=2), progress=False, log=lines.append, out=tmp_path / "s.safetensors",
                  resume=True)
    assert any("no checkpoint" in line and "starting at step 0" in line for line in lines)
    with pytest.raises(ValueError, match="not a sandbox training checkpoint"):
        load_checkpoint(tmp_path / "s.safetensors")


def test_a_truncated_checkpoint_is_refused_before_rendering_and_left_as_it_was(tmp_path, monkeypatch):
    out = tmp_path / "s.safetensors"
    _stop_after_first_checkpoint(monkeypatch)
    with pytest.raises(Stop):
        train_sandbox(CFG, progress=False, log=lambda _: None, out=out, snapshot_every=3)
    ckpt = checkpoint_path(out)
    cut = ckpt.read_bytes()[:-100]  # an interrupted copy of it
    ckpt.write_bytes(cut)
    monkeypatch.setattr(sandbox_train, "training_set", lambda *a, **k: pytest.fail("rendered before refusing"))
    with pytest.raises(sandbox_train.ResumeError, match=r"s.resume.safetensors is not a readable safetensors file"):
        train_sandbox(CFG, progress=False, log=lambda _: None, out=out, resume=True)
    assert ckpt.read_bytes() == cut


def test_the_script_leaves_a_foreign_file_at_the_renders_path_alone_without_a_traceback(tmp_path, capsys, load_script):
    out = tmp_path / "s.safetensors"
    renders_path(out).write_bytes(b"not renders")
    argv = ["--recipe", "first", "--steps", "4", "--train-images", "6", "--embed-dim", "32", "--depth", "2", "--heads", "2", "--features", "8",
            "--snapshot-every", "2", "--out", str(out)]
    with pytest.raises(SystemExit) as info:
        load_script("train_sandbox").main(argv)
    err = capsys.readouterr().err
    assert info.value.code == 2 and "not a readable renders file" in err and "Traceback" not in err
    assert renders_path(out).read_bytes() == b"not renders" and not out.exists()


@pytest.mark.parametrize("native", [True, False], ids=["bf16-hardware", "emulated"])
def test_bf16_on_hardware_without_it_is_named_before_rendering(tmp_path, monkeypatch, native):
    monkeypatch.setattr(sandbox_train, "bf16_is_native", lambda device: native)
    lines = []
    train_sandbox(dataclasses.replace(CFG, steps=1, precision="bf16"), progress=False, log=lines.append,
                  out=tmp_path / "s.safetensors")
    warned = [i for i, line in enumerate(lines) if line.startswith("warning: precision='bf16' on cpu")]
    rendered = next(i for i, line in enumerate(lines) if "pinhole images" in line)
    assert len(warned) == (0 if native else 1) and all(i < rendered for i in warned)
    assert native or "--precision fp32" in lines[warned[0]]
    assert (tmp_path / "s.safetensors").is_file()  # a warning, not a refusal: the run trains


def test_bf16_is_native_asks_the_hardware():
    assert sandbox_train.bf16_is_native("cpu") == torch.ops.mkldnn._is_mkldnn_bf16_supported()
    assert not sandbox_train.bf16_is_native("meta")
