"""The depth-model adapter interface and the registry that picks one for a model.

A :class:`DepthAdapter` hides what differs between depth models behind one call: images in
``[0, 1]`` of shape ``(B, 3, H, W)`` go in, the model's native prediction ``(B, H, W)`` comes out
(relative disparity for Depth Anything and MiDaS, metric depth for metric models). It also says
where its decoder is
(``adapter.decoder_stages()``, what ``add_calibration_tokens(model, decoder=..., decoder_kind=...)``
takes), the patch size, and the input normalization.

Where the encoder's transformer blocks are is not the adapter's business: the backends
(`tokenadapt.backends`) find them on ``adapter.model``, so ``add_calibration_tokens(adapter.model)``
and ``load_calibration_tokens(adapter.model, path)`` take no ``blocks=``, and token files record
the backend that found them. ``adapter.blocks`` shows what they found.

Supporting another depth model is one small class::

    @register_adapter("UniDepthV2")
    class UniDepthAdapter(DepthAdapter):
        output_kind = "depth"

        def forward_normalized(self, pixel_values):  # (B, 3, H, W) -> (B, h, w)
            return self.model.infer(pixel_values)["depth"][:, 0]

(for a model whose blocks no backend knows, give the model a ``calibration_token_blocks()``
method returning a `tokenadapt.BlockSpec`, or use `GenericAdapter` with ``blocks=``).

Finding the adapter for a model is `tokenadapt.models.lookup` (it imports the built-in
adapters, which import this module). The registry is keyed by the model's class name (walking its MRO, so subclasses match) rather than
by the class object, so registering Hugging Face models never imports ``transformers``.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Any, Literal, TypeVar

import torch
import torch.nn.functional as F
from torch import nn

from tokenadapt.backends import resolve_blocks

OutputKind = Literal["disparity", "depth"]
OUTPUT_KINDS: tuple[str, ...] = ("disparity", "depth")
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "OUTPUT_KINDS",
    "DepthAdapter",
    "OutputKind",
    "adapter_registry",
    "nearest_valid_sizes",
    "register_adapter",
    "unregister_adapter",
]

_REGISTRY: dict[str, type[DepthAdapter]] = {}
A = TypeVar("A", bound="type[DepthAdapter]")


def nearest_valid_sizes(size: int, multiple: int) -> tuple[int, int]:
    """The multiples of ``multiple`` just below and just above ``size`` (the lower one at least 1x).

    >>> nearest_valid_sizes(30, 14)
    (28, 42)
    >>> nearest_valid_sizes(5, 14)
    (14, 14)
    """
    low = max(multiple, (size // multiple) * multiple)
    high = max(multiple, math.ceil(size / multiple) * multiple)
    return low, high


class DepthAdapter(ABC):
    """One depth model behind one interface: ``adapter(images) -> (B, H, W)``.

    Subclasses set ``output_kind`` (or pass it) and implement :meth:`forward_normalized`. Calling the adapter keeps the autograd graph (the trainer
    backpropagates through it into calibration tokens); wrap it in ``torch.no_grad()`` to infer.

    Args:
        model: the depth model; it is used as is (not copied, not frozen, mode unchanged).
        patch_size: the encoder's patch size; image sides must be multiples of it.
        mean: per-channel input mean, applied as ``(x - mean) / std`` to images in ``[0, 1]``.
        std: per-channel input standard deviation.
        output_kind: ``"disparity"`` (relative inverse depth) or ``"depth"`` (metric); ``None``
            keeps the class default.
    """

    output_kind: OutputKind = "disparity"

    def __init__(
        self,
        model: nn.Module,
        *,
        patch_size: int,
        mean: tuple[float, float, float] = IMAGENET_MEAN,
        std: tuple[float, float, float] = IMAGENET_STD,
        output_kind: OutputKind | None = None,
    ) -> None:
        if not isinstance(model, nn.Module):
            raise TypeError(f"model must be a torch.nn.Module, got {type(model).__name__}")
        if not isinstance(patch_size, int) or patch_size < 1:
            raise ValueError(f"patch_size={patch_size!r} is invalid; expected a positive int")
        if len(mean) != 3 or len(std) != 3 or min(std) <= 0:
            raise ValueError(f"mean={mean!r}, std={std!r}: expected 3 values each, std > 0")
        if output_kind is not None:
            if output_kind not in OUTPUT_KINDS:
                raise ValueError(f"output_kind={output_kind!r}; expected one of {OUTPUT_KINDS}")
            self.output_kind = output_kind
        self.model = model
        self.patch_size = patch_size
        self.mean = tuple(float(v) for v in mean)
        self.std = tuple(float(v) for v in std)

    # -- what a subclass provides ------------------------------------------------------------
    @property
    def blocks(self) -> list[nn.Module]:
        """The encoder's transformer blocks, in order, as the backends find them on ``self.model``
        (what ``add_calibration_tokens(self.model)`` attaches to)."""
        return list(resolve_blocks(self.model).blocks)

    @abstractmethod
    def forward_normalized(self, pixel_values: torch.Tensor) -> torch.Tensor:
        """Run the model on normalized input ``(B, 3, H, W)``; return ``(B, h, w)`` at any h, w."""

    def decoder_stages(self) -> list[nn.Module]:
        """The decoder's stages in the order they run, for a decoder adapter (`tokenadapt.decoder`).

        Each stage returns a feature map ``(B, C, h, w)``: the ``affine`` adapter scales and shifts
        its channels; the ``lora`` adapter targets the Conv2d / Linear layers inside the stages. The
        list's order is the stages' stable index in token files. Default: ``[]`` (no decoder adapter).
        """
        return []

    # -- shared behaviour --------------------------------------------------------------------
    @property
    def device(self) -> torch.device:
        """The device of the model's first parameter (CPU for a parameter-free model)."""
        param = next(self.model.parameters(), None)
        return param.device if param is not None else torch.device("cpu")

    @property
    def dtype(self) -> torch.dtype:
        """The floating dtype of the model's first parameter (float32 for a parameter-free model)."""
        param = next(self.model.parameters(), None)
        return param.dtype if param is not None else torch.float32

    def check_size(self, height: int, width: int) -> None:
        """Raise ``ValueError`` unless both sides are multiples of the patch size.

        The message names the nearest valid sizes, e.g. ``use 28 or 42 for the height``.
        """
        p = self.patch_size
        bad = [(n, s) for n, s in (("height", height), ("width", width)) if s % p or s < p]
        if bad:
            hints = "; ".join(f"{n} {s} -> {' or '.join(map(str, sorted(set(nearest_valid_sizes(s, p)))))}"
                              for n, s in bad)
            raise ValueError(
                f"image size {height}x{width} does not fit {type(self.model).__name__}: both sides must "
                f"be multiples of the patch size {p}. Nearest valid sizes: {hints}; resize or crop the "
                f"images, or use adapter.valid_size(h, w) to pick one"
            )

    def valid_size(self, height: int, width: int) -> tuple[int, int]:
        """The patch-size multiple nearest to each side (ties round up), at least one patch.

        >>> from torch import nn
        >>> from tokenadapt.models import GenericAdapter
        >>> adapter = GenericAdapter(nn.Conv2d(3, 1, 1), forward=None, blocks=[], patch_size=14)
        >>> adapter.valid_size(480, 640)
        (476, 644)
        """
        p = self.patch_size
        return tuple(max(p, math.floor(s / p + 0.5) * p) for s in (height, width))  # type: ignore[return-value]

    def normalize(self, images: torch.Tensor) -> torch.Tensor:
        """``(B, 3, H, W)`` in ``[0, 1]`` -> normalized model input, on the model's device and dtype."""
        images = images.to(device=self.device, dtype=self.dtype)
        mean = torch.tensor(self.mean, device=images.device, dtype=images.dtype).view(1, 3, 1, 1)
        std = torch.tensor(self.std, device=images.device, dtype=images.dtype).view(1, 3, 1, 1)
        return (images - mean) / std

    def __call__(self, images: torch.Tensor) -> torch.Tensor:
        """Predict ``(B, H, W)`` (native output kind) from images ``(B, 3, H, W)`` in ``[0, 1]``.

        The prediction is resized (bilinear) to the input's ``H, W``.
        """
        if not isinstance(images, torch.Tensor) or images.ndim != 4 or images.shape[1] != 3:
            shape = tuple(images.shape) if isinstance(images, torch.Tensor) else type(images).__name__
            raise ValueError(f"images must be a (B, 3, H, W) tensor in [0, 1], got {shape}")
        height, width = images.shape[-2:]
        self.check_size(height, width)
        out = self.forward_normalized(self.normalize(images))
        if out.ndim == 4 and out.shape[1] == 1:
            out = out[:, 0]
        if out.ndim != 3:
            raise ValueError(
                f"{type(self).__name__}.forward_normalized returned shape {tuple(out.shape)}; "
                "expected (B, h, w) or (B, 1, h, w)"
            )
        if out.shape[-2:] != (height, width):
            out = F.interpolate(out[:, None], size=(height, width), mode="bilinear", align_corners=False)[:, 0]
        return out

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(model={type(self.model).__name__}, patch_size={self.patch_size}, "
                f"output_kind={self.output_kind!r}, blocks={len(self.blocks)})")

    @classmethod
    def from_model(cls, model: nn.Module, **kwargs: Any) -> DepthAdapter:
        """Build the adapter from the model and optional overrides (registered adapters do)."""
        raise TypeError(
            f"{cls.__name__} cannot be built from a model alone; construct it with its arguments"
        )


