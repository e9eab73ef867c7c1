"""Frozen convolutions that keep only what the token gradients need: their weight, not their input.

Autograd's convolution formula saves the input for the weight gradient even when the weight is
frozen. In a token step every convolution after the first block (the DPT neck and head) is frozen
but sits on the gradient path to the tokens, so it saves its input for nothing (a large share of
what a DPT-style step keeps for backward; ``benchmarks/train_cost.py`` measures it).
``_FrozenConv`` saves the weight only; its backward is the adjoint convolution, which gives the
same input gradient without reading the input.

``lean_frozen_convs`` installs a callable ``forward`` on each eligible convolution *instance* (as
``tokenadapt.patch`` does for blocks); it routes to ``_FrozenConv`` only while the weight is frozen,
gradients are on and the input needs them, so teacher passes (``no_grad``), fine-tuning and
inference run the module's own forward. ``restore_convs`` removes it.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["lean_frozen_convs", "restore_convs"]


class _FrozenConv(torch.autograd.Function):
    """``torch.convolution`` with a frozen weight: saves the weight, backward returns grad_input only."""

    @staticmethod
    def forward(ctx, x, weight, bias, stride, padding, dilation, transposed, output_padding, groups):
        ctx.save_for_backward(weight)
        ctx.conf = (x.shape, stride, padding, dilation, transposed, output_padding, groups)
        return torch.convolution(x, weight, bias, stride, padding, dilation, transposed, output_padding, groups)

    @staticmethod
    def backward(ctx, grad):
        # The adjoint of a convolution is the transposed convolution with the same weight (and back),
        # so grad_input is one plain forward kernel that never reads the input.
        (weight,) = ctx.saved_tensors
        # Under autocast the forward ran in bf16 / fp16 and grad arrives so; autograd casts the result
        # back to the input's dtype.
        weight = weight.to(grad.dtype)
        shape, stride, padding, dilation, transposed, _output_padding, groups = ctx.conf
        if transposed:
            return F.conv2d(grad, weight, None, stride, padding, dilation, groups), *([None] * 8)
        k = weight.shape[-2:]
        # Rows / columns the strided forward never read: the transposed conv must pad them back.
        extra = [shape[2 + i] - ((grad.shape[2 + i] - 1) * stride[i] - 2 * padding[i] + dilation[i] * (k[i] - 1) + 1)
                 for i in range(2)]
        return F.conv_transpose2d(grad, weight, None, stride, padding, extra, groups, dilation), *([None] * 8)


class LeanConvForward:
    """The instance ``forward`` of a lean convolution (a callable object, so it is found and removed by type)."""

    def __init__(self, conv: nn.Conv2d | nn.ConvTranspose2d) -> None:
        self.conv = conv

    def __call__(self, x: torch.Tensor, output_size: Any = None) -> torch.Tensor:
        c = self.conv
        frozen = not c.weight.requires_grad and (c.bias is None or not c.bias.requires_grad)
        if not frozen or not (torch.is_grad_enabled() and x.requires_grad) or x.ndim != 4:
            return type(c).forward(c, x) if output_size is None else type(c).forward(c, x, output_size)
        transposed = isinstance(c, nn.ConvTranspose2d)
        out_pad = (c._output_padding(x, output_size, c.stride, c.padding, c.kernel_size, 2, c.dilation)
                   if transposed else (0, 0))
        return _FrozenConv.apply(x, c.weight, c.bias, c.stride, c.padding, c.dilation, transposed, list(out_pad),
                                 c.groups)


def _eligible(module: nn.Module) -> bool:
    # Exactly these classes (a subclass may change forward), zero padding given as numbers.
    return (type(module) in (nn.Conv2d, nn.ConvTranspose2d) and module.padding_mode == "zeros"
            and not isinstance(module.padding, str) and "forward" not in vars(module))


def lean_frozen_convs(model: nn.Module) -> list[nn.Module]:
    """Install the lean forward on every plain zero-padded ``Conv2d`` / ``ConvTranspose2d`` of ``model``.

    Modules that already carry an instance ``forward`` (ours or anyone's) are left alone.

    Returns:
        The patched modules, for ``restore_convs``.
    """
    patched = [m for m in model.modules() if _eligible(m)]
    for module in patched:
        object.__setattr__(module, "forward", LeanConvForward(module))
    return patched


def restore_convs(modules: list[nn.Module]) -> None:
    """Remove the lean forwards that ``lean_frozen_convs`` installed; the modules are as before."""
    for module in modules:
        if isinstance(vars(module).get("forward"), LeanConvForward):
            del vars(module)["forward"]
