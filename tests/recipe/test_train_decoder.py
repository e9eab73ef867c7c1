"""Training a decoder adapter (``adapt``, ``decoder_kind``, ``decoder_rank``): resume, DDP, files, the CLI."""

from __future__ import annotations

import json
import os

import pytest
import torch
import torch.multiprocessing as mp
from recipe_helpers import free_port, tiny_depth_anything, write_dataset
from torch.utils.data import Dataset

import tokenadapt as ta
from tokenadapt.cli import main
from tokenadapt.models import GenericAdapter
from tokenadapt.recipe import TrainConfig, train_tokens
from tokenadapt.recipe.artifacts import trained_summary


class _Images(Dataset):
    def __init__(self, n=8, size=28, seed=0):
        g = torch.Generator().manual_seed(seed)
        base = torch.rand(n, 3, 7, 7, generator=g)  # smooth images: upsampled noise
        self.images = torch.nn.functional.interpolate(base, size=(size, size), mode="bilinear", align_corners=False)

    def __len__(self):
        return len(self.images)

    def __getitem__(self, i):
        return self.images[i]


def _cfg(**kw):
    base = dict(steps=4, batch_size=2, size=(28, 28), m=2, lr=2e-2, log_every=1, checkpoint_every=2, source_fov=70.0,
                decoder_rank=2)
    base.update(kw)
    return TrainConfig(**base)


@pytest.mark.parametrize("kw", [dict(adapt="decoder"), dict(adapt="tokens+decoder", decoder_kind="lora")])
def test_resume_is_exact_with_a_decoder_adapter(tmp_path, kw):
    data = _Images()
    straight = train_tokens(tiny_depth_anything(), data, tmp_path / "a", _cfg(**kw), progress=False)
    a = ta.read_token_file(straight.tokens_path)[1]
    train_tokens(tiny_depth_anything(), data, tmp_path / "b", _cfg(steps=2, **kw), progress=False)
    resumed = train_tokens(tiny_depth_anything(), data, tmp_path / "b", _cfg(**kw), resume=True, progress=False)
    b = ta.read_token_file(resumed.tokens_path)[1]
    assert resumed.steps == 4 and sorted(a) == sorted(b)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert [h["loss"] for h in straight.history] == [h["loss"] for h in resumed.history]


def test_decoder_alone_trains_no_tokens_and_reports_its_size(tmp_path):
    adapter = tiny_depth_anything()
    result = train_tokens(adapter, _Images(), tmp_path, _cfg(adapt="decoder"), progress=False)
    header, tensors = ta.read_token_file(result.tokens_path)
    assert header["has_tokens"] == {"default": False} and list(tensors) == ["decoder.default.affine"]
    affine = tensors["decoder.default.affine"]
    assert not torch.equal(affine, torch.stack([torch.ones_like(affine[0]), torch.zeros_like(affine[1])]))  # it moved
    tokens = ta.get_calibration_tokens(adapter.model)
    summary = trained_summary(tmp_path)
    assert summary == {"adapt": "decoder", "decoder_kind": "affine", "decoder_rank": None, "token_parameters": 0,
                       "decoder_parameters": affine.numel(), "trained_parameters": affine.numel(),
                       "file_bytes": result.tokens_path.stat().st_size}
    meta = ta.read_metadata(result.tokens_path)
    assert meta["decoder_parameters"] == affine.numel() and meta["adapt"] == "decoder"
    assert tokens.num_parameters("default") == affine.numel()


def test_options_are_validated(tmp_path):
    with pytest.raises(ValueError, match="adapt='both'"):
        TrainConfig(adapt="both")
    with pytest.raises(ValueError, match="decoder_rank=0"):
        TrainConfig(decoder_rank=0)
    with pytest.raises(ValueError, match="decoder_kind='conv'"):
        TrainConfig(decoder_kind="conv")
    with pytest.raises(ValueError, match="method='finetune'"):
        TrainConfig(adapt="decoder", method="finetune")
    torch.manual_seed(0)
    no_decoder = GenericAdapter(tiny_depth_anything().model, blocks=tiny_depth_anything().blocks, patch_size=14)
    with pytest.raises(ValueError, match="names no decoder stages"):
        train_tokens(no_decoder, _Images(), tmp_path, _cfg(adapt="decoder"), progress=False)


def _ddp_worker(rank, world, port, out_dir):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world))
    torch.distributed.init_process_group("gloo", rank=rank, world_size=world)
    try:
        adapter = tiny_depth_anything()
        train_tokens(adapter, _Images(), out_dir, _cfg(steps=3, adapt="tokens+decoder", decoder_kind="lora"),
                     progress=False)
        params = ta.get_calibration_tokens(adapter.model).parameters_of("default")
        torch.save([p.detach() for p in params], os.path.join(out_dir, f"rank{rank}.pt"))
    finally:
        torch.distributed.destroy_process_group()


def test_two_process_ddp_keeps_the_decoder_adapter_identical(tmp_path):
    # Each rank trains on its own shard: only the all-reduce keeps the ranks' adapters equal.
    mp.spawn(_ddp_worker, args=(2, free_port(), str(tmp_path)), nprocs=2, join=True)
    rank0 = torch.load(tmp_path / "rank0.pt", weights_only=True)
    rank1 = torch.load(tmp_path / "rank1.pt", weights_only=True)
    assert len(rank0) > 1 and all(torch.equal(a, b) for a, b in zip(rank0, rank1, strict=True))
    assert any(b.abs().sum() > 0 for b in rank0[2::2])  # LoRA's B left its zero init


def test_cli_trains_tokens_and_decoder(tmp_path, capsys):
    model_dir = tmp_path / "model"
    tiny_depth_anything().model.save_pretrained(model_dir)
    write_dataset(tmp_path / "data", n=4, size=(28, 28))
    run = tmp_path / "run"
    code = main(["train", "--model", str(model_dir), "--data", str(tmp_path / "data" / "images"), "--out", str(run),
                 "--steps", "2", "--batch-size", "2", "--size", "28", "--tokens-per-block", "2", "--workers", "0",
                 "--source-fov", "70", "--adapt", "tokens+decoder", "--decoder-kind", "lora", "--decoder-rank", "2"])
    assert code == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["steps"] == 2
    header, tensors = ta.read_token_file(run / "tokens.safetensors")
    decoder = header["decoders"]["default"]
    assert header["has_tokens"]["default"] and decoder.kind == "lora" and decoder.rank == 2
    summary = trained_summary(run)
    assert summary["trained_parameters"] == summary["token_parameters"] + summary["decoder_parameters"]
    assert summary["decoder_parameters"] == decoder.num_parameters
    assert summary["token_parameters"] == tensors["default"].numel()
    assert summary["file_bytes"] == (run / "tokens.safetensors").stat().st_size
    assert json.loads((run / "train_config.json").read_text())["adapt"] == "tokens+decoder"


def test_help_offers_the_options(capsys):
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    text = capsys.readouterr().out
    assert "--adapt" in text and "--decoder-kind" in text and "--decoder-rank" in text
