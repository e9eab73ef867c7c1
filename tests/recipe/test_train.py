"""Token training: the loss goes down, resume is exact, DDP keeps ranks identical, bad input fails clearly."""

from __future__ import annotations

import json
import math
import os

import pytest
import timm
import torch
import torch.multiprocessing as mp
from recipe_helpers import free_port
from torch import nn
from torch.utils.data import TensorDataset

import tokenadapt as ta
from tokenadapt.models import GenericAdapter
from tokenadapt.recipe import TrainConfig, TrainingError, train_tokens
from tokenadapt.recipe.loss import masked_loss


class _TinyDepth(nn.Module):
    """A tiny timm-ViT depth model with a smooth, positive output (softplus head)."""

    def __init__(self):
        super().__init__()
        self.encoder = timm.create_model("vit_tiny_patch16_224", pretrained=False, img_size=28, patch_size=7,
                                         embed_dim=32, depth=3, num_heads=2, num_classes=0, dynamic_img_size=True)
        self.head = nn.Linear(32, 1)

    def forward(self, x):  # (B, 3, H, W) -> (B, H/7, W/7)
        tokens = self.encoder.forward_features(x)[:, 1:]  # (B, N, C)
        return nn.functional.softplus(self.head(tokens)).view(x.shape[0], x.shape[-2] // 7, x.shape[-1] // 7)


def tiny_depth_model():
    """Not Depth Anything: a tiny model whose random init gives informative gradients."""
    torch.manual_seed(0)
    return GenericAdapter(_TinyDepth().eval())


def _images(n=8, size=28, seed=0):
    g = torch.Generator().manual_seed(seed)
    base = torch.rand(n, 3, 7, 7, generator=g)  # smooth images: upsampled noise
    return torch.nn.functional.interpolate(base, size=(size, size), mode="bilinear", align_corners=False)


def _cfg(**kw):
    base = dict(steps=6, batch_size=4, size=(28, 28), m=2, lr=2e-2, log_every=1, checkpoint_every=3, source_fov=70.0)
    base.update(kw)
    return TrainConfig(**base)


def test_masked_loss_against_hand_values():
    pred = torch.tensor([[[1.0, 2.0], [0.0, 5.0]]])
    target = torch.tensor([[[2.0, 2.0], [3.0, 0.0]]])
    valid = torch.tensor([[[True, True], [True, False]]])
    expected = (torch.log(torch.tensor(2.0)) + 0 + torch.log(torch.tensor(4.0))) / 3
    torch.testing.assert_close(masked_loss(pred, target, valid), expected)
    torch.testing.assert_close(masked_loss(pred, target, valid, "l1"), torch.tensor(4.0 / 3))
    with pytest.raises(ValueError, match="loss='l2'"):
        masked_loss(pred, target, valid, "l2")


def _fixed_camera_loss(adapter, images, tokens):
    """Eq. 3 on one fixed camera, computed here from the geometry module directly."""
    from tokenadapt.fisheye import KannalaBrandt, Pinhole, fisheye_to_perspective, perspective_to_fisheye

    src, cam = Pinhole.from_fov(70.0, 28, 28), KannalaBrandt.equidistant(120.0, 28, 28)
    fisheye, valid = perspective_to_fisheye(images, src, cam)
    with torch.no_grad():
        with tokens.disabled():
            teacher = adapter(images)
        back, back_valid = fisheye_to_perspective(adapter(fisheye), cam, src, valid=valid)
    return masked_loss(back, teacher, back_valid).item()


def test_a_few_steps_lower_the_loss_and_write_outputs(tmp_path):
    adapter = tiny_depth_model()
    images = _images(4)
    cfg = _cfg(steps=20, m=8, lr=5e-2, camera_kind="fov", fov_range=(120.0, 120.0))
    tokens = ta.add_calibration_tokens(adapter.model, blocks=adapter.blocks, m=8, init="zeros")
    before = _fixed_camera_loss(adapter, images, tokens)
    result = train_tokens(adapter, _ImagesOnly(TensorDataset(images)), tmp_path, cfg, progress=False)
    after = _fixed_camera_loss(adapter, images, tokens)
    assert after < 0.97 * before, (before, after)
    assert len(result.history) == 20
    assert (tmp_path / "loss.png").stat().st_size > 0
    assert len((tmp_path / "log.jsonl").read_text().splitlines()) == 20
    meta = ta.read_metadata(result.tokens_path)
    assert meta["steps"] == 20 and meta["camera_sampler"]["kind"] == "fov"
    assert meta["base_model"].endswith("_TinyDepth")
    # the base model is untouched by training: tokens off equals a fresh (equally frozen) copy;
    # frozen vs trainable weights may pick different CPU kernels, hence the requires_grad_.
    fresh = tiny_depth_model()
    fresh.model.requires_grad_(False)
    x = _images(2, seed=5)
    with torch.no_grad(), tokens.disabled():
        assert torch.equal(adapter(x), fresh(x))


class _ImagesOnly(torch.utils.data.Dataset):
    def __init__(self, data):
        self.data = data

    def __len__(self):
        return len(self.data)

    def __getitem__(self, i):
        return self.data[i][0]


@pytest.mark.parametrize("kw", [dict(), dict(loss="l1", loss_frame="fisheye", mode="single"),
                                dict(loss_depth="raydist", axis_tilt=(20.0, 60.0), camera_kind="fov")])
def test_resume_is_exact(tmp_path, kw):
    data = _ImagesOnly(TensorDataset(_images(8)))
    straight = train_tokens(tiny_depth_model(), data, tmp_path / "a", _cfg(**kw), progress=False)
    a = ta.read_token_file(straight.tokens_path)[1]["default"]

    train_tokens(tiny_depth_model(), data, tmp_path / "b", _cfg(steps=3, **kw), progress=False)
    resumed = train_tokens(tiny_depth_model(), data, tmp_path / "b", _cfg(**kw), resume=True, progress=False)
    b = ta.read_token_file(resumed.tokens_path)[1]["default"]
    assert resumed.steps == 6
    assert torch.equal(a, b)
    assert [h["loss"] for h in straight.history] == [h["loss"] for h in resumed.history]


def test_resume_refuses_other_options_and_existing_runs(tmp_path):
    data = _ImagesOnly(TensorDataset(_images(4)))
    train_tokens(tiny_depth_model(), data, tmp_path, _cfg(steps=2), progress=False)
    with pytest.raises(FileExistsError, match="pass resume=True"):
        train_tokens(tiny_depth_model(), data, tmp_path, _cfg(steps=2), progress=False)
    with pytest.raises(ValueError, match="different options.*'m': \\(2, 3\\)"):
        train_tokens(tiny_depth_model(), data, tmp_path, _cfg(steps=4, m=3), resume=True, progress=False)
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        train_tokens(tiny_depth_model(), data, tmp_path / "new", _cfg(), resume=True, progress=False)


class _SameRun(_ImagesOnly):
    """Declares itself the same data whatever it holds (a dataset may supply its own fingerprint)."""

    def fingerprint(self):
        return {"kind": "test", "id": "same images"}


def test_nan_loss_stops_and_keeps_last_checkpoint(tmp_path):
    data = _SameRun(TensorDataset(_images(4)))
    train_tokens(tiny_depth_model(), data, tmp_path, _cfg(steps=3), progress=False)
    before = (tmp_path / "checkpoint.pt").read_bytes()
    images = _images(4)
    images[0, 0, 0, 0] = float("nan")  # the data went bad between the runs
    with pytest.raises(TrainingError, match="loss is nan at step 4"):
        train_tokens(tiny_depth_model(), _SameRun(TensorDataset(images)), tmp_path, _cfg(steps=5), resume=True, progress=False)
    assert (tmp_path / "checkpoint.pt").read_bytes() == before


def test_bad_sizes_and_options(tmp_path):
    adapter = tiny_depth_model()
    data = _ImagesOnly(TensorDataset(_images(4)))
    with pytest.raises(ValueError, match="multiples of the patch size 7.*30 -> 28 or 35"):
        train_tokens(adapter, data, tmp_path / "a", _cfg(size=(30, 28)), progress=False)
    with pytest.raises(ValueError, match="batch_size=8"):
        train_tokens(adapter, data, tmp_path / "b", _cfg(batch_size=8), progress=False)
    with pytest.raises(ValueError, match="loss_frame='warped'"):
        _cfg(loss_frame="warped")


def test_finetune_baseline_moves_weights_and_keeps_teacher(tmp_path):
    adapter = tiny_depth_model()
    before = {k: v.clone() for k, v in adapter.model.state_dict().items()}
    data = _ImagesOnly(TensorDataset(_images(4)))
    result = train_tokens(adapter, data, tmp_path, _cfg(steps=3, method="finetune", lr=1e-3), progress=False)
    assert result.model_path.is_file() and result.tokens_path is None
    assert ta.get_calibration_tokens(adapter.model) is None
    assert any(not torch.equal(before[k], v) for k, v in adapter.model.state_dict().items())


def _ddp_worker(rank, world, port, out_dir):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world))
    torch.distributed.init_process_group("gloo", rank=rank, world_size=world)
    try:
        torch.manual_seed(rank)  # different local init on purpose: rank 0's must win
        adapter = tiny_depth_model()
        data = _ImagesOnly(TensorDataset(_images(8)))
        train_tokens(adapter, data, out_dir, _cfg(steps=4, batch_size=2, init_std=0.02 * (rank + 1)), progress=False)
        tokens = ta.get_calibration_tokens(adapter.model)["default"].detach()
        torch.save(tokens, os.path.join(out_dir, f"rank{rank}.pt"))
    finally:
        torch.distributed.destroy_process_group()


