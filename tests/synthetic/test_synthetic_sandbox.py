"""Sandbox model: dynamic sizes, the layout the calibration-token core patches, weights I/O."""

import pytest
import torch
import torch.nn as nn

from tokenadapt.synthetic.sandbox import (
    SandboxConfig,
    SandboxDepthModel,
    default_weights_path,
    load_sandbox_model,
    save_sandbox_model,
)

TINY = SandboxConfig(img_size=32, embed_dim=48, depth=4, num_heads=2, taps=(0, 1, 2, 3), features=16)


@pytest.mark.parametrize("size", [(64, 64), (96, 96), (128, 128), (160, 160), (64, 96), (72, 40)])
def test_forward_shape_on_several_sizes(size):
    model = SandboxDepthModel(TINY).eval()
    with torch.no_grad():
        out = model(torch.rand(2, 3, *size))
    assert out.shape == (2, *size) and bool((out >= 0).all())


def test_layout_the_token_core_expects():
    from timm.models.vision_transformer import Block

    model = SandboxDepthModel(TINY)
    assert isinstance(model.blocks, nn.ModuleList) and all(isinstance(b, Block) for b in model.blocks)
    assert (model.patch_size, model.embed_dim, model.output_kind) == (8, 48, "disparity")


def test_tokens_appended_inside_blocks_are_dropped_before_reassembly():
    """Mimic the core: each block sees 3 extra tokens appended to its input; output shape holds."""
    model = SandboxDepthModel(TINY).eval()
    x = torch.rand(1, 3, 32, 32)
    with torch.no_grad():
        plain = model(x)
        for blk in model.blocks:
            original = blk.forward
            blk.forward = lambda t, f=original: f(torch.cat([t, torch.zeros(t.shape[0], 3, t.shape[2])], 1))
        patched = model(x)
    assert patched.shape == plain.shape
    assert not torch.equal(patched, plain)  # the extra tokens did take part in attention


def test_bad_inputs_raise():
    model = SandboxDepthModel(TINY)
    with pytest.raises(ValueError, match="multiple of patch_size"):
        model(torch.rand(1, 3, 30, 32))
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        model(torch.rand(3, 32, 32))
    with pytest.raises(ValueError, match="taps"):
        SandboxDepthModel(SandboxConfig(depth=4, taps=(0, 1, 2, 4)))
    with pytest.raises(ValueError, match="SandboxConfig options have unknown keys"):
        SandboxConfig.from_dict({"depth": 2, "width": 3})


def test_save_load_roundtrip(tmp_path):
    model = SandboxDepthModel(TINY).eval()
    path = save_sandbox_model(model, tmp_path / "m.safetensors", extra={"note": "test"})
    loaded = load_sandbox_model(path)
    assert loaded.config == TINY
    x = torch.rand(1, 3, 32, 32)
    with torch.no_grad():
        torch.testing.assert_close(loaded(x), model(x), atol=2e-2, rtol=2e-2)  # stored as float16
    with pytest.raises(FileNotFoundError, match="train_sandbox.py"):
        load_sandbox_model(tmp_path / "missing.safetensors")


@pytest.mark.skipif(not default_weights_path().is_file(), reason="no shipped sandbox weights yet")
def test_shipped_weights_load_and_run():
    model = load_sandbox_model()
    with torch.no_grad():
        out = model(torch.rand(1, 3, 64, 64))
    assert out.shape == (1, 64, 64) and torch.isfinite(out).all()
    assert default_weights_path().stat().st_size <= 15_000_000


def test_tokens_attach_through_the_sandbox_backend(tmp_path):
    import tokenadapt as ta
    from tokenadapt.synthetic import SandboxConfig, SandboxDepthModel

    model = SandboxDepthModel(SandboxConfig(depth=2, taps=(0, 1, 1, 1), embed_dim=48, num_heads=2)).eval()
    tokens = ta.add_calibration_tokens(model, m=2)
    assert tokens.family == "sandbox" and tokens.num_blocks == 2
    tokens.save(tmp_path / "t.safetensors")
    tokens.remove()
    loaded = ta.load_calibration_tokens(model, tmp_path / "t.safetensors")
    assert loaded.dim == 48


