"""Training on fisheye images with ground truth (``data_kind="fisheye"``): the loss, the data, the run, the CLI."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp
from recipe_helpers import free_port, tiny_depth_anything, write_dataset
from test_train import tiny_depth_model

import tokenadapt as ta
from tokenadapt.cli import main
from tokenadapt.fisheye import KannalaBrandt
from tokenadapt.recipe import DatasetMeta, FisheyeDepthSet, TrainConfig, TrainingRun, fisheye_depth_loss, train_tokens


def _cfg(**kw):
    base = dict(steps=6, batch_size=4, size=(28, 28), m=2, lr=2e-2, log_every=1, checkpoint_every=3,
                data_kind="fisheye")
    base.update(kw)
    return TrainConfig(**base)


def _folder(root, n=8, size=(28, 28), meta=None):
    write_dataset(root, n=n, size=size, meta={"depth_kind": "raydist"} if meta is None else meta)
    return root


# ------------------------------------------------------------------------------------------- the loss
def test_disparity_loss_is_the_midas_loss_computed_by_hand():
    g = torch.Generator().manual_seed(0)
    dist = 1 + 9 * torch.rand(2, 8, 8, generator=g, dtype=torch.float64)
    pred = torch.rand(2, 8, 8, generator=g, dtype=torch.float64)
    valid = torch.rand(2, 8, 8, generator=g) > 0.2
    # by hand, with numpy: normalised inverse distance, least-squares scale and shift, MSE
    mse = []
    for b in range(2):
        v = valid[b].numpy()
        t = 1 / dist[b].numpy()[v]
        t = t / t.mean()
        x = pred[b].numpy()[v]
        (s, c), *_ = np.linalg.lstsq(np.stack([x, np.ones_like(x)], 1), t, rcond=None)
        mse.append(np.mean((s * x + c - t) ** 2))
    from tokenadapt.recipe.loss import GRADIENT_WEIGHT, gradient_matching_loss, normalized_disparity, ssi_loss

    target = normalized_disparity(dist, valid)
    loss, aligned = ssi_loss(pred, target, valid)
    assert math.isclose(loss.item(), float(np.mean(mse)), rel_tol=1e-9)
    total = fisheye_depth_loss(pred, 1 / dist, valid, "disparity")
    assert math.isclose(total.item(), loss.item() + GRADIENT_WEIGHT * gradient_matching_loss(aligned, target, valid).item(),
                        rel_tol=1e-9)


def test_disparity_loss_ignores_scale_and_shift_and_cannot_collapse():
    g = torch.Generator().manual_seed(1)
    dist = 1 + 9 * torch.rand(3, 16, 16, generator=g)
    valid = torch.ones(3, 16, 16, dtype=torch.bool)
    pred = torch.rand(3, 16, 16, generator=g, requires_grad=True)
    loss = fisheye_depth_loss(pred, 1 / dist, valid, "disparity")
    moved = fisheye_depth_loss(3 * pred + 2, 1 / dist, valid, "disparity")
    torch.testing.assert_close(loss, moved, rtol=1e-4, atol=1e-6)
    assert fisheye_depth_loss(4 / dist - 1, 1 / dist, valid, "disparity").item() < 1e-6  # right up to an affine map
    assert fisheye_depth_loss(torch.ones_like(dist), 1 / dist, valid, "disparity").item() > 0.05  # a constant is not
    loss.backward()
    assert pred.grad is not None and pred.grad.abs().sum() > 0


def test_depth_loss_is_scale_invariant_in_log_space():
    dist = torch.tensor([[[1.0, 2.0], [4.0, 8.0]]])
    valid = torch.tensor([[[True, True], [True, False]]])
    pred = torch.tensor([[[1.0, 1.0], [1.0, 100.0]]])  # the invalid pixel must not count
    r = torch.log(pred[valid]) - torch.log(dist[valid])
    expected = (r**2).mean() - r.mean() ** 2
    torch.testing.assert_close(fisheye_depth_loss(pred, 1 / dist, valid, "depth"), expected)
    torch.testing.assert_close(fisheye_depth_loss(7 * pred, 1 / dist, valid, "depth"), expected)
    with pytest.raises(ValueError, match="output_kind='logdepth'"):
        fisheye_depth_loss(pred, 1 / dist, valid, "logdepth")


# ------------------------------------------------------------------------------------------- the data
def test_zdepth_becomes_ray_distance_with_the_camera_and_is_undefined_past_90_degrees():
    cam = KannalaBrandt.equidistant(200.0, 20, 20)  # a lens past 180 degrees
    # the angle of each pixel from the axis, by hand: equidistant, theta = r / f
    f = 10 / math.radians(100)
    v, u = np.mgrid[0:20, 0:20].astype(np.float64)
    theta = np.hypot(u - 9.5, v - 9.5) / f
    z = (2.0 * np.cos(theta)).astype(np.float32)  # a sphere of radius 2 around the camera, as z-depth
    z[theta >= math.pi / 2] = 0.0  # z-depth does not exist there

    class One(torch.utils.data.Dataset):
        def __len__(self):
            return 1

        def __getitem__(self, i):
            return {"image": torch.rand(3, 20, 20), "depth": torch.from_numpy(z)}

    item = FisheyeDepthSet(One(), 20, meta=DatasetMeta(depth_kind="zdepth"), camera=cam)[0]
    inside = torch.from_numpy(theta < math.radians(89))
    assert item["valid"][inside].all() and not item["valid"][torch.from_numpy(theta >= math.pi / 2)].any()
    torch.testing.assert_close(item["inv_raydist"][inside], torch.full((int(inside.sum()),), 0.5), rtol=1e-4, atol=0)
    assert (item["inv_raydist"][~item["valid"]] == 0).all()


def test_z_depth_without_a_camera_is_refused_with_the_fix(tmp_path):
    write_dataset(tmp_path / "d", n=2, size=(28, 28))  # z-depth, no dataset.json
    with pytest.raises(ValueError, match='z-depth and names no camera.*"camera" to its dataset.json'):
        FisheyeDepthSet(tmp_path / "d", 28)


def test_downsizing_keeps_sparse_points_and_averages_only_valid_ones():
    depth = torch.zeros(8, 8)
    depth[0, 0], depth[0, 1], depth[5, 6] = 1.0, 4.0, 2.0  # LiDAR-like: three points

    class One(torch.utils.data.Dataset):
        def __len__(self):
            return 1

        def __getitem__(self, i):
            return {"image": torch.rand(3, 8, 8), "depth": depth, "mask": torch.ones(8, 8, dtype=torch.bool)}

    item = FisheyeDepthSet(One(), 4, meta=DatasetMeta(depth_kind="raydist"))[0]
    assert item["image"].shape == (3, 4, 4) and item["valid"].sum() == 2
    assert item["inv_raydist"][0, 0].item() == pytest.approx((1 / 1 + 1 / 4) / 2)  # two points in one block
    assert item["inv_raydist"][2, 3].item() == pytest.approx(0.5)


def test_masks_caps_and_bad_items(tmp_path):
    meta = DatasetMeta(depth_kind="raydist", depth_cap=3.0, min_depth=1.5)
    depth = torch.tensor([[1.0, 2.0], [2.5, 5.0]])
    mask = torch.tensor([[True, True], [False, True]])

    class Items(torch.utils.data.Dataset):
        def __init__(self, item):
            self.item = item

        def __len__(self):
            return 1

        def __getitem__(self, i):
            return self.item

    item = FisheyeDepthSet(Items({"image": torch.rand(3, 2, 2), "depth": depth, "mask": mask}), 2, meta=meta)[0]
    assert item["valid"].tolist() == [[False, True], [False, False]]  # below min, kept, masked, beyond the cap
    with pytest.raises(ValueError, match="item 0 of Items is .*'image' \\(3, H, W\\) and 'depth'"):
        FisheyeDepthSet(Items(torch.rand(3, 2, 2)), 2, meta=meta)[0]
    cam = KannalaBrandt.equidistant(180.0, 4, 4)
    with pytest.raises(ValueError, match="is 2x2 but the camera is 4x4"):
        FisheyeDepthSet(Items({"image": torch.rand(3, 2, 2), "depth": depth}), 2, meta=meta, camera=cam)[0]


# ------------------------------------------------------------------------------------------- the run
class _Reachable(torch.utils.data.Dataset):
    """Smooth images with a target the tokens can reach: the model's own output under other (known) tokens."""

    meta = DatasetMeta(depth_kind="raydist")

    def __init__(self, n=8):
        g = torch.Generator().manual_seed(0)
        small = torch.rand(n, 3, 4, 4, generator=g)
        self.images = torch.nn.functional.interpolate(small, size=(28, 28), mode="bilinear", align_corners=False)
        adapter = tiny_depth_anything()
        ta.add_calibration_tokens(adapter.model, m=8, init_std=1.0, generator=torch.Generator().manual_seed(3))
        with torch.no_grad():
            self.inverse = adapter(self.images).clamp_min(1e-3)  # (n, 28, 28), read as inverse ray distance

    def __len__(self):
        return len(self.images)

    def __getitem__(self, i):
        return {"image": self.images[i], "depth": 1 / self.inverse[i]}