def test_two_process_ddp_keeps_tokens_identical(tmp_path):
    mp.spawn(_ddp_worker, args=(2, free_port(), str(tmp_path)), nprocs=2, join=True)
    rank0 = torch.load(tmp_path / "rank0.pt", weights_only=True)
    rank1 = torch.load(tmp_path / "rank1.pt", weights_only=True)
    assert torch.equal(rank0, rank1)
    saved = ta.read_token_file(tmp_path / "tokens.safetensors")[1]["default"]
    assert torch.equal(saved, rank0)
    assert json.loads((tmp_path / "train_config.json").read_text())["batch_size"] == 2
    assert ta.read_metadata(tmp_path / "tokens.safetensors")["world_size"] == 2


class _InterruptAt(torch.utils.data.Dataset):
    """Images; reading item `index` for the `hit`-th time sends this process a SIGINT (a Ctrl-C)."""

    def __init__(self, images, index, hit):
        self.images, self.index, self.hit, self.count = images, index, hit, 0

    def __len__(self):
        return len(self.images)

    def __getitem__(self, i):
        if i == self.index:
            self.count += 1
            if self.count == self.hit:
                import signal

                os.kill(os.getpid(), signal.SIGINT)
        return self.images[i]


def test_ctrl_c_leaves_a_resumable_checkpoint(tmp_path):
    images = _images(8)
    straight = train_tokens(tiny_depth_model(), _ImagesOnly(TensorDataset(images)), tmp_path / "a", _cfg(), progress=False)
    interrupted = train_tokens(tiny_depth_model(), _InterruptAt(images, index=3, hit=2), tmp_path / "b", _cfg(), progress=False)
    assert interrupted.interrupted and 0 < interrupted.steps < 6
    resumed = train_tokens(tiny_depth_model(), _ImagesOnly(TensorDataset(images)), tmp_path / "b", _cfg(), resume=True, progress=False)
    assert resumed.steps == 6
    a = ta.read_token_file(straight.tokens_path)[1]["default"]
    b = ta.read_token_file(resumed.tokens_path)[1]["default"]
    assert torch.equal(a, b)


