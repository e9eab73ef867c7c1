"""Every model family the backends know, as tiny random models built from configs (no downloads).

`CASES` are the families that take tokens, `REFUSALS` those refused with a
reason; `test_families.py` runs one test body per property over them, and
`scripts/support_table.py` prints docs/SUPPORT.md from the same lists.

`Case.run(model, images)` calls the model as a user would; `features(out)`
flattens what it returns (final output, hidden states, feature maps) so one
test body can compare any family.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

Build = Callable[[], nn.Module]


def hf_checkpointing(model: nn.Module, **kwargs: Any) -> None:
    """Turn on a Hugging Face model's activation checkpointing under the name its transformers has.

    transformers 5 renamed ``gradient_checkpointing_enable`` (deprecated, to go in v6) to
    ``activation_checkpointing_enable``; the extra ``hf`` allows both (transformers>=4.40).
    """
    if hasattr(model, "activation_checkpointing_enable"):
        model.activation_checkpointing_enable(activation_checkpointing_kwargs=kwargs or None)
    else:
        model.gradient_checkpointing_enable(gradient_checkpointing_kwargs=kwargs or None)


def _timm_run(model: nn.Module, images: torch.Tensor, attentions: bool = False) -> Any:
    return model(images), model.forward_intermediates(images, intermediates_only=True)


def _hf_run(model: nn.Module, images: torch.Tensor, attentions: bool = False, **kw: Any) -> Any:
    flags = {"output_attentions": True} if attentions else {}
    if "Backbone" not in type(model).__name__:
        flags["output_hidden_states"] = True
    return model(pixel_values=images, **flags, **kw)


def _hf_run_interpolate(model: nn.Module, images: torch.Tensor, attentions: bool = False) -> Any:
    return _hf_run(model, images, attentions, interpolate_pos_encoding=True)


def _mae_run(model: nn.Module, images: torch.Tensor, attentions: bool = False) -> Any:
    # Noise from each sample's own pixels: the same sample gets the same patch order alone or in a batch.
    patches = (images.shape[-1] // 8) ** 2
    noise = images[:, 0].flatten(1)[:, :patches]
    return _hf_run(model, images, attentions, noise=noise, interpolate_pos_encoding=True)


def siglip2_inputs(images: torch.Tensor, patch: int = 8, pad: int = 4) -> dict[str, torch.Tensor]:
    """Patchified pixels ``(B, P+pad, 3·p·p)``, the padding mask ``(B, P+pad)`` and the grid ``(B, 2)``."""
    b, c, h, w = images.shape
    grid = images.unfold(2, patch, patch).unfold(3, patch, patch)  # (B, C, h/p, w/p, p, p)
    pixels = grid.permute(0, 2, 3, 4, 5, 1).reshape(b, (h // patch) * (w // patch), patch * patch * c)
    pixels = torch.cat([pixels, torch.rand(b, pad, pixels.shape[-1], generator=torch.Generator().manual_seed(7))], dim=1)
    mask = torch.ones(b, pixels.shape[1], dtype=torch.long)
    mask[:, -pad:] = 0
    shapes = torch.tensor([[h // patch, w // patch]] * b)
    return {"pixel_values": pixels, "pixel_attention_mask": mask, "spatial_shapes": shapes}


def _siglip2_run(model: nn.Module, images: torch.Tensor, attentions: bool = False) -> Any:
    flags = {"output_attentions": True} if attentions else {}
    return model(**siglip2_inputs(images), output_hidden_states=True, **flags)


@dataclass(frozen=True)
class Case:
    """A family that takes tokens.

    Attributes:
        name: test id.
        library: ``timm`` or ``transformers``.
        classes: what a user passes (support table).
        size: square input size.
        dynamic: another input size the model runs at (interpolated position
            embeddings, rotary tables or native variable sizes), or None.
        mixed: None when mixed-camera batches work; else a fragment of the refusal.
        note: what the support table says besides "supported".
    """

    name: str
    library: str
    classes: str
    build: Build
    size: int
    num_blocks: int
    dim: int
    run: Callable[..., Any] = _hf_run
    dynamic: int | None = None
    mixed: str | None = None
    note: str = ""
    mixed_error: type[Exception] = NotImplementedError
    maps: bool = True

    @property
    def attentions(self) -> bool:
        """Returns one attention map per block with ``output_attentions=True`` (transformers models with
        one encoder, eager attention)."""
        return self.library == "transformers" and self.maps

    def make(self, seed: int = 0, batch: int = 2, size: int | None = None) -> tuple[nn.Module, torch.Tensor]:
        torch.manual_seed(seed)
        model = self.build().eval()
        side = size or self.size
        images = torch.rand(batch, 3, side, side, generator=torch.Generator().manual_seed(seed + 1))
        return model, images


@dataclass(frozen=True)
class Refusal:
    """A family refused with a reason; `match` is a regex of the error, `instead` what to use."""

    name: str
    library: str
    classes: str
    build: Build
    match: str
    reason: str
    instead: str


def features(out: Any) -> list[torch.Tensor]:
    """Every tensor a model call exposes: final output plus intermediate features."""
    if isinstance(out, tuple) and len(out) == 2 and isinstance(out[1], list):  # timm (final, intermediates)
        return [out[0], *out[1]]
    found = []
    for key in ("predicted_depth", "last_hidden_state", "pooler_output", "feature_maps", "hidden_states"):
        value = getattr(out, key, None)
        if value is not None:
            found.extend([value] if isinstance(value, torch.Tensor) else list(value))
    return found


# --------------------------------------------------------------------- timm
def _timm(name: str, **kw: Any) -> Build:
    def build() -> nn.Module:
        import timm

        return timm.create_model(name, pretrained=False, **kw)

    return build


_TINY = {"depth": 3, "embed_dim": 48, "num_heads": 2}
_DYN = {"dynamic_img_size": True}


def _timm_relpos(name: str, **kw: Any) -> Build:
    """timm zero-initialises relative-position tables; random ones make the bias matter."""

    def build() -> nn.Module:
        model = _timm(name, **kw)()
        with torch.no_grad():
            for key, param in model.named_parameters():
                if "relative_position_bias_table" in key or "rel_pos" in key:
                    param.normal_(0.0, 0.5)
        return model

    return build


# ------------------------------------------------------------- transformers
def _cfg(cls_name: str, **kw: Any) -> Any:
    import transformers

    base = {"hidden_size": 32, "num_hidden_layers": 3, "num_attention_heads": 2, "intermediate_size": 64, "image_size": 32, "patch_size": 8}
    base.update(kw)
    return getattr(transformers, cls_name)(**base)


def _hf(model_cls: str, config: Callable[[], Any], random_bias: bool = False) -> Build:
    def build() -> nn.Module:
        import transformers

        model = getattr(transformers, model_cls)(config())
        if random_bias:  # transformers zero-initialises the BEiT bias tables
            with torch.no_grad():
                for key, param in model.named_parameters():
                    if "relative_position_bias_table" in key:
                        param.normal_(0.0, 0.5)
        return model

    return build


def _dinov2_config(**kw: Any) -> Any:
    base = {"hidden_size": 32, "num_hidden_layers": 4, "num_attention_heads": 2, "mlp_ratio": 2, "image_size": 28, "patch_size": 7}
    base.update(kw)
    from transformers import Dinov2Config

    return Dinov2Config(**base)


_STAGES = ["stage1", "stage2", "stage3", "stage4"]
_DPT_HEAD = {"neck_hidden_sizes": [8, 16, 32, 32], "fusion_hidden_size": 16, "reassemble_factors": [4, 2, 1, 0.5]}


def _dpt_vit() -> Any:
    return _cfg("DPTConfig", num_hidden_layers=4, backbone_out_indices=[0, 1, 2, 3], **_DPT_HEAD)


def _dpt_hybrid() -> Any:
    from transformers import BitConfig

    bit = BitConfig(global_padding="same", layer_type="bottleneck", depths=[1, 1, 1], hidden_sizes=[16, 32, 64], embedding_size=8, num_groups=4, out_features=["stage1", "stage2", "stage3"], embedding_dynamic_padding=True)
    return _cfg(
        "DPTConfig", is_hybrid=True, backbone_config=bit, num_hidden_layers=4, image_size=64, patch_size=16, backbone_out_indices=[0, 1, 2, 3],
        neck_hidden_sizes=[16, 32, 32, 32], fusion_hidden_size=16, reassemble_factors=[1, 1, 1, 0.5], backbone_featmap_shape=[1, 64, 4, 4],
    )


def _dpt_dinov2() -> Any:
    from transformers import DPTConfig

    backbone = _dinov2_config(out_features=_STAGES, reshape_hidden_states=False, apply_layernorm=True)
    return DPTConfig(backbone_config=backbone, hidden_size=32, head_in_index=-1, use_batch_norm_in_fusion_residual=False, **_DPT_HEAD)


def _depth_anything() -> Any:
    from transformers import DepthAnythingConfig

    backbone = _dinov2_config(out_features=_STAGES, reshape_hidden_states=False, apply_layernorm=True)
    return DepthAnythingConfig(backbone_config=backbone, neck_hidden_sizes=[8, 16, 32, 32], fusion_hidden_size=16, reassemble_hidden_size=32, patch_size=7, head_hidden_size=8)


def _beit(cls_name: str = "BeitConfig", **kw: Any) -> Callable[[], Any]:
    return lambda: _cfg(cls_name, attn_implementation="eager", **kw)


def _beit_backbone() -> Any:
    return _cfg("BeitConfig", num_hidden_layers=4, use_relative_position_bias=True, out_features=_STAGES, reshape_hidden_states=False)


def _dpt_beit() -> Any:
    from transformers import DPTConfig

    return DPTConfig(backbone_config=_beit_backbone(), hidden_size=32, head_in_index=-1, **_DPT_HEAD)


def _zoedepth_beit() -> Any:
    from transformers import ZoeDepthConfig

    bins = [{"n_bins": 8, "min_depth": 0.001, "max_depth": 10.0, "name": "nyu"}]
    return ZoeDepthConfig(  # initializer_range=0.2: at the default the tiny metric head is constant
        backbone_config=_beit_backbone(), backbone_hidden_size=32, initializer_range=0.2, bottleneck_features=16, num_attractors=[4, 4, 4, 4],
        bin_embedding_dim=16, num_relative_features=8, patch_size=[16, 16], bin_configurations=bins, **_DPT_HEAD,
    )


def _dinov3(**kw: Any) -> Callable[[], Any]:
    return lambda: _cfg("DINOv3ViTConfig", num_register_tokens=2, attn_implementation="eager", **kw)


_EAGER = {"attn_implementation": "eager"}
_HF = "transformers"
_MIXED_TUPLE = "return a tensor"
_MIXED_MASK = "cannot be split by camera"

CASES = [
    Case("timm-vit", "timm", "VisionTransformer (ViT)", _timm("vit_tiny_patch16_224", img_size=32, **_TINY, **_DYN), 32, 3, 48, _timm_run, dynamic=48),
    Case("timm-deit-distilled", "timm", "VisionTransformerDistilled", _timm("deit_tiny_distilled_patch16_224", img_size=32, **_TINY), 32, 3, 48, _timm_run),
    Case("timm-dinov2", "timm", "VisionTransformer (DINOv2)", _timm("vit_small_patch14_dinov2", img_size=28, **_TINY, **_DYN), 28, 3, 48, _timm_run, dynamic=42),
    Case("timm-dinov2-reg", "timm", "VisionTransformer (DINOv2 + registers)", _timm("vit_small_patch14_reg4_dinov2", img_size=28, **_TINY), 28, 3, 48, _timm_run),
    Case("timm-siglip", "timm", "VisionTransformer (SigLIP)", _timm("vit_base_patch16_siglip_224", img_size=32, **_TINY), 32, 3, 48, _timm_run),
    Case("timm-eva02", "timm", "Eva (EVA-02)", _timm("eva02_tiny_patch14_224", img_size=28, **_TINY, **_DYN), 28, 3, 48, _timm_run, dynamic=42, note="rotary table: identity rotation for the tokens"),
    Case("timm-beit", "timm", "Beit (per-block relative-position bias)", _timm_relpos("beit_base_patch16_224", img_size=32, **_TINY), 32, 3, 48, _timm_run, note="bias: zero rows/columns for the tokens"),
    Case("timm-beit-shared", "timm", "Beit (shared relative-position bias)", _timm_relpos("beit_base_patch16_224", img_size=32, use_rel_pos_bias=False, use_shared_rel_pos_bias=True, **_TINY), 32, 3, 48, _timm_run),
    Case("timm-relpos", "timm", "VisionTransformerRelPos (per-block bias)", _timm_relpos("vit_relpos_base_patch16_224", img_size=32, **_TINY), 32, 3, 48, _timm_run),
    Case("timm-relpos-cls", "timm", "VisionTransformerRelPos (class token, MLP bias)", _timm_relpos("vit_relpos_base_patch16_clsgap_224", img_size=32, **_TINY), 32, 3, 48, _timm_run),
    Case("timm-relpos-shared", "timm", "VisionTransformerRelPos (shared bias)", _timm_relpos("vit_relpos_base_patch16_rpn_224", img_size=32, shared_rel_pos=True, **_TINY), 32, 3, 48, _timm_run),
    Case("hf-vit", _HF, "ViTModel", _hf("ViTModel", lambda: _cfg("ViTConfig", **_EAGER)), 32, 3, 32, _hf_run_interpolate, dynamic=48),
    Case("hf-deit", _HF, "DeiTModel", _hf("DeiTModel", lambda: _cfg("DeiTConfig", **_EAGER)), 32, 3, 32, _hf_run_interpolate, dynamic=48),
    Case("hf-vit-mae", _HF, "ViTMAEModel (mask_ratio=0)", _hf("ViTMAEModel", lambda: _cfg("ViTMAEConfig", mask_ratio=0.0, **_EAGER)), 32, 3, 32, _mae_run, dynamic=48, note="pass noise=arange to keep the patch order"),
    Case("hf-vit-mae-masked", _HF, "ViTMAEModel (mask_ratio>0)", _hf("ViTMAEModel", lambda: _cfg("ViTMAEConfig", mask_ratio=0.5, **_EAGER)), 32, 3, 32, _mae_run, note="tokens follow the kept patches; a random subset per forward"),
    Case("hf-clip", _HF, "CLIPVisionModel", _hf("CLIPVisionModel", lambda: _cfg("CLIPVisionConfig", **_EAGER)), 32, 3, 32, _hf_run_interpolate, dynamic=48),
    Case("hf-siglip", _HF, "SiglipVisionModel", _hf("SiglipVisionModel", lambda: _cfg("SiglipVisionConfig", **_EAGER)), 32, 3, 32, _hf_run_interpolate, dynamic=48),
    Case("hf-siglip2", _HF, "Siglip2VisionModel", _hf("Siglip2VisionModel", lambda: _cfg("Siglip2VisionConfig", num_patches=16, image_size=None, **_EAGER)), 32, 3, 32, _siglip2_run, dynamic=24, mixed=_MIXED_MASK, note="padding mask extended; mixed-camera batches refused"),
    Case("hf-dinov2", _HF, "Dinov2Model", _hf("Dinov2Model", lambda: _dinov2_config(**_EAGER)), 28, 4, 32, dynamic=42),
    Case("hf-dinov2-backbone", _HF, "Dinov2Backbone", _hf("Dinov2Backbone", lambda: _dinov2_config(out_features=["stage2", "stage4"])), 28, 4, 32, dynamic=42),
    Case("hf-dinov2-registers", _HF, "Dinov2WithRegistersModel", _hf("Dinov2WithRegistersModel", lambda: _dinov2_config(num_hidden_layers=3, num_register_tokens=2, **_EAGER)), 28, 3, 32, dynamic=42),
    Case("hf-dinov3", _HF, "DINOv3ViTModel", _hf("DINOv3ViTModel", _dinov3()), 32, 3, 32, dynamic=48, note="rotary table: identity rotation for the tokens"),
    Case("hf-dinov3-backbone", _HF, "DINOv3ViTBackbone", _hf("DINOv3ViTBackbone", _dinov3(out_features=["stage1", "stage3"])), 32, 3, 32, dynamic=48),
    Case("hf-beit", _HF, "BeitModel (absolute positions)", _hf("BeitModel", _beit(use_absolute_position_embeddings=True)), 32, 3, 32, _hf_run_interpolate, dynamic=48),
    Case("hf-beit-relpos", _HF, "BeitModel (per-layer relative-position bias)", _hf("BeitModel", _beit(use_relative_position_bias=True), True), 32, 3, 32, _hf_run_interpolate, dynamic=48, note="bias: zero rows/columns for the tokens"),
    Case("hf-beit-shared", _HF, "BeitModel (shared relative-position bias)", _hf("BeitModel", _beit(use_shared_relative_position_bias=True), True), 32, 3, 32, _hf_run_interpolate, dynamic=48),
    Case("hf-data2vec", _HF, "Data2VecVisionModel (per-layer bias)", _hf("Data2VecVisionModel", _beit("Data2VecVisionConfig", use_relative_position_bias=True), True), 32, 3, 32, _hf_run_interpolate, dynamic=48, mixed=_MIXED_TUPLE, note="layers return tuples: mixed-camera batches refused"),
    Case("hf-data2vec-shared", _HF, "Data2VecVisionModel (shared bias)", _hf("Data2VecVisionModel", _beit("Data2VecVisionConfig", use_shared_relative_position_bias=True), True), 32, 3, 32, _hf_run_interpolate, dynamic=48, mixed=_MIXED_TUPLE),
    Case("hf-dpt-vit", _HF, "DPTForDepthEstimation (ViT)", _hf("DPTForDepthEstimation", _dpt_vit), 32, 4, 32, dynamic=48),
    Case("hf-dpt-hybrid", _HF, "DPTForDepthEstimation (hybrid ViT)", _hf("DPTForDepthEstimation", _dpt_hybrid), 64, 4, 32),
    Case("hf-dpt-dinov2", _HF, "DPTForDepthEstimation (DINOv2 backbone)", _hf("DPTForDepthEstimation", _dpt_dinov2), 28, 4, 32, dynamic=42),
    Case("hf-dpt-beit", _HF, "DPTForDepthEstimation (BEiT backbone)", _hf("DPTForDepthEstimation", _dpt_beit, True), 32, 4, 32, dynamic=48),
    Case("hf-zoedepth-beit", _HF, "ZoeDepthForDepthEstimation (BEiT backbone)", _hf("ZoeDepthForDepthEstimation", _zoedepth_beit, True), 32, 4, 32, dynamic=48),
    Case("hf-depth-anything", _HF, "DepthAnythingForDepthEstimation", _hf("DepthAnythingForDepthEstimation", _depth_anything), 28, 4, 32, dynamic=42),
    Case("hf-depth-pro", _HF, "DepthProForDepthEstimation", lambda: _depth_pro(), 64, 4, 32, mixed="batch has", mixed_error=ValueError, maps=False,
         note="patch + image encoders: one token set, patch layers first; mixed-camera batches refused (the patch encoder's batch is tiles)"),
    Case("hf-depth-pro-fov", _HF, "DepthProForDepthEstimation (use_fov_model=True)", lambda: _depth_pro(fov=True), 64, 6, 32, mixed="batch has",
         mixed_error=ValueError, maps=False, note="+ FOV encoder, its layers last"),
]
CASE_IDS = [c.name for c in CASES]


def _swin() -> nn.Module:
    from transformers import SwinConfig, SwinModel

    return SwinModel(SwinConfig(image_size=32, patch_size=4, embed_dim=16, depths=[1, 1], num_heads=[1, 2], window_size=4))


def _depth_pro(fov: bool = False) -> nn.Module:
    from transformers import DepthProConfig, DepthProForDepthEstimation

    small = {"hidden_size": 32, "num_hidden_layers": 2, "num_attention_heads": 2, "mlp_ratio": 2, "image_size": 32, "patch_size": 8}
    config = DepthProConfig(
        patch_size=32, patch_model_config=small, image_model_config=small, fov_model_config=small, use_fov_model=fov,
        scaled_images_ratios=[0.5, 1.0], scaled_images_overlap_ratios=[0.0, 0.25], scaled_images_feature_dims=[16, 16],
        intermediate_hook_ids=[1, 0], intermediate_feature_dims=[16, 16], fusion_hidden_size=16,
    )
    return DepthProForDepthEstimation(config)


REFUSALS = [
    Refusal(
        "hf-swin", _HF, "SwinModel", _swin, "windowed attention",
        "each layer attends within windows of the patch grid; a token has no place on the grid",
        "a plain-ViT backbone: DPT with DINOv2 or BEiT, Depth Anything",
    ),
    Refusal(
        "timm-swin", "timm", "SwinTransformer", _timm("swin_tiny_patch4_window7_224", img_size=32, window_size=4, depths=(1, 1), num_heads=(1, 2), embed_dim=16),
        "windowed or pooled attention", "attention runs within windows / pooled grids; a token has no place on the grid",
        "a ViT, DeiT, DINOv2, SigLIP, Eva, Beit or VisionTransformerRelPos model",
    ),
    Refusal(
        "hf-clip-text", _HF, "CLIPTextModel", _hf("CLIPTextModel", lambda: _cfg("CLIPTextConfig", image_size=None, patch_size=None)),
        "text encoder", "calibration tokens adapt vision towers", "CLIPVisionModel / SiglipVisionModel",
    ),
]
REFUSAL_IDS = [r.name for r in REFUSALS]
