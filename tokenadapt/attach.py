"""How tokens get onto a model: add a new set, load sets from a file, find what a model carries.

``prepare`` checks a model can take tokens and changes nothing; ``attach`` patches its blocks
and hangs one `CalibrationTokens` on it. `add_calibration_tokens` and
`load_calibration_tokens` validate everything (and build the values) before ``attach``, so a
failed call leaves the model exactly as it was: what fails after the model was touched (out of
memory, say) is undone by `_undo_on_error`.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence
from os import PathLike
from typing import Any

import torch
from torch import nn

from .backends.registry import EXPLICIT, BlockSpec, explicit_spec, resolve_blocks
from .config import DEFAULT_M, Init, Mode, TokenSetConfig
from .decoder import DecoderAdapters, DecoderConfig, DecoderKind
from .io import DECODER_PREFIX, class_name, read_token_file
from .patch import patch_block, patched_forward, unpatch_block
from .tokens import ATTR, CalibrationTokens, get_calibration_tokens, initial_values

__all__ = ["add_calibration_tokens", "attach", "load_calibration_tokens", "prepare"]


def prepare(model: nn.Module, blocks: Sequence[nn.Module] | None, dim: int | None) -> CalibrationTokens | BlockSpec:
    """Check `model` can take tokens, changing nothing.

    Returns:
        The model's `CalibrationTokens` when it already has some (checked against
        ``blocks=``), else the `BlockSpec` of the blocks a new manager would patch.
    """
    if not isinstance(model, nn.Module):
        raise TypeError(f"model has type {type(model).__name__}; expected a torch.nn.Module")
    _check_materialised(model)
    existing = get_calibration_tokens(model)
    if existing is not None:
        if blocks is not None and tuple(blocks) != existing.blocks:
            raise ValueError("blocks= differs from the blocks this model's tokens already use; use the same blocks")
        return existing
    spec = explicit_spec(blocks, dim) if blocks is not None else resolve_blocks(model)
    for index, block in enumerate(spec.blocks):
        if patched_forward(block) is not None:
            raise ValueError(f"block {index} already carries calibration tokens of another model; remove() them first")
    return spec


def _check_materialised(model: nn.Module) -> None:
    """Refuse a model whose weights are on the ``meta`` device: tokens put there would have no values."""
    meta = next((name for name, t in [*model.named_parameters(), *model.named_buffers()] if t.is_meta), None)
    if meta is not None:
        raise ValueError(
            f"{type(model).__name__} has its weights on the 'meta' device ({meta!r} and maybe more): they have "
            "no values, so tokens added to or loaded into it would have none either. Materialise the model "
            "first (model.to_empty(device='cpu') and load its weights), then add or load the tokens"
        )


@contextlib.contextmanager
def _undo_on_error(model: nn.Module, found: CalibrationTokens | BlockSpec) -> Iterator[None]:
    """Undo what the body did to `model` (patches, freeze, sets, decoder) if it raises, out of memory included.

    `found` is what `prepare` returned: the model's existing tokens (then only the sets, the decoder
    adapters and the selection this call added are undone) or the `BlockSpec` a new manager patches.
    """
    flags = [(p, p.requires_grad) for p in model.parameters()]
    existing = found if isinstance(found, CalibrationTokens) else None
    names, active = (existing.names, existing.active) if existing is not None else ([], None)
    had_decoder = existing is not None and existing.decoder is not None
    try:
        yield
    except BaseException:
        if existing is None:
            manager = get_calibration_tokens(model)
            if manager is not None:
                manager.remove()
            for block in found.blocks:
                unpatch_block(block)
        else:
            for name in [n for n in existing.names if n not in names]:
                existing.delete_set(name)
            if not had_decoder and existing.decoder is not None:
                existing.decoder.remove()
                existing.decoder = None
            existing.use(active)
        for param, flag in flags:
            param.requires_grad_(flag)
        raise


def attach(model: nn.Module, spec: BlockSpec, freeze_base: bool) -> CalibrationTokens:
    """Create the model's manager over `spec`'s blocks (from `prepare`) and patch them."""
    manager = CalibrationTokens(spec, model, freeze_base=freeze_base)
    for index, block in enumerate(spec.blocks):
        patch_block(block, index, manager)
    manager.freeze_base()
    model.add_module(ATTR, manager)
    return manager


def add_calibration_tokens(
    model: nn.Module,
    layers: int | Sequence[int] | None = None,
    m: int = DEFAULT_M,
    mode: Mode = "layerwise",
    name: str = "default",
    *,
    blocks: Sequence[nn.Module] | None = None,
    dim: int | None = None,
    init: Init = "normal",
    init_std: float = 0.02,
    freeze_base: bool = True,
    generator: torch.Generator | None = None,
    decoder: Sequence[nn.Module] | None = None,
    decoder_kind: DecoderKind | None = None,
    decoder_rank: int = 4,
    decoder_channels: Sequence[int] | None = None,
    with_tokens: bool = True,
) -> CalibrationTokens:
    """Add a set of M learnable tokens to the selected transformer blocks of `model`.

    Each selected block sees its tokens appended to its input sequence
    ``(B, N, F) -> (B, N+M, F)`` and returns only the first N outputs, so
    everything outside the blocks keeps its shapes.

    Args:
        model: a timm or Hugging Face ViT (see the backends), or any model with
            ``blocks=`` given.
        layers: block indices (negative count from the end); None = every block.
        m: tokens per block (M >= 1).
        mode: ``layerwise`` (paper), ``single`` or ``shared``; see `TokenSetConfig`.
        name: the set's name; a second call with another name adds another set.
        blocks: the transformer blocks in order, for models no backend knows.
        dim: token width for ``blocks=`` when it cannot be inferred.
        init: ``normal`` (std `init_std`) or ``zeros``.
        init_std: standard deviation of the normal init.
        freeze_base: set ``requires_grad=False`` on the model's own parameters
            (restored by `CalibrationTokens.remove`).
        generator: random generator for a reproducible init.
        decoder: the decoder's stages in order (``adapter.decoder_stages()``), for a decoder adapter.
        decoder_kind: ``affine`` or ``lora`` to give the set a decoder adapter (`tokenadapt.decoder`);
            None: tokens only.
        decoder_rank: LoRA rank for ``decoder_kind="lora"``.
        decoder_channels: output channels per stage, when they cannot be read off the stages.
        with_tokens: False gives the set no tokens: it is its decoder adapter alone.

    Returns:
        The model's `CalibrationTokens` (one per model), with the new set active.
    """
    _check_flags(freeze_base=freeze_base, with_tokens=with_tokens)
    found = prepare(model, blocks, dim)
    # Validate everything, and allocate the values, before touching the model: bad input
    # (or running out of memory) changes nothing.
    if isinstance(found, CalibrationTokens):
        cfg = found.new_config(name, layers, m, mode, init, init_std)
    else:
        cfg = TokenSetConfig(name, mode, layers, m, found.dim, len(found.blocks), init, init_std)  # type: ignore[arg-type]
    if decoder_kind is None and (decoder is not None or not with_tokens):
        raise ValueError("decoder= or with_tokens=False without decoder_kind: pass decoder_kind='affine' or 'lora'")
    decoder_cfg, stages = None, None
    if decoder_kind is not None:
        stages, decoder_cfg = _decoder_config(found, decoder, decoder_channels, decoder_kind, decoder_rank)
    values = initial_values(cfg, generator) if with_tokens else None
    with _undo_on_error(model, found):
        manager = found if isinstance(found, CalibrationTokens) else attach(model, found, freeze_base)
        if stages is not None:
            manager.attach_decoder(stages, decoder_channels)
        manager.insert_set(cfg, values, decoder_cfg)
    return manager


def _decoder_config(
    found: CalibrationTokens | BlockSpec, decoder: Sequence[nn.Module] | None, channels: Sequence[int] | None,
    kind: str, rank: int,
) -> tuple[Sequence[nn.Module], DecoderConfig]:
    """The stages and the validated `DecoderConfig` of a new decoder adapter; changes nothing."""
    existing = found.decoder if isinstance(found, CalibrationTokens) else None
    if decoder is None:
        if existing is None:
            raise ValueError(f"decoder_kind={kind!r} needs decoder= (the decoder's stages, e.g. adapter.decoder_stages())")
        decoder = existing.stages
    decoder = list(decoder)
    if existing is not None:
        if tuple(decoder) != existing.stages:
            raise ValueError("decoder= differs from the stages this model's decoder adapters already use; use the same")
        return decoder, existing.new_config(kind, rank)
    # A throwaway view of the stages: it validates them and computes the config, then is undone.
    probe = DecoderAdapters(decoder, nn.Module(), channels)
    try:
        return decoder, probe.new_config(kind, rank)
    finally:
        probe.remove()


def load_calibration_tokens(
    model: nn.Module,
    path: str | PathLike[str],
    *,
    names: Sequence[str] | None = None,
    rename: dict[str, str] | None = None,
    blocks: Sequence[nn.Module] | None = None,
    freeze_base: bool = True,
    expect: dict[str, Any] | None = None,
    decoder: Sequence[nn.Module] | None = None,
    decoder_channels: Sequence[int] | None = None,
    allow_other_model: bool = False,
) -> CalibrationTokens:
    """Attach the token sets of a file to `model` (patching it if needed).

    The file is validated against the model before anything changes: on any
    error the model is exactly as it was.

    Args:
        model: the model the tokens were trained for (same block count and width).
        path: a file written by `CalibrationTokens.save`.
        names: which sets to load (default: all in the file).
        rename: ``{name_in_file: new_name}``, e.g. to load two files that both
            call their set ``default``.
        blocks: the blocks, for models no backend knows (as in `add_calibration_tokens`).
        freeze_base: freeze the model's own parameters, if this call patches it.
        expect: optional ``{"mode": ..., "m": ..., "layers": [...]}`` that every
            loaded set must match, e.g. to refuse a ``single`` file where a
            ``layerwise`` one is wanted.
        decoder: the decoder's stages (``adapter.decoder_stages()``), needed when a loaded set
            carries a decoder adapter and the model has none yet.
        decoder_channels: output channels per stage, when they cannot be read off the stages.
        allow_other_model: load tokens saved from another model class (or backend family) of the
            same depth and width, a deliberate transfer such as timm DINOv2 -> Hugging Face DINOv2 of
            the same weights. By default the file's ``model_class`` must be this model's, and its
            ``family`` too when both name a backend (a file saved with ``blocks=`` records
            ``explicit`` and is checked by class alone).

    Returns:
        The model's `CalibrationTokens`; the last loaded set is active.

    Raises:
        FileNotFoundError, TokenFileError: the file is missing or invalid.
        ValueError: the file does not fit the model (class, block count, width, names).
    """
    _check_flags(freeze_base=freeze_base, allow_other_model=allow_other_model)
    _check_load_options(names, rename, expect)
    header, tensors = read_token_file(path)
    selected = list(header["sets"]) if names is None else list(names)
    for name in selected:
        if name not in header["sets"]:
            raise ValueError(f"names={selected}: {name!r} is not in {str(path)!r}, which has {list(header['sets'])}")
    rename = dict(rename or {})
    unused = sorted(set(rename) - set(selected))
    if unused:
        raise ValueError(f"rename={rename!r} renames {unused}, which this call does not load (it loads {selected})")
    found = prepare(model, blocks, None)
    if isinstance(found, CalibrationTokens):
        num_blocks, dim, taken = found.num_blocks, found.dim, set(found.names)
    else:
        num_blocks, dim, taken = len(found.blocks), found.dim, set()
    if not allow_other_model:
        target = found.model_class if isinstance(found, CalibrationTokens) else class_name(model)
        _check_same_model(header, target, found.family, path)
    if header["num_blocks"] != num_blocks:
        raise ValueError(
            f"{str(path)!r} was made for a {header['num_blocks']}-block model ({header['model_class']}); "
            f"this model has {num_blocks} blocks. Load it into the model it was trained for"
        )
    if header["dim"] != dim:
        raise ValueError(
            f"{str(path)!r} holds tokens of width {header['dim']} ({header['model_class']}); this model's "
            f"blocks are {dim} wide. Load it into the model it was trained for"
        )
    configs = []
    for name in selected:
        new_name = rename.get(name, name)
        cfg = TokenSetConfig.from_dict({**header["sets"][name].to_dict(), "name": new_name})
        _check_expected(cfg, expect or {}, path)
        if new_name in taken:
            raise ValueError(
                f"this model already has a token set named {new_name!r}; load with rename={{{name!r}: 'other_name'}}"
            )
        taken.add(new_name)
        parts = {k.removeprefix(f"{DECODER_PREFIX}{name}."): v for k, v in tensors.items()
                 if k.startswith(f"{DECODER_PREFIX}{name}.")}
        configs.append((cfg, tensors[name] if header["has_tokens"][name] else None, header["decoders"][name], parts))
    stages = _check_decoders(found, [c[2] for c in configs], decoder, decoder_channels, path)
    with _undo_on_error(model, found):
        manager = found if isinstance(found, CalibrationTokens) else attach(model, found, freeze_base)
        if stages is not None:
            manager.attach_decoder(stages, decoder_channels)
        for cfg, tensor, decoder_cfg, parts in configs:
            manager.insert_set(cfg, tensor, decoder_cfg, parts if decoder_cfg is not None else None)
    return manager


def _check_flags(**flags: object) -> None:
    for key, value in flags.items():
        if not isinstance(value, bool):
            raise TypeError(f"{key}={value!r}; expected True or False")


def _check_load_options(names: object, rename: object, expect: object) -> None:
    """The shapes of `load_calibration_tokens`' options (their values are checked against the file)."""
    if names is not None and (isinstance(names, str) or not isinstance(names, Sequence)
                              or not all(isinstance(n, str) for n in names)):
        hint = f", e.g. names=[{names!r}]" if isinstance(names, str) else ""
        raise TypeError(f"names={names!r}; expected None or a list of set names{hint}")
    if rename is not None and not (isinstance(rename, dict) and all(isinstance(k, str) for k in rename)):
        raise TypeError(f"rename={rename!r}; expected a dict {{name_in_file: new_name}}, e.g. {{'default': 'cam_b'}}")
    if expect is not None and not isinstance(expect, dict):
        raise TypeError(f"expect={expect!r}; expected a dict like {{'mode': 'layerwise', 'm': 8}}")