def _fixed_loss(adapter, data):
    batch = torch.utils.data.default_collate([data[i] for i in range(len(data))])
    with torch.no_grad():
        return fisheye_depth_loss(adapter(batch["image"]), batch["inv_raydist"], batch["valid"], "disparity").item()


def test_training_lowers_the_ground_truth_loss_and_leaves_the_base_model_bit_exact(tmp_path):
    adapter = tiny_depth_anything()
    data = FisheyeDepthSet(_Reachable(), 28)
    tokens = ta.add_calibration_tokens(adapter.model, m=8, init="zeros")
    before = _fixed_loss(adapter, data)
    result = train_tokens(adapter, data, tmp_path / "run", _cfg(steps=25, m=8, lr=2e-2), progress=False)
    after = _fixed_loss(adapter, data)
    assert after < 0.75 * before, (before, after)
    meta = ta.read_metadata(result.tokens_path)
    assert meta["data_kind"] == "fisheye" and meta["camera_sampler"] is None and meta["loss"] == "fisheye_depth_loss"
    assert meta["data"] == "FisheyeDepthSet"  # a dataset without a folder is named by its type
    root = _folder(tmp_path / "data", n=4)
    train_tokens(tiny_depth_model(), root, tmp_path / "folder", _cfg(steps=1), progress=False)
    assert ta.read_metadata(tmp_path / "folder" / "tokens.safetensors")["data"] == str(root)
    fresh = tiny_depth_anything()
    fresh.model.requires_grad_(False)
    x = torch.rand(2, 3, 28, 28)
    with torch.no_grad(), tokens.disabled():
        assert torch.equal(adapter(x), fresh(x))


