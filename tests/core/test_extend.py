"""What the backends give the calibration tokens: zero bias, attend-masks, identity rotation,
and swaps that last one call. Expectations are built by indexing, independently of `extend`."""

import pytest
import torch
from families import CASES, features, hf_checkpointing, siglip2_inputs
from torch import nn

import tokenadapt as ta
from tokenadapt.backends.extend import (
    pad_bias,
    pad_key_mask,
    pad_rotary,
    strip_attention,
)
from tokenadapt.patch import Swap, swapped

_BY_NAME = {c.name: c for c in CASES}


def test_pad_bias_keeps_the_patch_bias_and_gives_tokens_none():
    bias = torch.randn(1, 2, 5, 5)
    padded = pad_bias(bias, 3)
    expected = torch.zeros(1, 2, 8, 8)
    expected[..., :5, :5] = bias
    assert torch.equal(padded, expected)


@pytest.mark.parametrize("dtype", [torch.bool, torch.float32])
def test_pad_key_mask_lets_everyone_see_the_tokens_and_tokens_see_the_valid_keys(dtype):
    keep = torch.tensor([[1, 1, 1, 0], [1, 1, 0, 0]], dtype=torch.bool)  # (B, N) valid keys
    if dtype == torch.bool:
        mask = keep[:, None, None, :].expand(2, 1, 4, 4)
        attend = lambda t: t
    else:
        mask = torch.where(keep, 0.0, torch.finfo(torch.float32).min)[:, None, None, :].expand(2, 1, 4, 4)
        attend = lambda t: t == 0
    padded = pad_key_mask(mask, 2, "Layer")
    assert padded.shape == (2, 1, 6, 6) and padded.dtype == dtype
    expected_keys = torch.cat([keep, torch.ones(2, 2, dtype=torch.bool)], dim=1)  # (B, N+M)
    assert torch.equal(attend(padded), expected_keys[:, None, None, :].expand(2, 1, 6, 6))
    flash = pad_key_mask(keep.long(), 2, "Layer")
    assert torch.equal(flash, expected_keys.long())
    assert pad_key_mask(None, 2, "Layer") is None


def test_pad_key_mask_refuses_what_it_cannot_extend():
    with pytest.raises(NotImplementedError, match="3, 4, 4.*attn_implementation"):
        pad_key_mask(torch.zeros(3, 4, 4), 2, "SomeLayer")


def test_pad_rotary_gives_the_hf_dinov3_tokens_the_identity_rotation():
    from transformers.models.dinov3_vit.modeling_dinov3_vit import apply_rotary_pos_emb

    prefix, patches, m = 3, 6, 2
    cos, sin = torch.randn(patches, 8), torch.randn(patches, 8)
    q, k = torch.randn(2, 2, prefix + patches + m, 8), torch.randn(2, 2, prefix + patches + m, 8)
    q_rot, k_rot = apply_rotary_pos_emb(q, k, *pad_rotary(cos, sin, m))
    q_ref, k_ref = apply_rotary_pos_emb(q[:, :, :-m], k[:, :, :-m], cos, sin)
    torch.testing.assert_close(q_rot[:, :, :-m], q_ref)
    torch.testing.assert_close(k_rot[:, :, :-m], k_ref)
    assert torch.equal(q_rot[:, :, -m:], q[:, :, -m:]) and torch.equal(k_rot[:, :, -m:], k[:, :, -m:])


class _Attn(nn.Module):
    def forward(self, x):
        return x, torch.ones(x.shape[0], 2, x.shape[1], x.shape[1])


def test_swaps_last_one_call_and_restore_an_own_forward():
    attn = _Attn()
    with swapped(strip_attention([attn], 3)):
        assert attn(torch.zeros(1, 7, 4))[1].shape == (1, 2, 4, 4)
    assert "forward" not in attn.__dict__ and attn(torch.zeros(1, 7, 4))[1].shape == (1, 2, 7, 7)

    own = lambda x: (x, None)
    attn.forward = own
    with swapped([Swap(attn, "forward", lambda f: f)]):
        pass
    assert attn.__dict__["forward"] is own


def test_swaps_are_restored_when_the_call_fails():
    attn = _Attn()
    with pytest.raises(RuntimeError), swapped(strip_attention([attn], 3)):
        raise RuntimeError("boom")
    assert "forward" not in attn.__dict__


def test_siglip2_tokens_never_see_the_padding():
    case = _BY_NAME["hf-siglip2"]
    model, images = case.make()
    ta.add_calibration_tokens(model, m=3, mode="single")  # carried tokens: their own rows matter
    inputs = siglip2_inputs(images)
    valid = int(inputs["pixel_attention_mask"][0].sum())
    with torch.no_grad():
        first = model(**inputs).last_hidden_state
        inputs["pixel_values"][:, valid:] += 5.0  # other padding content
        second = model(**inputs).last_hidden_state
    torch.testing.assert_close(first[:, :valid], second[:, :valid], rtol=0, atol=1e-6)