def _check_same_model(header: dict[str, Any], model_class: str, family: str, path: str | PathLike[str]) -> None:
    """Refuse a file saved from another model class, or another backend family ("explicit" is no family)."""
    saved_class, saved_family = header["model_class"], header.get("family", EXPLICIT)
    families_differ = EXPLICIT not in (saved_family, family) and saved_family != family
    if saved_class != model_class or families_differ:
        raise ValueError(
            f"{str(path)!r} was saved from a {saved_class} (family {saved_family!r}); this model is a "
            f"{model_class} (family {family!r}). Tokens belong to the weights they were trained with: load "
            "them into that model, or pass allow_other_model=True (CLI: --allow-other-model) for a deliberate "
            "transfer (e.g. timm DINOv2 -> Hugging Face DINOv2 of the same weights)"
        )


def _check_decoders(
    found: CalibrationTokens | BlockSpec, wanted: list[DecoderConfig | None], decoder: Sequence[nn.Module] | None,
    channels: Sequence[int] | None, path: str | PathLike[str],
) -> Sequence[nn.Module] | None:
    """Check the file's decoder adapters fit the model's decoder; changes nothing. Returns the stages to attach."""
    wanted_cfgs = [c for c in wanted if c is not None]
    if not wanted_cfgs:
        return None
    existing = found.decoder if isinstance(found, CalibrationTokens) else None
    if existing is not None:
        if decoder is not None and tuple(decoder) != existing.stages:
            raise ValueError("decoder= differs from the stages this model's decoder adapters already use; use the same")
        for cfg in wanted_cfgs:
            existing.check_fits(cfg, repr(str(path)))
        return None
    if decoder is None:
        raise ValueError(
            f"{str(path)!r} holds a decoder adapter; pass decoder= (the decoder's stages, e.g. "
            "adapter.decoder_stages()) to load it"
        )
    probe = DecoderAdapters(decoder, nn.Module(), channels)
    try:
        for cfg in wanted_cfgs:
            probe.check_fits(cfg, repr(str(path)))
    finally:
        probe.remove()
    return decoder


def _check_expected(cfg: TokenSetConfig, expect: dict[str, Any], path: str | PathLike[str]) -> None:
    unknown = set(expect) - {"mode", "m", "layers"}
    if unknown:
        raise ValueError(f"expect= has unknown keys {sorted(unknown)}; use mode, m or layers")
    actual = {"mode": cfg.mode, "m": cfg.m, "layers": list(cfg.layers)}
    for key, wanted in expect.items():
        wanted = list(wanted) if key == "layers" else wanted
        if actual[key] != wanted:
            raise ValueError(f"{str(path)!r} set {cfg.name!r} has {key}={actual[key]!r}; expected {key}={wanted!r}")
