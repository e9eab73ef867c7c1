"""Lean frozen convolutions: same token gradients as autograd's convolution, less saved, removed after training."""

import pytest
import torch
from recipe_helpers import tiny_depth_anything
from torch import nn

from tokenadapt.recipe import TrainConfig, TrainingRun, train_tokens
from tokenadapt.recipe.lean import LeanConvForward, lean_frozen_convs, restore_convs

CONVS = {
    "plain": lambda: nn.Conv2d(3, 4, 3, padding=1),
    "strided_odd": lambda: nn.Conv2d(3, 4, 3, stride=2, padding=1),  # odd input: rows the forward never reads
    "dilated_grouped": lambda: nn.Conv2d(4, 6, 3, padding=2, dilation=2, groups=2),
    "kernel_4_stride_4": lambda: nn.Conv2d(3, 5, 4, stride=4),
    "transposed": lambda: nn.ConvTranspose2d(3, 4, 4, stride=2, padding=1),
    "transposed_outpad": lambda: nn.ConvTranspose2d(3, 4, 3, stride=2, padding=1, output_padding=1),
}


@pytest.mark.parametrize("name", list(CONVS))
def test_input_gradient_matches_autograd_in_float64(name):
    torch.manual_seed(0)
    conv = CONVS[name]().double().requires_grad_(False)
    x = torch.randn(2, conv.in_channels, 11, 13, dtype=torch.float64, requires_grad=True)
    ref_out = conv(x)
    (ref,) = torch.autograd.grad(ref_out, x, torch.ones_like(ref_out))
    patched = lean_frozen_convs(conv)
    assert patched == [conv]
    out = conv(x)
    assert out.grad_fn is not None and "FrozenConv" in type(out.grad_fn).__name__
    torch.testing.assert_close(out, ref_out, rtol=0, atol=0)
    (got,) = torch.autograd.grad(out, x, torch.ones_like(out))
    torch.testing.assert_close(got, ref, rtol=1e-12, atol=1e-12)
    assert torch.autograd.gradcheck(lambda t: conv(t), (x[:1, :, :7, :6].detach().requires_grad_(),))


def test_engages_only_for_frozen_weights_on_the_gradient_path():
    conv = nn.Conv2d(3, 4, 3, padding=1)
    lean_frozen_convs(conv)
    x = torch.randn(1, 3, 8, 8, requires_grad=True)
    assert type(conv(x).grad_fn).__name__ == "ConvolutionBackward0"  # trainable weight: autograd's own
    conv.requires_grad_(False)
    conv.bias.requires_grad_(True)  # a trainable bias needs its gradient: autograd's own
    assert type(conv(x).grad_fn).__name__ == "ConvolutionBackward0"
    conv.bias.requires_grad_(False)
    assert conv(x.detach()).grad_fn is None  # no gradient wanted: the plain forward
    with torch.no_grad():
        assert conv(x).grad_fn is None


def test_same_token_gradients_less_saved_and_restored_after_training(tmp_path):
    def token_grad(lean):
        adapter = tiny_depth_anything()
        run = TrainingRun(adapter, [None] * 2, TrainConfig(batch_size=2, size=(28, 28), m=4, lean_convs=lean), tmp_path)
        x = torch.rand(2, 3, 28, 28, generator=torch.Generator().manual_seed(0))
        loss = run.loss(x)
        loss.backward()
        n_lean = sum(isinstance(vars(m).get("forward"), LeanConvForward) for m in adapter.model.modules())
        run.close()
        left = sum("forward" in vars(m) for m in adapter.model.modules() if isinstance(m, nn.Conv2d))
        return run.params[0].grad.clone(), n_lean, left

    g_full, n_full, _ = token_grad(False)
    g_lean, n_lean, left = token_grad(True)
    assert n_full == 0 and n_lean > 5 and left == 0
    torch.testing.assert_close(g_lean, g_full, rtol=1e-4, atol=1e-7)


def test_train_tokens_leaves_no_lean_forward_behind(tmp_path):
    adapter = tiny_depth_anything()
    data = [torch.rand(3, 28, 28, generator=torch.Generator().manual_seed(i)) for i in range(2)]
    train_tokens(adapter, data, tmp_path, TrainConfig(steps=1, batch_size=2, size=(28, 28), m=2), progress=False)
    convs = [m for m in adapter.model.modules() if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d))]
    assert convs and not any("forward" in vars(m) for m in convs)


def test_restore_leaves_foreign_forwards_alone():
    conv = nn.Conv2d(3, 4, 3)
    object.__setattr__(conv, "forward", lambda x: x)  # someone else's instance forward
    assert lean_frozen_convs(conv) == []
    restore_convs([conv])
    assert "forward" in vars(conv)


def test_under_bf16_autocast_matches_autocast_convolution():
    torch.manual_seed(0)
    conv = nn.Conv2d(3, 4, 3, stride=2, padding=1).requires_grad_(False)
    x = torch.randn(2, 3, 9, 10, requires_grad=True)
    grads = []
    for lean in (False, True):
        if lean:
            lean_frozen_convs(conv)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = conv(x)
        (g,) = torch.autograd.grad(out.float().sum(), x)
        assert g.dtype == torch.float32
        grads.append(g)
    torch.testing.assert_close(grads[1], grads[0], rtol=2e-2, atol=2e-2)
