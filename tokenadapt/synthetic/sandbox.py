"""The sandbox depth model: a small DPT on timm ViT blocks, trained on pinhole renders only.

It stands in for a real foundational depth model (MiDaS, Depth Anything), which no machine of
this project can download. Its layout is what the calibration-token core expects of a ViT:

- ``self.blocks`` is an ``nn.ModuleList`` of ``timm.models.vision_transformer.Block`` run as
  ``for blk in self.blocks: x = blk(x)`` on a ``(B, N, C)`` sequence (no class token, no masks);
- DPT features are read inside that loop from the outputs of the ``taps`` blocks, keeping only
  the first ``N`` tokens, so tokens appended by the core are dropped before reassembly;
- the output is relative inverse depth (``output_kind = "disparity"``) of shape ``(B, H, W)``
  for images ``(B, 3, H, W)`` in [0, 1] whose sides are multiples of ``patch_size``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn as nn
import torch.nn.functional as F

from tokenadapt._atomic import atomic_write
from tokenadapt._dataclass import strict_from_dict
from tokenadapt._version import __version__
from tokenadapt.backends.registry import BlockSpec

__all__ = ["CHECKPOINT_FORMAT", "SandboxConfig", "SandboxDepthModel", "default_weights_path", "load_sandbox_checkpoint",
           "load_sandbox_model", "sandbox_metadata", "save_sandbox_checkpoint", "save_sandbox_model"]


@dataclass(frozen=True)
class SandboxConfig:
    """Architecture of the sandbox model (saved as JSON in the weights file's metadata)."""

    img_size: int = 64  # side of the training images; position embeddings are stored for it
    patch_size: int = 8
    embed_dim: int = 192
    depth: int = 8  # number of transformer blocks
    num_heads: int = 3
    mlp_ratio: float = 4.0
    taps: tuple[int, ...] = (1, 3, 5, 7)  # blocks whose outputs feed the DPT decoder
    features: int = 64  # decoder width
    # "patch": one p x p convolution (ViT). "conv": log2(p) stacked 3x3 stride-2 convolutions (Xiao et al.
    # 2021, "Early convolutions help transformers see better"), whose stride-2 map also feeds the decoder's
    # finest stage, as DPT-Hybrid's ResNet stem does; a frozen encoder under tokens either way.
    # "hybrid": a convolutional encoder (two 3x3 conv + GroupNorm + ReLU per stage at strides 1, 2, 4, then
    # stride-2 convolutions down to p) whose stride-1, -2 and -4 maps feed the decoder stages of those
    # strides (DPT-Hybrid's ResNet stages, with U-Net skips down to full resolution); p must be 8 (or 16 with
    # decoder="unet" and a fourth, stride-8 stage).
    stem: str = "patch"
    stem_widths: tuple[int, ...] = (24, 48, 96)  # hybrid only: the stride-1, -2, -4 (and -8) stages' widths
    # hybrid with decoder="unet" only: the stride of the encoder's first stage. 2 leaves out the full-resolution
    # stage (stem_widths are then the stride-2, -4 ... stages'); the up path ends at stride 2 and its 1x1 head is
    # upsampled bilinearly to the image, as DPT's head upsamples its stride-2 map (the stride-16 model's two
    # full-resolution stages are 31% of its training FLOPs: benchmarks/train_precision.py).
    stem_stride: int = 1
    # "dpt": DPT's reassemble + fusion decoder. "unet" (stem="hybrid" only): the four taps, layer-normed and
    # concatenated, 1x1 to twice the last stage's width, then a U-Net up path (bilinear up, concatenate the
    # encoder's map of each stride p/2 ... 1, two conv + GroupNorm + ReLU) and a 1x1 head: TransUNet's layout,
    # ``tokenadapt_lab.probes.ConvUNetProbe`` with the ViT in place of its coarsest levels. With patch_size=16
    # (four stem widths) the ViT sees stride-16 tokens, as in DPT-Hybrid and TransUNet.
    decoder: str = "dpt"
    # False: no learned position embedding; the tokens know where they are only through the convolutional stem's
    # zero padding (stem "conv" or "hybrid"; a patch-projection ViT would not know at all, so it is refused).
    pos_embed: bool = True

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SandboxConfig:
        return strict_from_dict(cls, data, what="SandboxConfig options", tuples=("taps", "stem_widths"))


class _ResidualConv(nn.Module):
    """DPT's residual conv unit: ``x + conv(relu(conv(relu(x))))``."""

    def __init__(self, ch: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(ch, ch, 3, padding=1)
        self.conv2 = nn.Conv2d(ch, ch, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


class _Fusion(nn.Module):
    """DPT fusion block: merge the coarser path into a skip, refine, resample to ``size``."""

    def __init__(self, ch: int) -> None:
        super().__init__()
        self.skip = _ResidualConv(ch)
        self.refine = _ResidualConv(ch)
        self.out = nn.Conv2d(ch, ch, 1)

    def forward(self, coarse: torch.Tensor, skip: torch.Tensor | None, size: tuple[int, int]) -> torch.Tensor:
        x = coarse if skip is None else coarse + self.skip(skip)
        x = self.refine(x)
        return self.out(F.interpolate(x, size=size, mode="bilinear", align_corners=False))


class _ConvStem(nn.Module):
    """``log2(p)`` 3x3 stride-2 convolutions (widths doubling from 32 up to ``c / 2``), ReLU, then 1x1 to ``c``.

    Returns the patch map ``(B, c, H / p, W / p)`` and the first convolution's output (stride 2) for the decoder.
    """

    def __init__(self, c: int, p: int, **kw: Any) -> None:
        super().__init__()
        layers, ch = [], 3
        for i in range(p.bit_length() - 1):
            out = min(32 * 2**i, max(32, c // 2))
            layers.append(nn.Conv2d(ch, out, 3, stride=2, padding=1, **kw))
            ch = out
        self.convs = nn.ModuleList(layers)
        self.proj = nn.Conv2d(ch, c, 1, **kw)
        self.skip_channels = layers[0].out_channels

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        fine = x = F.relu(self.convs[0](x))
        for conv in self.convs[1:]:
            x = F.relu(conv(x))
        return self.proj(x), fine


class _Head(nn.Sequential):
    """The DPT head ``conv, upsample, conv, ReLU, 1x1``; with ``skip`` (the hybrid's full-resolution map, already
    projected to the third layer's width), added before the ReLU. One module called once, so a decoder adapter on
    the head sees every forward (a slice of it would bypass the adapter)."""

    def forward(self, x: torch.Tensor, skip: torch.Tensor | None = None) -> torch.Tensor:  # type: ignore[override]
        if skip is None:
            return super().forward(x)
        x = self[2](self[1](self[0](x)))
        return self[4](self[3](x + _resized(skip, x)))


def _conv_gn(cin: int, cout: int, stride: int = 1, **kw: Any) -> nn.Sequential:
    """3x3 convolution, GroupNorm (8 groups, or fewer for narrow maps), ReLU."""
    groups = max(g for g in (8, 4, 2, 1) if cout % g == 0)
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride=stride, padding=1, **kw), nn.GroupNorm(groups, cout, **kw),
                         nn.ReLU())


class _HybridStem(nn.Module):
    """Convolutional encoder: one stage per width at strides s, 2s, 4s ... (``s = first_stride``; two ``_conv_gn``
    each, the first strided), a stride-2 ``_conv_gn`` to the tokens' stride ``p = s * 2 ** len(widths)``, then 1x1
    to ``c``.

    Returns the patch map ``(B, c, H / p, W / p)`` and the stages' maps, finest first, for the decoder.
    """

    def __init__(self, c: int, widths: tuple[int, ...], first_stride: int = 1, **kw: Any) -> None:
        super().__init__()
        stages, ch = [], 3
        for i, w in enumerate(widths):
            stages.append(nn.Sequential(_conv_gn(ch, w, first_stride if i == 0 else 2, **kw), _conv_gn(w, w, **kw)))
            ch = w
        self.stages = nn.ModuleList(stages)
        self.down = _conv_gn(ch, 2 * ch, 2, **kw)
        self.proj = nn.Conv2d(2 * ch, c, 1, **kw)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        skips = []
        for stage in self.stages:
            x = stage(x)
            skips.append(x)
        return self.proj(self.down(x)), skips


class SandboxDepthModel(nn.Module):
    """ViT encoder (patch ``p``) + DPT decoder; taps reassembled at strides ``p/2, p, 2p, 4p`` (or, with
    ``decoder="unet"``, the hybrid encoder's U-Net up path: ``SandboxConfig.decoder``).

    Args:
        config: the architecture; defaults give about 4 M parameters.

    >>> model = SandboxDepthModel(SandboxConfig(depth=2, taps=(0, 1, 1, 1), embed_dim=48, num_heads=2))
    >>> model(torch.rand(1, 3, 64, 80)).shape
    torch.Size([1, 64, 80])
    """

    output_kind = "disparity"
    num_prefix_tokens = 0

    def __init__(self, config: SandboxConfig | None = None, device=None, dtype=None) -> None:
        super().__init__()
        from timm.models.vision_transformer import Block

        cfg = config or SandboxConfig()
        if len(cfg.taps) != 4 or not all(0 <= t < cfg.depth for t in cfg.taps):
            raise ValueError(f"taps={cfg.taps} must be 4 block indices in [0, {cfg.depth}) for a {cfg.depth}-block model")
        if cfg.img_size % cfg.patch_size:
            raise ValueError(f"img_size={cfg.img_size} is not a multiple of patch_size={cfg.patch_size}")
        if cfg.stem not in ("patch", "conv", "hybrid"):
            raise ValueError(f"stem={cfg.stem!r}; use 'patch' (a ViT's patch projection), 'conv' (a convolutional "
                             "stem) or 'hybrid' (a convolutional encoder with skips to the decoder)")
        if cfg.stem == "hybrid" and cfg.decoder != "unet" and (cfg.patch_size != 8 or len(cfg.stem_widths) != 3
                                                               or min(cfg.stem_widths) < 1):
            raise ValueError(f"stem='hybrid' with patch_size={cfg.patch_size} and stem_widths={cfg.stem_widths}: its "
                             "encoder has stages at strides 1, 2 and 4 before the stride-8 tokens, so use patch_size=8 "
                             "and three positive widths (e.g. (24, 48, 96)); decoder='unet' also takes patch_size=16")
        if cfg.stem_stride not in (1, 2) or (cfg.stem_stride == 2 and (cfg.stem, cfg.decoder) != ("hybrid", "unet")):
            raise ValueError(f"stem_stride={cfg.stem_stride} with stem={cfg.stem!r}, decoder={cfg.decoder!r}; use 1, or 2 "
                             "with stem='hybrid' and decoder='unet' (whose up path then ends at stride 2)")
        if cfg.stem == "hybrid" and cfg.decoder == "unet" and (
                cfg.patch_size not in (8, 16) or cfg.stem_stride * 2 ** len(cfg.stem_widths) != cfg.patch_size
                or min(cfg.stem_widths) < 1):
            first = cfg.stem_stride
            n8, n16 = ("three", "four") if first == 1 else ("two", "three")
            raise ValueError(f"stem='hybrid', decoder='unet' with patch_size={cfg.patch_size}, stem_stride={first} and "
                             f"stem_widths={cfg.stem_widths}: the encoder has one stage per stride {first}, {2 * first}, "
                             f"... p/2 before the stride-p tokens, so use patch_size=8 with {n8} positive widths or 16 "
                             f"with {n16} (e.g. {(24, 48, 96, 96)[first - 1:]})")
        if cfg.decoder not in ("dpt", "unet") or (cfg.decoder == "unet" and cfg.stem != "hybrid"):
            raise ValueError(f"decoder={cfg.decoder!r} with stem={cfg.stem!r}; use decoder='dpt' (any stem), or "
                             "decoder='unet' with stem='hybrid' (its up path concatenates the hybrid encoder's maps)")
        if not cfg.pos_embed and cfg.stem == "patch":
            raise ValueError("pos_embed=False with stem='patch': patch projections carry no position, so the ViT "
                             "could not tell where a patch is; use stem='conv' or 'hybrid', or keep pos_embed=True")
        if cfg.stem == "conv" and (cfg.patch_size < 2 or cfg.patch_size & (cfg.patch_size - 1)):
            raise ValueError(f"patch_size={cfg.patch_size} with stem='conv': the stem halves the image log2(p) times, "
                             "so p must be a power of two >= 2 (e.g. 8)")
        self.config = cfg
        self.patch_size, self.embed_dim = cfg.patch_size, cfg.embed_dim
        kw = {"device": device, "dtype": dtype}
        c, f = cfg.embed_dim, cfg.features
        grid = cfg.img_size // cfg.patch_size
        if cfg.stem == "patch":
            self.patch_embed = nn.Conv2d(3, c, cfg.patch_size, stride=cfg.patch_size, **kw)
        elif cfg.stem == "conv":
            self.patch_embed = _ConvStem(c, cfg.patch_size, **kw)
            self.stem_skip = nn.Conv2d(self.patch_embed.skip_channels, f, 3, padding=1, **kw)
        else:
            self.patch_embed = _HybridStem(c, cfg.stem_widths, cfg.stem_stride, **kw)
        if cfg.stem == "hybrid" and cfg.decoder == "dpt":
            w1, w2, w4 = cfg.stem_widths
            # stride 4 joins the finest tap, stride 2 the fused map, stride 1 the head's full-resolution stage
            self.hybrid_skips = nn.ModuleList([nn.Conv2d(w4, f, 3, padding=1, **kw), nn.Conv2d(w2, f, 3, padding=1, **kw),
                                               nn.Conv2d(w1, 32, 3, padding=1, **kw)])
        if cfg.pos_embed:
            self.pos_embed = nn.Parameter(torch.randn(1, grid * grid, c, **kw) * 0.02)
        else:
            self.register_parameter("pos_embed", None)
        self.blocks = nn.ModuleList(
            [Block(c, cfg.num_heads, cfg.mlp_ratio, qkv_bias=True, **kw) for _ in range(cfg.depth)]
        )
        self.tap_norms = nn.ModuleList([nn.LayerNorm(c, **kw) for _ in range(4)])
        self.register_buffer("mean", torch.tensor([0.5, 0.5, 0.5]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor([0.25, 0.25, 0.25]).view(1, 3, 1, 1), persistent=False)
        if cfg.decoder == "unet":
            self._build_unet_decoder(cfg, **kw)
            return
        widths = (f // 2, f, f * 2, f * 2)
        self.reassemble = nn.ModuleList(
            [
                nn.Sequential(nn.Conv2d(c, widths[0], 1, **kw), nn.ConvTranspose2d(widths[0], widths[0], 2, stride=2, **kw)),
                nn.Conv2d(c, widths[1], 1, **kw),
                nn.Sequential(nn.Conv2d(c, widths[2], 1, **kw), nn.Conv2d(widths[2], widths[2], 3, stride=2, padding=1, **kw)),
                nn.Sequential(nn.Conv2d(c, widths[3], 1, **kw), nn.Conv2d(widths[3], widths[3], 3, stride=4, padding=1, **kw)),
            ]
        )
        self.project = nn.ModuleList([nn.Conv2d(w, f, 3, padding=1, bias=False, **kw) for w in widths])
        self.fusion = nn.ModuleList([_Fusion(f) for _ in range(4)])
        self.head = _Head(
            nn.Conv2d(f, f // 2, 3, padding=1, **kw),
            nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False),
            nn.Conv2d(f // 2, 32, 3, padding=1, **kw),
            nn.ReLU(),
            nn.Conv2d(32, 1, 1, **kw),
        )

    def _build_unet_decoder(self, cfg: SandboxConfig, **kw: Any) -> None:
        width = 2 * cfg.stem_widths[-1]  # the hybrid encoder's width at the tokens' stride
        self.bottleneck = nn.Conv2d(4 * cfg.embed_dim, width, 1, **kw)
        ups, ch = [], width
        for w in reversed(cfg.stem_widths):
            ups.append(nn.Sequential(_conv_gn(ch + w, w, **kw), _conv_gn(w, w, **kw)))
            ch = w
        self.ups = nn.ModuleList(ups)
        self.head = nn.Conv2d(cfg.stem_widths[0], 1, 1, **kw)

    def decoder_stages(self) -> list[nn.Module]:
        """The decoder's stages in order, for a decoder adapter (``add_calibration_tokens(decoder=...)``): DPT's
        fusion blocks and head, or the U-Net decoder's bottleneck, up stages and head."""
        if self.config.decoder == "unet":
            return [self.bottleneck, *self.ups, self.head]
        return [*self.fusion, self.head]

    def calibration_token_blocks(self) -> BlockSpec:
        """Where calibration tokens go (the core asks models that define this before any backend)."""
        return BlockSpec(tuple(self.blocks), self.embed_dim, "sandbox")

    def _pos_embed(self, gh: int, gw: int) -> torch.Tensor:
        """Position embeddings ``(1, gh * gw, C)``, bicubically resized from the training grid."""
        grid = self.config.img_size // self.patch_size
        if (gh, gw) == (grid, grid):
            return self.pos_embed
        pos = self.pos_embed.reshape(1, grid, grid, -1).permute(0, 3, 1, 2)
        pos = F.interpolate(pos, size=(gh, gw), mode="bicubic", align_corners=False)
        return pos.permute(0, 2, 3, 1).reshape(1, gh * gw, -1)

    def _embed(self, images: torch.Tensor) -> tuple[torch.Tensor, Any]:
        if self.config.stem == "patch":
            return self.patch_embed(images), None
        return self.patch_embed(images)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """Relative disparity ``(B, H, W)`` (non-negative) of images ``(B, 3, H, W)`` in [0, 1]."""
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"images must have shape (B, 3, H, W), got {tuple(images.shape)}")
        b, _, h, w = images.shape
        p = self.patch_size
        if h % p or w % p:
            raise ValueError(f"image size {h}x{w} is not a multiple of patch_size={p}; crop or resize it")
        gh, gw = h // p, w // p
        x, fine = self._embed((images - self.mean) / self.std)  # (B, C, gh, gw); stem maps (conv, hybrid) or None
        x = x.flatten(2).transpose(1, 2)  # (B, N, C)
        if self.pos_embed is not None:
            x = x + self._pos_embed(gh, gw)
        n = x.shape[1]
        taps = []
        for i, blk in enumerate(self.blocks):
            x = blk(x)
            if i in self.config.taps:
                # Only the first n tokens are patches; anything appended after them is dropped.
                taps.extend([x[:, :n]] * self.config.taps.count(i))
        if self.config.decoder == "unet":
            y = self.bottleneck(torch.cat([norm(tok).transpose(1, 2).reshape(b, -1, gh, gw)
                                           for tok, norm in zip(taps, self.tap_norms)], 1))
            for up, skip in zip(self.ups, reversed(fine)):  # strides p/2, ..., 2s, s (s: stem_stride)
                y = up(torch.cat([_resized(y, skip), skip], 1))
            y = self.head(y)  # (B, 1, stride s)
            if self.config.stem_stride != 1:
                y = F.interpolate(y, size=(h, w), mode="bilinear", align_corners=False)
            return F.softplus(y[:, 0])
        maps = []
        for k, (tok, norm) in enumerate(zip(taps, self.tap_norms)):
            spatial = norm(tok).transpose(1, 2).reshape(b, -1, gh, gw)  # (B, C, gh, gw)
            maps.append(self.project[k](self.reassemble[k](spatial)))
        hybrid = self.config.stem == "hybrid"
        if hybrid:
            maps[0] = maps[0] + _resized(self.hybrid_skips[0](fine[2]), maps[0])
        sizes = [m.shape[-2:] for m in maps] + [(2 * maps[0].shape[-2], 2 * maps[0].shape[-1])]
        y = self.fusion[3](maps[3], None, sizes[2])
        for k in (2, 1, 0):
            y = self.fusion[k](y, maps[k], sizes[k - 1] if k > 0 else sizes[4])
        if hybrid:
            y = y + _resized(self.hybrid_skips[1](fine[1]), y)
            y = self.head(y, self.hybrid_skips[2](fine[0]))  # (B, 1, stride 1)
        else:
            if fine is not None:
                y = y + _resized(self.stem_skip(fine), y)
            y = self.head(y)  # (B, 1, 4 * stride-2 size)
        y = F.interpolate(y, size=(h, w), mode="bilinear", align_corners=False)
        return F.softplus(y[:, 0])


def _resized(x: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """``x`` bilinearly resized to ``like``'s spatial size (unchanged when it already matches)."""
    if x.shape[-2:] == like.shape[-2:]:
        return x
    return F.interpolate(x, size=like.shape[-2:], mode="bilinear", align_corners=False)


def default_weights_path() -> Path:
    """Where the package keeps the sandbox weights: ``tokenadapt/synthetic/weights/sandbox.safetensors``."""
    return Path(__file__).resolve().parent / "weights" / "sandbox.safetensors"


def save_sandbox_model(model: SandboxDepthModel, path: str | Path, extra: dict[str, Any] | None = None) -> Path:
    """Write ``model`` to a safetensors file atomically, config JSON in the metadata.

    Floating-point tensors are stored as float16 (half the size, under the 15 MB the repository
    allows); ``load_sandbox_model`` casts them back to float32.

    Args:
        model: the model to save.
        path: destination; written to a temporary file beside it, then moved into place.
        extra: JSON-serialisable facts to record beside the config (training recipe, metrics).
    """
    from safetensors.torch import save

    meta = {
        "config": json.dumps(model.config.to_dict()),
        "format": "tokenadapt.sandbox",
        "tokenadapt_version": __version__,
        "extra": json.dumps(extra or {}),
    }
    state = {
        k: (v.half() if v.is_floating_point() else v).detach().contiguous().cpu() for k, v in model.state_dict().items()
    }
    blob = save(state, metadata=meta)
    return atomic_write(path, lambda f: f.write(blob), mkdir=True)


@contextlib.contextmanager
def _readable(path: str | Path, what: str) -> Iterator[None]:
    """Turn safetensors' own error on a truncated or foreign file into a ValueError naming it and ``what`` it should
    have been."""
    from safetensors import SafetensorError

    try:
        yield
    except SafetensorError as err:
        raise ValueError(f"{path} is not a readable safetensors file ({err}); expected a {what} "
                         "written by tokenadapt (truncated by an interrupted copy? write it again)") from err


def load_sandbox_model(path: str | Path | None = None, device=None) -> SandboxDepthModel:
    """The trained sandbox model in eval mode, from ``path`` or the shipped weights.

    Args:
        path: a file written by ``save_sandbox_model``; ``None`` means ``default_weights_path()``.
        device: where to put the model.

    Raises:
        FileNotFoundError: if there is no weights file; the message says how to make one.
        ValueError: the file is not a sandbox model (truncated, or another kind of file).
    """
    path = Path(path) if path is not None else default_weights_path()
    from safetensors.torch import load_file

    model = SandboxDepthModel(SandboxConfig.from_dict(json.loads(_model_metadata(path)["config"])))
    with _readable(path, "sandbox model"):
        stored = load_file(str(path))
    state = {k: v.float() if v.is_floating_point() else v for k, v in stored.items()}
    model.load_state_dict(state)
    return model.to(device).eval()


def sandbox_metadata(path: str | Path | None = None) -> dict[str, Any]:
    """The facts a sandbox weights file records beside its config (``save_sandbox_model``'s ``extra``: the
    training recipe, final loss, held-out scores, ...), without loading its tensors; ``{}`` when it records none.

    Args:
        path: a file written by ``save_sandbox_model``; ``None`` means ``default_weights_path()``.

    Raises:
        FileNotFoundError, ValueError: as ``load_sandbox_model``.
    """
    path = Path(path) if path is not None else default_weights_path()
    extra = json.loads(_model_metadata(path).get("extra", "{}"))
    if not isinstance(extra, dict):
        raise ValueError(f"{path} records extra={extra!r}; expected a JSON object (a file save_sandbox_model wrote)")
    return extra


def _model_metadata(path: Path) -> dict[str, str]:
    """``path``'s safetensors metadata, checked to be a sandbox model's."""
    if not path.is_file():
        raise FileNotFoundError(
            f"no sandbox weights at {path}; train them with `python scripts/train_sandbox.py` "
            "or pass the path of a trained file"
        )
    from safetensors import safe_open

    with _readable(path, "sandbox model"), safe_open(str(path), framework="pt") as fh:
        meta = fh.metadata() or {}
    if meta.get("format") != "tokenadapt.sandbox" or "config" not in meta:
        raise ValueError(f"{path} is not a tokenadapt sandbox model (metadata {sorted(meta)}); expected 'format' and 'config'")
    return meta


CHECKPOINT_FORMAT = "tokenadapt.sandbox-checkpoint"


def save_sandbox_checkpoint(path: str | Path, model: nn.Module, optimizer: dict[str, Any], generator: torch.Tensor,
                            meta: dict[str, str]) -> Path:
    """Write a training checkpoint atomically: ``model``'s weights in full precision, an optimiser's
    ``state_dict()`` (tensors per parameter index; its ``param_groups`` as JSON), a ``torch.Generator`` state and
    string ``meta`` (safetensors, no pickle). ``load_sandbox_checkpoint`` reads it back; it is not a model file."""
    from safetensors.torch import save

    tensors = {f"model.{k}": (v.detach().float() if v.is_floating_point() else v.detach()).contiguous().cpu()
               for k, v in model.state_dict().items()}
    for index, entry in optimizer["state"].items():
        for key, value in entry.items():
            tensors[f"optimizer.{index}.{key}"] = value.detach().contiguous().cpu()
    tensors["generator"] = generator.contiguous()
    header = {**meta, "format": CHECKPOINT_FORMAT, "param_groups": json.dumps(optimizer["param_groups"])}
    blob = save(tensors, metadata=header)
    return atomic_write(path, lambda f: f.write(blob), mkdir=True)


def load_sandbox_checkpoint(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, Any], torch.Tensor, dict[str, str]]:
    """``(model state dict, optimiser state dict, generator state, meta)`` of a ``save_sandbox_checkpoint`` file.

    Raises:
        ValueError: the file is not such a checkpoint (a model file, say), or not a readable safetensors file.
    """
    from safetensors import safe_open
    from safetensors.torch import load_file

    with _readable(path, "sandbox training checkpoint"), safe_open(str(path), framework="pt") as fh:
        meta = fh.metadata() or {}
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not a sandbox training checkpoint (format {meta.get('format')!r}, expected "
                         f"{CHECKPOINT_FORMAT!r}); train_sandbox(snapshot_every=...) writes them")
    with _readable(path, "sandbox training checkpoint"):
        tensors = load_file(str(path))
    model = {k.removeprefix("model."): v for k, v in tensors.items() if k.startswith("model.")}
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, value in tensors.items():
        if key.startswith("optimizer."):
            _, index, name = key.split(".", 2)
            state.setdefault(int(index), {})[name] = value
    optimizer = {"state": state, "param_groups": json.loads(meta["param_groups"])}
    return model, optimizer, tensors["generator"], meta