def test_resume_is_exact_and_a_changed_folder_is_refused(tmp_path):
    root = _folder(tmp_path / "data")
    straight = train_tokens(tiny_depth_model(), root, tmp_path / "a", _cfg(), progress=False)
    train_tokens(tiny_depth_model(), root, tmp_path / "b", _cfg(steps=3), progress=False)
    resumed = train_tokens(tiny_depth_model(), root, tmp_path / "b", _cfg(), resume=True, progress=False)
    assert resumed.steps == 6
    a, b = (ta.read_token_file(r.tokens_path)[1]["default"] for r in (straight, resumed))
    assert torch.equal(a, b)
    assert [h["loss"] for h in straight.history] == [h["loss"] for h in resumed.history]
    os.remove(root / "depth" / "007.npy")
    os.remove(root / "images" / "007.png")
    with pytest.raises(ValueError, match="written by another run"):
        train_tokens(tiny_depth_model(), root, tmp_path / "b", _cfg(steps=8), resume=True, progress=False)


def test_decoder_adapter_and_finetune_train_on_fisheye_ground_truth(tmp_path):
    root = _folder(tmp_path / "data", n=4)
    adapter = tiny_depth_anything()
    result = train_tokens(adapter, root, tmp_path / "lora", _cfg(steps=2, batch_size=2, adapt="tokens+decoder",
                                                                 decoder_kind="lora"), progress=False)
    assert ta.read_metadata(result.tokens_path)["decoder_kind"] == "lora"
    model = tiny_depth_model()
    before = {k: v.clone() for k, v in model.model.state_dict().items()}
    run = TrainingRun(model, FisheyeDepthSet(root, 28), _cfg(method="finetune", lr=1e-3), tmp_path)
    assert run.teacher is None  # no second copy of the model: ground truth is the target
    run.train_step(next(run.batches()))
    assert any(not torch.equal(before[k], v) for k, v in model.model.state_dict().items())


def test_bad_data_leaves_no_folder_and_no_tokens(tmp_path):
    write_dataset(tmp_path / "zdepth", n=4, size=(28, 28))
    adapter = tiny_depth_model()
    with pytest.raises(ValueError, match="names no camera"):
        train_tokens(adapter, tmp_path / "zdepth", tmp_path / "run", _cfg(), progress=False)
    assert not (tmp_path / "run").exists() and ta.get_calibration_tokens(adapter.model) is None
    with pytest.raises(ValueError, match="yields 14x14 images but the run trains at 28x28"):
        train_tokens(adapter, FisheyeDepthSet(_folder(tmp_path / "d"), 14), tmp_path / "run", _cfg(), progress=False)


@pytest.mark.parametrize("kw, named", [
    (dict(supervised=True), "supervised=True"),
    (dict(loss="l1", camera_kind="fov"), "loss='l1', camera_kind='fov'"),
    (dict(axis_tilt=(10.0, 20.0), loss_depth="raydist"), "loss_depth='raydist', axis_tilt=(10.0, 20.0)"),
    (dict(source_fov=90.0, teacher_cache_gb=1.0), "source_fov=90.0, teacher_cache_gb=1.0"),
])
def test_synthesis_options_are_refused_with_fisheye_data(kw, named):
    with pytest.raises(ValueError, match=f"data_kind='fisheye' trains on the fisheye images.*{__import__('re').escape(named)}"):
        TrainConfig(data_kind="fisheye", **kw)
    with pytest.raises(ValueError, match="data_kind='raw'"):
        TrainConfig(data_kind="raw")
    assert TrainConfig(data_kind="fisheye", fov_range=[120.0, 200.0]).data_kind == "fisheye"  # a list equal to the default


