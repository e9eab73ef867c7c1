"""The token mechanism: modes against a hand-written reference, options, bad input."""

import copy
import pickle

import pytest
import timm
import torch
from families import hf_checkpointing
from torch import nn

import tokenadapt as ta
from tokenadapt.backends import Backend, BlockSpec, register_backend


def _vit(**kw):
    torch.manual_seed(0)
    args = dict(img_size=32, depth=4, embed_dim=48, num_heads=2, num_classes=0)
    args.update(kw)
    return timm.create_model("vit_tiny_patch16_224", pretrained=False, **args).eval()


def _images(batch=2, size=32):
    return torch.rand(batch, 3, size, size, generator=torch.Generator().manual_seed(7))


def _reference(model, images, tokens_per_block, carry=False):
    """Independent re-implementation of Sec. 3.1 with the unpatched blocks.

    tokens_per_block: {block index: (M, F) tensor}; with carry=True (single mode)
    only the first entry is used and the token outputs flow into later blocks.
    """
    x = model.norm_pre(model._pos_embed(model.patch_embed(images)))
    n = x.shape[1]
    carried = None
    for i, block in enumerate(model.blocks):
        if i not in tokens_per_block:
            x = type(block).forward(block, x)
            continue
        t = carried if (carry and carried is not None) else tokens_per_block[i].expand(x.shape[0], -1, -1)
        y = type(block).forward(block, torch.cat([x, t], 1))
        x, carried = y[:, :n], y[:, n:]
    return model.forward_head(model.norm(x))


@pytest.mark.parametrize("mode", ["layerwise", "shared", "single"])
def test_modes_match_reference(mode):
    model, images = _vit(), _images()
    tokens = ta.add_calibration_tokens(model, layers=[1, 3], m=3, mode=mode, init_std=1.0, generator=torch.Generator().manual_seed(0))
    param = tokens["default"]
    assert tuple(param.shape) == ((2, 3, 48) if mode == "layerwise" else (1, 3, 48))
    per_block = {1: param[0], 3: param[1] if mode == "layerwise" else param[0]}
    with torch.no_grad():
        got = model(images)
        tokens.remove()
        want = _reference(model, images, per_block, carry=mode == "single")
    torch.testing.assert_close(got, want, atol=1e-6, rtol=1e-6)


def test_single_mode_differs_from_shared():
    model, images = _vit(), _images()
    gen = torch.Generator().manual_seed(0)
    tokens = ta.add_calibration_tokens(model, m=3, mode="single", name="s", generator=gen)
    ta.add_calibration_tokens(model, m=3, mode="shared", name="h")
    with torch.no_grad():
        tokens["s"].normal_(0, 1.0)  # large enough to move the outputs visibly
        tokens["h"].copy_(tokens["s"])
        tokens.use("s")  # the last set added is the active one
        single = model(images)
        tokens.use("h")
        shared = model(images)
    assert not torch.allclose(single, shared)


def test_num_parameters_and_layers():
    model = _vit()
    tokens = ta.add_calibration_tokens(model, layers=[-1, 0], m=5)
    assert tokens.config("default").layers == (0, 3)
    assert tokens.num_parameters() == 2 * 5 * 48
    assert [p.numel() for p in tokens.parameters()] == [2 * 5 * 48]


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        (dict(layers=[4]), ValueError, r"layers=\[4\].*4-block model.*\[-4, 4\)"),
        (dict(layers=[0, 0]), ValueError, "twice"),
        (dict(layers=[]), ValueError, "selects no block"),
        (dict(layers="all"), TypeError, "layers='all'"),
        (dict(m=0), ValueError, "m=0"),
        (dict(mode="deep"), ValueError, "mode='deep'.*layerwise"),
        (dict(name="my cam"), ValueError, "name='my cam'"),
        (dict(init="ones"), ValueError, "init='ones'"),
    ],
)
def test_bad_arguments_leave_model_untouched(kwargs, error, match):
    model, images = _vit(), _images()
    with torch.no_grad():
        before = model(images)
    with pytest.raises(error, match=match):
        ta.add_calibration_tokens(model, **kwargs)
    assert ta.get_calibration_tokens(model) is None
    assert all("forward" not in b.__dict__ for b in model.blocks)
    assert all(p.requires_grad for p in model.parameters())
    with torch.no_grad():
        assert torch.equal(model(images), before)