@pytest.mark.parametrize("name", ["timm-beit", "timm-beit-shared", "timm-relpos", "timm-relpos-shared", "hf-beit-relpos", "hf-beit-shared", "hf-data2vec", "hf-data2vec-shared"])
def test_relative_position_bias_still_acts_with_tokens(name):
    case = _BY_NAME[name]
    model, images = case.make()
    ta.add_calibration_tokens(model, m=3)
    with torch.no_grad():
        with_bias = case.run(model, images)
        for key, param in model.named_parameters():
            if "relative_position_bias_table" in key or "rel_pos" in key:
                param.zero_()
        without = case.run(model, images)
    first = with_bias[0] if isinstance(with_bias, tuple) else with_bias.last_hidden_state
    second = without[0] if isinstance(without, tuple) else without.last_hidden_state
    assert not torch.allclose(first, second)


def test_vit_mae_with_masking_appends_tokens_after_the_kept_patches():
    case = _BY_NAME["hf-vit-mae-masked"]
    model, images = case.make()
    base = case.run(model, images).last_hidden_state
    ta.add_calibration_tokens(model, m=3)
    with torch.no_grad():
        out = case.run(model, images)
    assert out.last_hidden_state.shape == base.shape == (2, 1 + 16 // 2, 32)  # class token + half the patches


def test_timm_beit_with_tokens_matches_a_hand_built_zero_padded_bias():
    """Sec. 3.1 re-done with the unpatched blocks and a bias embedded by indexing."""
    case = _BY_NAME["timm-beit-shared"]
    model, images = case.make()
    tokens = ta.add_calibration_tokens(model, m=3, generator=torch.Generator().manual_seed(4))
    with torch.no_grad():
        got = model.forward_features(images)
        x = model.patch_embed(images)
        x = torch.cat([model.cls_token.expand(x.shape[0], -1, -1), x], dim=1)  # (B, N, F)
        n = x.shape[1]
        bias = model.rel_pos_bias()  # (H, N, N)
        full = torch.zeros(bias.shape[0], n + 3, n + 3)
        full[:, :n, :n] = bias
        for i, block in enumerate(model.blocks):
            extra = tokens["default"][i].expand(x.shape[0], -1, -1)
            x = type(block).forward(block, torch.cat([x, extra], dim=1), shared_rel_pos_bias=full)[:, :n]
        expected = model.norm(x)
    torch.testing.assert_close(got, expected, rtol=0, atol=1e-6)


def test_clip_model_takes_tokens_in_its_vision_tower_only():
    from transformers import CLIPConfig, CLIPModel

    small = {"hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 2, "num_attention_heads": 2}
    torch.manual_seed(0)
    model = CLIPModel(CLIPConfig(text_config=small, vision_config={**small, "image_size": 32, "patch_size": 8}, projection_dim=16)).eval()
    images, ids = torch.rand(2, 3, 32, 32), torch.randint(0, 99, (2, 5))
    with torch.no_grad():
        base = model(input_ids=ids, pixel_values=images)
        tokens = ta.add_calibration_tokens(model, m=2)
        on = model(input_ids=ids, pixel_values=images)
    assert tokens.blocks == tuple(model.vision_model.encoder.layers)
    assert torch.equal(on.text_embeds, base.text_embeds) and not torch.equal(on.image_embeds, base.image_embeds)


@pytest.mark.parametrize("name", ["hf-beit-relpos", "hf-data2vec", "hf-dinov3", "timm-beit", "timm-relpos"])
def test_swaps_survive_gradient_checkpointing(name):
    """Recomputed blocks extend their bias / rotary table again: same token gradients."""
    case = _BY_NAME[name]
    model, images = case.make()
    tokens = ta.add_calibration_tokens(model, m=2, mode="single")

    def grad():
        tokens.zero_grad()
        torch.manual_seed(5)  # the same drop-path / rotary jitter in both runs (the replay restores the RNG)
        features(case.run(model, images))[0].square().sum().backward()
        return tokens["default"].grad.clone()

    model.train()
    plain = grad()
    if case.library == "timm":
        model.set_grad_checkpointing(True)
    else:
        hf_checkpointing(model, use_reentrant=False)
    torch.testing.assert_close(grad(), plain)


def test_installed_bias_wrappers_follow_deepcopy_and_leave_with_remove():
    import copy

    case = _BY_NAME["hf-beit-relpos"]
    model, images = case.make()
    tokens = ta.add_calibration_tokens(model, m=2)
    with torch.no_grad():
        before = case.run(model, images).last_hidden_state  # installs the wrappers
        clone = copy.deepcopy(model)
        for key, param in clone.named_parameters():
            if "relative_position_bias_table" in key:
                param.zero_()
        assert torch.equal(case.run(model, images).last_hidden_state, before)
        assert not torch.equal(case.run(clone, images).last_hidden_state, before)
    bias_modules = [m for m in model.modules() if type(m).__name__ == "BeitRelativePositionBias"]
    assert all("forward" in m.__dict__ for m in bias_modules)
    ta.get_calibration_tokens(clone).remove()
    assert all("forward" in m.__dict__ for m in bias_modules)  # the original keeps its own
    tokens.remove()
    assert not any("forward" in m.__dict__ for m in bias_modules)