def test_periphery_options_are_validated():
    with pytest.raises(ValueError, match="z-depth changes under that rotation"):
        TrainConfig(axis_tilt=(0.0, 40.0))
    with pytest.raises(ValueError, match=r"axis_tilt=\(50.0, 10.0\)"):
        TrainConfig(axis_tilt=(50.0, 10.0), loss_depth="raydist")
    with pytest.raises(ValueError, match="loss_depth='inverse'"):
        TrainConfig(loss_depth="inverse")
    assert TrainConfig(axis_tilt=(30.0, 60.0), loss_depth="raydist").axis_tilt == (30.0, 60.0)


def test_axis_rotations_turn_the_source_axis_by_the_drawn_angle(tmp_path):
    from tokenadapt.recipe import TrainingRun

    cfg = _cfg(loss_depth="raydist", axis_tilt=(30.0, 60.0))
    run = TrainingRun(tiny_depth_model(), [None] * 8, cfg, tmp_path)
    try:
        rot = run.axis_rotations(64, torch.Generator().manual_seed(0)).double()  # (64, 3, 3)
        eye = torch.eye(3, dtype=torch.float64).expand(64, 3, 3)
        torch.testing.assert_close(rot @ rot.transpose(1, 2), eye, atol=1e-6, rtol=0)
        axis = rot.transpose(1, 2)[:, :, 2]  # where the source's axis lies in the fisheye's frame
        angle = torch.rad2deg(torch.acos(axis[:, 2].clamp(-1, 1)))
        assert angle.min() >= 30.0 - 1e-4 and angle.max() <= 60.0 + 1e-4
        azimuth = torch.atan2(axis[:, 1], axis[:, 0])
        assert azimuth.max() - azimuth.min() > 4.0  # every direction, not one
        # cos of the source pixels' angles: 1 at the centre, the pinhole formula at a corner
        h, w = cfg.size
        f = (w / 2) / math.tan(math.radians(cfg.source_fov) / 2)
        corner = math.cos(math.atan(math.hypot((w - 1) / 2, (h - 1) / 2) / f))
        assert run.source_cos.max() == pytest.approx(1.0, abs=1e-3)
        assert float(run.source_cos[0, 0]) == pytest.approx(corner, abs=1e-5)
        assert TrainingRun(tiny_depth_model(), [None] * 8, _cfg(), tmp_path / "b").axis_rotations(4, torch.Generator()) is None
    finally:
        run.close()