def test_duplicate_name_and_unknown_set():
    model = _vit()
    tokens = ta.add_calibration_tokens(model, name="a")
    with pytest.raises(ValueError, match="name='a' already names"):
        ta.add_calibration_tokens(model, name="a")
    with pytest.raises(KeyError, match="no token set named 'b'"):
        tokens.use("b")
    with pytest.raises(ValueError, match="3 samples"):
        tokens.use(["a", None])
        with torch.no_grad():
            model(_images(batch=3))


def test_second_set_switching_and_delete():
    model, images = _vit(), _images()
    tokens = ta.add_calibration_tokens(model, name="cam_a")
    ta.add_calibration_tokens(model, name="cam_b", m=2)
    assert tokens.names == ["cam_a", "cam_b"] and tokens.active == "cam_b"
    with torch.no_grad():
        b = model(images)
        tokens.use("cam_a")
        a = model(images)
        tokens.use(None)
        off = model(images)
        tokens.delete_set("cam_a")
        assert tokens.active is None and tokens.names == ["cam_b"]
        tokens.use("cam_b")
        assert torch.equal(model(images), b)
    assert not torch.equal(a, b) and not torch.equal(a, off)


def test_to_dtype_and_device_moves_tokens():
    model, images = _vit(), _images()
    tokens = ta.add_calibration_tokens(model)
    model.to(torch.float64)
    assert tokens["default"].dtype == torch.float64
    with torch.no_grad():
        assert model(images.double()).dtype == torch.float64


def test_pickle_round_trip_keeps_tokens():
    model, images = _vit(), _images()
    ta.add_calibration_tokens(model)
    clone = pickle.loads(pickle.dumps(model))
    with torch.no_grad():
        assert torch.equal(clone(images), model(images))
    assert ta.get_calibration_tokens(clone).blocks[0] is clone.blocks[0]


@pytest.mark.parametrize("batch", [1, 5])
def test_train_mode_and_batch_sizes(batch):
    model, images = _vit(), _images(batch)
    tokens = ta.add_calibration_tokens(model).train()
    model.train()
    out = model(images)
    assert out.shape == (batch, 48)
    out.sum().backward()
    assert tokens["default"].grad is not None


