"""One owner of block discovery: the backends find the blocks, adapters and the recipe only hand them a model.

A depth adapter hands the backend its model (or, for a wrapper around a known encoder, that
encoder); the recipe adds and loads tokens without ``blocks=``; token files record the backend
that found the blocks; files recorded as ``explicit`` (written before) still load.
"""

from __future__ import annotations

import timm
import torch
from torch import nn

import tokenadapt as ta
from tokenadapt.io import read_token_file
from tokenadapt.models import GenericAdapter
from tokenadapt.recipe import train_tokens
from tokenadapt.recipe.token_files import with_token_file
from tokenadapt_lab.tiny import TimmDepth, lively


class EvaDepth(nn.Module):
    """A user's own model around a timm Eva encoder: rotary position tables sized for the patch grid."""

    def __init__(self) -> None:
        super().__init__()
        self.encoder = timm.create_model("eva02_tiny_patch14_224", pretrained=False, img_size=28, embed_dim=32, depth=2,
                                         num_heads=2, num_classes=0, dynamic_img_size=True)
        self.head = nn.Linear(32, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        tokens = self.encoder.forward_features(x)[:, self.encoder.num_prefix_tokens :]  # (B, N, C)
        return self.head(tokens).view(x.shape[0], x.shape[-2] // 14, x.shape[-1] // 14).exp()  # (B, h, w)


def _images(n: int = 4, size: int = 28) -> list[torch.Tensor]:
    return list(torch.rand(n, 3, size, size, generator=torch.Generator().manual_seed(0)))


def test_generic_adapter_around_a_rotary_encoder_trains_through_the_recipe(tmp_path) -> None:
    torch.manual_seed(0)
    adapter = GenericAdapter(lively(EvaDepth()))
    assert adapter.patch_size == 14 and len(adapter.blocks) == 2
    result = train_tokens(adapter, _images(), tmp_path / "run", steps=1, batch_size=2, size=(28, 28), m=2,
                          progress=False)
    tokens = ta.get_calibration_tokens(adapter.model)
    assert tokens is not None and tokens.family == "timm"  # the timm backend's spec: it extends the rotary table
    assert read_token_file(result.tokens_path)[0]["family"] == "timm"


def test_user_blocks_of_a_known_encoder_keep_the_backends_extension() -> None:
    torch.manual_seed(0)
    model = lively(EvaDepth())
    adapter = GenericAdapter(model, blocks=list(model.encoder.blocks))  # as a user would write it
    tokens = ta.add_calibration_tokens(adapter.model, m=2, init_std=1.0)
    assert tokens.family == "timm"
    images = torch.rand(1, 3, 28, 42)
    with torch.no_grad():
        tuned = adapter(images)
        with tokens.disabled():
            base = adapter(images)
    assert not torch.allclose(tuned, base)


def test_unknown_blocks_stay_explicit() -> None:
    class Plain(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.layers = nn.ModuleList([nn.Sequential(nn.LayerNorm(8), nn.Linear(8, 8)) for _ in range(2)])

        def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, 3, H, W) -> (B, H, W)
            seq = x.flatten(2).transpose(1, 2).repeat(1, 1, 3)[..., :8]  # (B, HW, 8)
            for layer in self.layers:
                seq = layer(seq)
            return seq.mean(-1).view(x.shape[0], *x.shape[-2:])

    model = Plain()
    adapter = GenericAdapter(model, blocks=list(model.layers), patch_size=2)
    tokens = ta.add_calibration_tokens(adapter.model, m=2)  # no blocks=: the adapter told the model where they are
    assert tokens.family == "explicit" and tokens.blocks == tuple(model.layers)


def test_old_explicit_token_files_still_load(tmp_path) -> None:
    torch.manual_seed(0)
    adapter = GenericAdapter(lively(TimmDepth()))
    old = ta.add_calibration_tokens(adapter.model, m=2, blocks=adapter.blocks, init_std=1.0)  # as the recipe did
    assert old.family == "explicit"
    images = torch.rand(1, 3, 32, 48)
    with torch.no_grad():
        expected = adapter(images)
    old.save(tmp_path / "old.safetensors")
    old.remove()
    assert read_token_file(tmp_path / "old.safetensors")[0]["family"] == "explicit"
    with with_token_file(adapter, tmp_path / "old.safetensors") as tokens, torch.no_grad():
        assert tokens.family == "timm"
        torch.testing.assert_close(adapter(images), expected, rtol=0, atol=0)