def register_adapter(*model_class_names: str) -> Callable[[A], A]:
    """Class decorator: use this adapter for models whose class (or a base class) has this name.

    Registering a name twice raises ``ValueError`` quoting it.
    """
    if not model_class_names or not all(isinstance(n, str) and n for n in model_class_names):
        raise TypeError(f"register_adapter takes model class names as strings, got {model_class_names!r}")

    def decorate(adapter_cls: A) -> A:
        if not (isinstance(adapter_cls, type) and issubclass(adapter_cls, DepthAdapter)):
            raise TypeError(f"{adapter_cls!r} is not a DepthAdapter subclass")
        for name in model_class_names:
            if name in _REGISTRY:
                raise ValueError(
                    f"an adapter for model class {name!r} is already registered "
                    f"({_REGISTRY[name].__name__}); pick another name or subclass that adapter"
                )
        for name in model_class_names:
            _REGISTRY[name] = adapter_cls
        return adapter_cls

    return decorate


def unregister_adapter(*model_class_names: str) -> None:
    """Remove registrations (e.g. a test's own adapter); unknown names raise ``KeyError`` naming them."""
    unknown = [n for n in model_class_names if n not in _REGISTRY]
    if unknown:
        raise KeyError(f"no adapter is registered for {unknown}; registered: {sorted(_REGISTRY)}")
    for name in model_class_names:
        del _REGISTRY[name]


def adapter_registry() -> dict[str, type[DepthAdapter]]:
    """A copy of what `register_adapter` has registered so far (model class name -> adapter class)."""
    return dict(_REGISTRY)