def test_dynamic_image_size():
    model = _vit(dynamic_img_size=True)
    ta.add_calibration_tokens(model, m=2)
    with torch.no_grad():
        for size in (32, 48, 64):
            feats = model.forward_intermediates(_images(1, size), intermediates_only=True)
            assert feats[-1].shape == (1, 48, size // 16, size // 16)


def _token_grad(model, images):
    tokens = ta.get_calibration_tokens(model)
    tokens.zero_grad()
    model(images).square().sum().backward()
    return tokens["default"].grad.clone()


@pytest.mark.parametrize("mode", ["layerwise", "single"])
def test_timm_gradient_checkpointing_gives_same_gradients(mode):
    model, images = _vit(), _images()
    ta.add_calibration_tokens(model, m=2, mode=mode)
    plain = _token_grad(model, images)
    model.set_grad_checkpointing(True)
    torch.testing.assert_close(_token_grad(model, images), plain)


def test_hf_gradient_checkpointing_gives_same_gradients():
    from transformers import Dinov2Config, Dinov2Model

    torch.manual_seed(0)
    model = Dinov2Model(Dinov2Config(hidden_size=32, num_hidden_layers=3, num_attention_heads=2, image_size=28, patch_size=7)).train()
    tokens = ta.add_calibration_tokens(model, m=2)
    images = _images(2, 28)

    def grad():
        tokens.zero_grad()
        model(pixel_values=images).last_hidden_state.square().sum().backward()
        return tokens["default"].grad.clone()

    plain = grad()
    hf_checkpointing(model)
    torch.testing.assert_close(grad(), plain)


def test_torch_compile_matches_eager():
    model, images = _vit(depth=2), _images()
    ta.add_calibration_tokens(model, m=2)
    with torch.no_grad():
        eager = model(images)
        compiled = torch.compile(model)(images)
    torch.testing.assert_close(compiled, eager, atol=1e-5, rtol=1e-5)


def test_eva_rope_gives_tokens_the_identity_rotation():
    from timm.layers.pos_embed_sincos import apply_rot_embed_cat

    from tokenadapt.backends import resolve_blocks

    model = timm.create_model("eva02_tiny_patch14_224", pretrained=False, img_size=28, depth=2, embed_dim=48, num_heads=2)
    spec = resolve_blocks(model)  # the timm backend's spec: its extend_args adapts the rotary table
    rope = torch.randn(6, 8)  # (N_patch, 2·D) with D = 4
    q = torch.randn(2, 2, 6 + 3, 4)
    _, kwargs = spec.extend_args((), {"rope": rope}, 3, spec.blocks[0])
    rotated = apply_rot_embed_cat(q, kwargs["rope"])
    torch.testing.assert_close(rotated[:, :, :6], apply_rot_embed_cat(q[:, :, :6], rope))
    torch.testing.assert_close(rotated[:, :, 6:], q[:, :, 6:])


class _MyNet(nn.Module):
    def __init__(self):
        super().__init__()
        self.stem = nn.Linear(3, 16)
        self.layers = nn.ModuleList([timm.models.vision_transformer.Block(16, 2) for _ in range(2)])

    def forward(self, x):  # x: (B, N, 3)
        x = self.stem(x)
        for layer in self.layers:
            x = layer(x)
        return x


def test_unknown_model_error_and_explicit_blocks():
    net = _MyNet().eval()
    with pytest.raises(TypeError, match="no backend knows .*_MyNet.*blocks="):
        ta.add_calibration_tokens(net)
    tokens = ta.add_calibration_tokens(net, blocks=net.layers, m=2)
    assert tokens.dim == 16 and tokens.family == "explicit"
    assert net(torch.rand(2, 5, 3)).shape == (2, 5, 16)


def test_registering_a_backend_and_duplicates():
    def matches(model):
        return isinstance(model, _MyNet)

    def resolve(model):
        return BlockSpec(tuple(model.layers), 16, "mynet")

    register_backend(Backend("mynet-test", matches, resolve))
    try:
        assert ta.add_calibration_tokens(_MyNet()).family == "mynet"
        with pytest.raises(ValueError, match="'mynet-test' is already registered"):
            register_backend(Backend("mynet-test", matches, resolve))
    finally:
        from tokenadapt.backends import registry

        del registry._BACKENDS["mynet-test"]


def test_blocks_with_tensor_arguments_are_refused():
    model = _vit()
    ta.add_calibration_tokens(model)
    x = torch.rand(1, 3, 48)
    mask = torch.zeros(3, 3, dtype=torch.bool)
    with pytest.raises(NotImplementedError, match="tensor argument 'attn_mask'"):
        model.blocks[0](x, attn_mask=mask)


def test_remove_restores_requires_grad_and_foreign_forward():
    model = _vit()
    model.head = nn.Linear(48, 2)
    model.head.weight.requires_grad_(False)
    sentinel = model.blocks[0].forward
    model.blocks[0].forward = lambda x, *a, **k: sentinel(x, *a, **k) * 1  # someone else's patch
    foreign = model.blocks[0].forward
    tokens = ta.add_calibration_tokens(model)
    assert not any(p.requires_grad for n, p in model.named_parameters() if "_tokenadapt" not in n)
    tokens.remove()
    assert model.blocks[0].forward is foreign
    assert model.head.bias.requires_grad and not model.head.weight.requires_grad
    with pytest.raises(RuntimeError, match="removed"):
        tokens.use("default")


def test_freeze_base_false_keeps_base_trainable():
    model = _vit()
    ta.add_calibration_tokens(model, freeze_base=False)
    assert all(p.requires_grad for p in model.parameters())


def test_deepcopy_of_patched_model_is_independent():
    model, images = _vit(), _images()
    tokens = ta.add_calibration_tokens(model)
    clone = copy.deepcopy(model)
    ta.get_calibration_tokens(clone).remove()
    assert ta.get_calibration_tokens(model) is tokens
    with torch.no_grad():
        assert not torch.equal(clone(images), model(images))


def test_core_import_pulls_in_no_task_or_model_library():
    import subprocess
    import sys

    code = "import sys, tokenadapt; print(sorted(m for m in ('timm', 'transformers', 'tokenadapt.fisheye', 'tokenadapt.recipe') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "[]"