def _ddp_worker(rank, world, port, out_dir, root):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world))
    torch.distributed.init_process_group("gloo", rank=rank, world_size=world)
    try:
        torch.manual_seed(rank)
        adapter = tiny_depth_model()
        train_tokens(adapter, root, out_dir, _cfg(steps=3, batch_size=2, init_std=0.02 * (rank + 1)), progress=False)
        torch.save(ta.get_calibration_tokens(adapter.model)["default"].detach(), os.path.join(out_dir, f"rank{rank}.pt"))
    finally:
        torch.distributed.destroy_process_group()


def test_two_process_ddp_keeps_tokens_identical(tmp_path):
    root = str(_folder(tmp_path / "data"))
    mp.spawn(_ddp_worker, args=(2, free_port(), str(tmp_path / "run"), root), nprocs=2, join=True)
    rank0, rank1 = (torch.load(tmp_path / "run" / f"rank{r}.pt", weights_only=True) for r in (0, 1))
    assert torch.equal(rank0, rank1)
    assert torch.equal(ta.read_token_file(tmp_path / "run" / "tokens.safetensors")[1]["default"], rank0)


# ------------------------------------------------------------------------------------------- the CLI
def test_cli_trains_on_an_evaluation_folder_and_refuses_mistakes_in_one_line(tmp_path, capsys):
    model_dir = tmp_path / "model"
    tiny_depth_anything().model.save_pretrained(model_dir)
    camera = {"model": "kannala_brandt", "width": 28, "height": 28, "fx": 9.0, "fy": 9.0, "cx": 13.5, "cy": 13.5,
              "k1": 0.0, "k2": 0.0, "k3": 0.0, "k4": 0.0}
    root = _folder(tmp_path / "data", n=4, meta={"depth_kind": "zdepth", "camera": camera})
    common = ["train", "--model", str(model_dir), "--out", str(tmp_path / "run"), "--steps", "2", "--batch-size", "2",
              "--size", "28", "--tokens-per-block", "2", "--workers", "0"]
    assert main([*common, "--data", str(root), "--data-kind", "fisheye"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["steps"] == 2
    assert ta.read_metadata(tmp_path / "run" / "tokens.safetensors")["data_kind"] == "fisheye"
    for extra, message, code in [
        (["--data", str(root), "--data-kind", "fisheye", "--loss", "l1"], "loss='l1' do(es) not apply", 2),
        (["--data", str(tmp_path / "nowhere"), "--data-kind", "fisheye"], "has no images/ folder", 3),
        (["--dataset", "kitti360", "--root", str(tmp_path), "--sequence", "0"], "use --data-kind fisheye", 2),
        (["--dataset", "perspective", "--root", str(tmp_path), "--data-kind", "fisheye"], "use --data-kind perspective", 2),
    ]:
        assert main([*common[:4], str(tmp_path / "run2"), *common[5:], *extra]) == code, extra
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, err
        assert not (tmp_path / "run2").exists()


def test_cli_trains_on_the_kitti360_reader(tmp_path, capsys):
    from dataset_trees import SEQUENCE, write_kitti360

    model_dir = tmp_path / "model"
    tiny_depth_anything().model.save_pretrained(model_dir)
    root = write_kitti360(tmp_path / "KITTI-360", frames=(0, 1, 2, 3))
    code = main(["train", "--model", str(model_dir), "--out", str(tmp_path / "run"), "--steps", "2", "--batch-size", "2",
                 "--size", "28", "--tokens-per-block", "2", "--workers", "0", "--data-kind", "fisheye",
                 "--dataset", "kitti360", "--root", str(root), "--sequence", SEQUENCE])
    assert code == 0, capsys.readouterr().err
    meta = ta.read_metadata(tmp_path / "run" / "tokens.safetensors")
    assert meta["data_kind"] == "fisheye" and meta["data_size"] == 4


def test_a_folder_path_is_read_for_perspective_data_too(tmp_path):
    write_dataset(tmp_path / "d", n=4, size=(28, 28))
    result = train_tokens(tiny_depth_model(), tmp_path / "d" / "images", tmp_path / "run",
                          _cfg(steps=1, data_kind="perspective", source_fov=70.0), progress=False)
    meta = ta.read_metadata(result.tokens_path)
    assert meta["data_kind"] == "perspective" and meta["data_size"] == 4
    assert meta["data"] == str(tmp_path / "d" / "images")