CONV = SandboxConfig(img_size=32, embed_dim=48, depth=4, num_heads=2, taps=(0, 1, 2, 3), features=16, stem="conv")

HYBRID = SandboxConfig(img_size=32, embed_dim=48, depth=4, num_heads=2, taps=(0, 1, 2, 3), features=16, stem="hybrid",
                       stem_widths=(8, 12, 16))
UNET = SandboxConfig(**{**HYBRID.to_dict(), "decoder": "unet"})
UNET16 = SandboxConfig(**{**UNET.to_dict(), "patch_size": 16, "stem_widths": (8, 8, 12, 16)})  # stride-16 tokens
UNET16S2 = SandboxConfig(**{**UNET16.to_dict(), "stem_widths": (8, 12, 16), "stem_stride": 2})  # no stride-1 stage


@pytest.mark.parametrize("patch", [4, 8, 16])
def test_conv_stem_shapes_and_its_decoder_skip(patch):
    model = SandboxDepthModel(CONV.__class__(**{**CONV.to_dict(), "patch_size": patch})).eval()
    assert len(model.patch_embed.convs) == patch.bit_length() - 1  # log2(p) stride-2 convolutions
    x = torch.rand(2, 3, 64, 48)
    with torch.no_grad():
        out = model(x)
        assert out.shape == (2, 64, 48) and bool((out >= 0).all())
        nn.init.zeros_(model.stem_skip.weight)
        nn.init.zeros_(model.stem_skip.bias)
        assert not torch.equal(model(x), out)  # the stride-2 stem map reaches the decoder


@pytest.mark.parametrize("config", [CONV, HYBRID, UNET, UNET16, UNET16S2],
                         ids=["conv", "hybrid", "hybrid-unet", "hybrid-unet-16", "hybrid-unet-16-stride-2"])
def test_conv_and_hybrid_stems_tokens_off_bit_exact_and_round_trip(tmp_path, config):
    import tokenadapt as ta

    model = SandboxDepthModel(config).eval()
    x = torch.rand(2, 3, 32, 32)
    with torch.no_grad():
        base = model(x)
        tokens = ta.add_calibration_tokens(model, m=4)
        torch.nn.init.normal_(tokens.parameters_of(tokens.active)[0], std=1.0)
        on = model(x)
        with tokens.disabled():
            off = model(x)
    assert torch.equal(off, base) and not torch.equal(on, base)
    tokens.remove()
    loaded = load_sandbox_model(save_sandbox_model(model, tmp_path / "stem.safetensors"))
    assert loaded.config == config
    with torch.no_grad():
        torch.testing.assert_close(loaded(x), base, atol=2e-2, rtol=2e-2)  # stored as float16


def test_conv_stem_bad_options_raise():
    with pytest.raises(ValueError, match="stem='vit'"):
        SandboxDepthModel(SandboxConfig(stem="vit"))
    with pytest.raises(ValueError, match="power of two"):
        SandboxDepthModel(SandboxConfig(img_size=48, patch_size=6, stem="conv"))
    assert SandboxConfig.from_dict({"depth": 8}).stem == "patch"  # files written before the option load as before



def test_hybrid_stem_shapes_and_every_skip_reaches_the_output():
    model = SandboxDepthModel(HYBRID).eval()
    x = torch.rand(2, 3, 40, 56)
    with torch.no_grad():
        out = model(x)
        assert out.shape == (2, 40, 56) and bool((out >= 0).all()) and bool(torch.isfinite(out).all())
        for k, skip in enumerate(model.hybrid_skips):  # strides 4, 2, 1: each one changes the prediction
            saved = skip.weight.clone(), skip.bias.clone()
            nn.init.zeros_(skip.weight)
            nn.init.zeros_(skip.bias)
            assert not torch.equal(model(x), out), f"skip {k} does not reach the output"
            skip.weight.copy_(saved[0])
            skip.bias.copy_(saved[1])
        assert torch.equal(model(x), out)


@pytest.mark.parametrize("options, match", [({"patch_size": 4}, "patch_size=8"), ({"stem_widths": (8, 16)}, "three"),
                                            ({"stem_widths": (8, 0, 16)}, "positive")])
def test_hybrid_stem_bad_options_raise(options, match):
    with pytest.raises(ValueError, match=match):
        SandboxDepthModel(SandboxConfig(**{**HYBRID.to_dict(), **options}))


@pytest.mark.parametrize("config", [UNET, UNET16, UNET16S2], ids=["p8", "p16", "p16-stride-2"])
def test_unet_decoder_shapes_and_every_encoder_map_and_tap_reaches_the_output(config):
    model = SandboxDepthModel(config).eval()
    assert not hasattr(model, "fusion") and not hasattr(model, "hybrid_skips")  # no DPT decoder alongside
    assert len(model.ups) == len(config.stem_widths) and model.pos_embed.shape[1] == (32 // config.patch_size) ** 2
    assert model.patch_embed.stages[0][0][0].stride == (config.stem_stride,) * 2
    x = torch.rand(2, 3, 48, 64)
    with torch.no_grad():
        out = model(x)
        assert out.shape == (2, 48, 64) and bool((out >= 0).all()) and bool(torch.isfinite(out).all())
        for k, up in enumerate(model.ups):  # strides p/2 ... s: the channels after the up-sampled ones are the skip's
            conv = up[0][0]
            saved = conv.weight.clone()
            conv.weight[:, conv.in_channels - config.stem_widths[-1 - k]:] = 0
            assert not torch.equal(model(x), out), f"the encoder map of up stage {k} does not reach the output"
            conv.weight.copy_(saved)
        per_tap = config.embed_dim
        for t in range(4):  # each tap's block output is read
            saved = model.bottleneck.weight.clone()
            model.bottleneck.weight[:, t * per_tap:(t + 1) * per_tap] = 0
            assert not torch.equal(model(x), out), f"tap {t} does not reach the output"
            model.bottleneck.weight.copy_(saved)
        assert torch.equal(model(x), out)


def test_decoder_stages_name_the_modules_that_decode():
    dpt, unet = SandboxDepthModel(HYBRID), SandboxDepthModel(UNET)
    assert dpt.decoder_stages() == [*dpt.fusion, dpt.head]
    assert unet.decoder_stages() == [unet.bottleneck, *unet.ups, unet.head]


def test_unet_decoder_takes_a_decoder_adapter_switched_with_its_tokens():
    import tokenadapt as ta

    model = SandboxDepthModel(UNET).eval()
    x = torch.rand(2, 3, 32, 32)
    with torch.no_grad():
        base = model(x)
        tokens = ta.add_calibration_tokens(model, m=2, decoder=model.decoder_stages(), decoder_kind="affine")
        for p in tokens.parameters_of(tokens.active):
            torch.nn.init.normal_(p, std=0.5)
        on = model(x)
        with tokens.disabled():
            off = model(x)
    assert torch.equal(off, base) and not torch.equal(on, base)


@pytest.mark.parametrize("options, match", [({"decoder": "fpn"}, "decoder='fpn'"),
                                            ({"decoder": "unet", "stem": "patch"}, "stem='patch'"),
                                            ({"decoder": "unet", "stem": "conv"}, "decoder='unet' with stem='hybrid'"),
                                            ({"patch_size": 16}, "16 with four"),
                                            ({"patch_size": 4, "stem_widths": (8, 8)}, "patch_size=4"),
                                            ({"stem_widths": (8, 0, 16)}, "three positive widths"),
                                            ({"stem_stride": 3}, "stem_stride=3"),
                                            ({"stem_stride": 2}, "patch_size=8 with two positive widths or 16 with three"),
                                            ({"stem_stride": 2, "decoder": "dpt"}, "stem_stride=2 with stem='hybrid', "
                                                                                    "decoder='dpt'")])
def test_unet_decoder_bad_options_raise(options, match):
    with pytest.raises(ValueError, match=match):
        SandboxDepthModel(SandboxConfig(**{**UNET.to_dict(), **options}))
    assert SandboxConfig.from_dict({"stem": "hybrid"}).decoder == "dpt"  # files written before the option load as DPT
    assert SandboxConfig.from_dict({"stem": "hybrid"}).stem_stride == 1  # ... and with their full-resolution stage


@pytest.mark.parametrize("config", [TINY, HYBRID, UNET, UNET16, UNET16S2],
                         ids=["patch", "hybrid", "hybrid-unet", "hybrid-unet-16", "hybrid-unet-16-stride-2"])
def test_every_decoder_stage_an_adapter_modulates_reaches_the_output(config):
    import tokenadapt as ta
    from tokenadapt.decoder import stage_channels

    model = SandboxDepthModel(config).eval()
    stages = model.decoder_stages()
    x = torch.rand(2, 3, 32, 32)
    with torch.no_grad():
        base = model(x)
        tokens = ta.add_calibration_tokens(model, m=2, decoder=stages, decoder_kind="affine", with_tokens=False)
        (affine,) = tokens.parameters_of(tokens.active)
        assert torch.equal(model(x), base)  # identity at init
        start = 0
        for k, stage in enumerate(stages):  # a shift on one stage alone (the head too) moves the prediction
            width = stage_channels(stage)
            affine[1, start:start + width] = 0.5
            assert not torch.equal(model(x), base), f"the adapter on stage {k} ({type(stage).__name__}) is bypassed"
            affine[1, start:start + width] = 0.0
            start += width
        assert start == affine.shape[1] and torch.equal(model(x), base)


def test_without_a_position_embedding_the_hybrid_has_no_such_weight_and_round_trips(tmp_path):
    import tokenadapt as ta

    config = SandboxConfig(**{**UNET16.to_dict(), "pos_embed": False})
    model = SandboxDepthModel(config).eval()
    assert model.pos_embed is None and not any("pos_embed" in k for k in model.state_dict())
    x = torch.rand(2, 3, 32, 48)
    with torch.no_grad():
        base = model(x)
        assert base.shape == (2, 32, 48) and bool(torch.isfinite(base).all())
        tokens = ta.add_calibration_tokens(model, m=2)
        with tokens.disabled():
            assert torch.equal(model(x), base)
    tokens.remove()
    loaded = load_sandbox_model(save_sandbox_model(model, tmp_path / "nopos.safetensors"))
    assert loaded.config == config and loaded.pos_embed is None
    with pytest.raises(ValueError, match="pos_embed=False with stem='patch'"):
        SandboxDepthModel(SandboxConfig(pos_embed=False))


def test_a_truncated_or_foreign_weights_file_is_refused_naming_it(tmp_path):
    good = save_sandbox_model(SandboxDepthModel(TINY), tmp_path / "m.safetensors").read_bytes()
    for name, content in [("cut.safetensors", good[: len(good) // 2]), ("noise.safetensors", b"\xff" * 64)]:
        path = tmp_path / name
        path.write_bytes(content)
        with pytest.raises(ValueError, match=rf"{name} is not a readable safetensors file.*expected a sandbox model"):
            load_sandbox_model(path)
        assert path.read_bytes() == content


def test_metadata_reads_what_the_file_records_and_refuses_other_files(tmp_path):
    from safetensors.torch import save_file

    from tokenadapt.synthetic import sandbox_metadata

    path = save_sandbox_model(SandboxDepthModel(TINY), tmp_path / "m.safetensors", extra={"recipe": {"steps": 3}})
    assert sandbox_metadata(path) == {"recipe": {"steps": 3}}
    bare = save_sandbox_model(SandboxDepthModel(TINY), tmp_path / "bare.safetensors")
    assert sandbox_metadata(bare) == {}
    save_file({"x": torch.zeros(1)}, str(tmp_path / "other.safetensors"), metadata={"format": "pt"})
    with pytest.raises(ValueError, match="is not a tokenadapt sandbox model"):
        sandbox_metadata(tmp_path / "other.safetensors")
    with pytest.raises(FileNotFoundError, match="train_sandbox.py"):
        sandbox_metadata(tmp_path / "missing.safetensors")
