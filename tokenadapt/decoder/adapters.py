"""`DecoderAdapters`: the decoder adapters of one model's token sets, switched with the tokens.

See `tokenadapt.decoder` for the two kinds and what switching guarantees.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

from .config import DECODER_KINDS, DecoderConfig, decoder_shapes, lora_targets, stage_channels, weight_shape

__all__ = ["DecoderAdapters", "Selection", "StageForward"]

Selection = str | tuple[str | None, ...] | None


class StageForward:
    """The forward installed on a decoder stage: run it as before, then let the runner modulate the output."""

    def __init__(self, stage: nn.Module, index: int, runner: DecoderAdapters, own_forward: Any) -> None:
        self.stage, self.index, self.runner, self.own_forward = stage, index, runner, own_forward

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        if self.own_forward is not None:
            out = self.own_forward(*args, **kwargs)
        else:
            out = type(self.stage).forward(self.stage, *args, **kwargs)
        return self.runner.run_stage(self.index, out)


def _require_peft() -> Any:
    try:
        import peft
    except ImportError as err:
        raise ImportError(
            "decoder_kind='lora' needs PEFT; install it with pip install 'tokenadapt[peft]'"
        ) from err
    return peft


class DecoderAdapters(nn.Module):
    """The decoder adapters of one model's token sets; owned by its `CalibrationTokens`.

    Args:
        stages: the decoder's stages in order (see the module docstring).
        model: the whole model (to find each LoRA target's parent module).
        channels: output channels per stage; None infers them with `stage_channels`.
    """

    _stages: tuple[nn.Module, ...]
    _model: nn.Module
    _holder: nn.Module | None
    _holder_names: list[str]

    def __init__(self, stages: Sequence[nn.Module], model: nn.Module, channels: Sequence[int] | None = None) -> None:
        super().__init__()
        stages = tuple(stages)
        if not stages or not all(isinstance(s, nn.Module) for s in stages):
            raise TypeError("decoder= must be a non-empty sequence of torch.nn.Module (the decoder's stages, in order)")
        if len({id(s) for s in stages}) != len(stages):
            raise ValueError("decoder= lists a stage twice; list each stage once")
        found = tuple(stage_channels(s) for s in stages) if channels is None else tuple(channels)
        if len(found) != len(stages) or not all(type(c) is int and c >= 1 for c in found):
            raise ValueError(f"decoder_channels={list(found)}; expected {len(stages)} ints >= 1, one per stage")
        for stage in stages:
            if isinstance(stage.__dict__.get("forward"), StageForward):
                raise ValueError(f"decoder stage {type(stage).__name__} already carries a decoder adapter; remove() it first")
        object.__setattr__(self, "_stages", stages)
        object.__setattr__(self, "_model", model)
        object.__setattr__(self, "_holder", None)  # PEFT's view of the targets' parents (not a submodule)
        self.channels = found
        self._configs: dict[str, DecoderConfig] = {}
        self._selection: Selection = None
        self._lora_targets: list[tuple[nn.Module, str]] = []  # (parent, child name) of each wrapped layer
        for index, stage in enumerate(stages):
            object.__setattr__(stage, "forward", StageForward(stage, index, self, stage.__dict__.get("forward")))

    @property
    def stages(self) -> tuple[nn.Module, ...]:
        return self._stages

    def config(self, name: str) -> DecoderConfig | None:
        return self._configs.get(name)

    # ------------------------------------------------------------------ sets
    def new_config(self, kind: str, rank: int = 4, alpha: float | None = None) -> DecoderConfig:
        """The validated config of a new adapter on these stages; changes nothing."""
        if kind not in DECODER_KINDS:
            raise ValueError(f"decoder_kind={kind!r}; use one of {list(DECODER_KINDS)}")
        if kind == "affine":
            return DecoderConfig("affine", self.channels)
        _require_peft()
        targets = tuple((s, k, weight_shape(layer)) for s, k, layer in lora_targets(self._stages))
        if not targets:
            raise ValueError("decoder_kind='lora': the decoder stages hold no Conv2d or Linear layer; use 'affine'")
        return DecoderConfig("lora", self.channels, rank, float(rank if alpha is None else alpha), targets)

    def check_fits(self, cfg: DecoderConfig, what: str) -> None:
        """Raise ValueError (naming `what`) unless `cfg` was made for stages like these."""
        if cfg.channels != self.channels:
            raise ValueError(
                f"{what}: its decoder adapter is for {len(cfg.channels)} stages of widths {list(cfg.channels)}; "
                f"this model's decoder has {len(self.channels)} of widths {list(self.channels)}. Load it into "
                "the model it was trained for"
            )
        if cfg.kind == "lora":
            here = tuple((s, k, weight_shape(layer)) for s, k, layer in lora_targets(self._stages))
            if here != cfg.targets:
                raise ValueError(f"{what}: its LoRA layers {list(cfg.targets)} do not match this decoder's {list(here)}")

    def insert(self, name: str, cfg: DecoderConfig, tensors: dict[str, torch.Tensor] | None = None) -> None:
        """Add set `name`'s adapter; `tensors` (from `tensors_of`) restores saved values."""
        self.check_fits(cfg, f"set {name!r}")
        if name in self._configs:
            raise ValueError(f"set {name!r} already has a decoder adapter; delete it first")
        if tensors is not None:
            found = {k: tuple(v.shape) for k, v in tensors.items()}
            if found != decoder_shapes(cfg):
                raise ValueError(f"set {name!r}: decoder tensors {found}; its config says {decoder_shapes(cfg)}")
        ref = next((p for s in self._stages for p in s.parameters()), None)
        device = ref.device if ref is not None else torch.device("cpu")
        dtype = ref.dtype if ref is not None and ref.dtype.is_floating_point else torch.float32
        if cfg.kind == "affine":
            data = torch.stack([torch.ones(sum(cfg.channels)), torch.zeros(sum(cfg.channels))])  # (2, sum C)
            if tensors is not None:
                data = tensors["affine"]
            self.register_parameter("affine_" + name, nn.Parameter(data.to(device=device, dtype=dtype).clone()))
        else:
            self._inject_lora(name, cfg)
            if tensors is not None:
                with torch.no_grad():
                    for i, (a, b) in enumerate(self._lora_pairs(name)):
                        a.copy_(tensors[f"lora.{i}.A"])
                        b.copy_(tensors[f"lora.{i}.B"])
        self._configs[name] = cfg
        self.select(self._selection)

    def _inject_lora(self, name: str, cfg: DecoderConfig) -> None:
        peft = _require_peft()
        from peft.tuners.tuners_utils import BaseTunerLayer

        holder = self._holder if self._holder is not None else self._build_holder()
        flags = [(p, p.requires_grad) for p in holder.parameters()]
        config = peft.LoraConfig(r=cfg.rank, lora_alpha=cfg.alpha, lora_dropout=0.0, target_modules=self._holder_names)
        with warnings.catch_warnings():  # a second named set is what sets are for; PEFT warns of "multiple adapters"
            warnings.filterwarnings("ignore", message="Already found a `peft_config` attribute", category=UserWarning)
            peft.inject_adapter_in_model(config, holder, adapter_name=name)
        for param, flag in flags:  # PEFT freezes everything but the adapters; the base keeps its own flags
            param.requires_grad_(flag)
        for layer in self._lora_layers():
            if not isinstance(layer, BaseTunerLayer):
                raise RuntimeError(f"PEFT did not wrap {type(layer).__name__}; cannot attach a lora decoder adapter")

    def _build_holder(self) -> nn.Module:
        """A module whose children are the LoRA targets' parents: PEFT injects there, not into the model
        (so PEFT's bookkeeping, e.g. ``peft_config``, never lands on the user's model)."""
        parents = {id(child): parent for parent in self._model.modules() for child in parent.children()}
        holder = nn.Module()
        layers = [layer for _, _, layer in lora_targets(self._stages)]
        for s, k, layer in lora_targets(self._stages):
            if id(layer) not in parents:
                raise ValueError(f"decoder stage {s}'s layer {k} is not inside the model; pass the model's own modules")
            if parents[id(layer)] not in holder.children():
                holder.add_module(f"p{len(list(holder.children()))}", parents[id(layer)])
        # Names as PEFT will walk them (a parent nested in another is reached through the outer one).
        paths = {id(m): name for name, m in holder.named_modules()}
        names = [paths[id(layer)] for layer in layers]
        targets = []
        for path in names:
            parent_path, _, child = path.rpartition(".")
            targets.append((holder.get_submodule(parent_path), child))
        object.__setattr__(self, "_holder", holder)
        object.__setattr__(self, "_holder_names", names)
        self._lora_targets = targets
        return holder

    def _lora_layers(self) -> list[Any]:
        return [getattr(parent, child) for parent, child in self._lora_targets]

    def _lora_pairs(self, name: str) -> list[tuple[torch.Tensor, torch.Tensor]]:
        return [(layer.lora_A[name].weight, layer.lora_B[name].weight) for layer in self._lora_layers()]

    def delete(self, name: str) -> None:
        cfg = self._configs.pop(name, None)
        if cfg is None:
            return
        if cfg.kind == "affine":
            delattr(self, "affine_" + name)
        else:
            for layer in self._lora_layers():
                layer.delete_adapter(name)
            if not any(c.kind == "lora" for c in self._configs.values()):
                self._unwrap_lora()
        self.select(self._selection)

    def parameters_of(self, name: str) -> list[nn.Parameter]:
        """Set `name`'s adapter parameters (empty when the set has no decoder adapter)."""
        cfg = self._configs.get(name)
        if cfg is None:
            return []
        if cfg.kind == "affine":
            return [getattr(self, "affine_" + name)]
        return [w for pair in self._lora_pairs(name) for w in pair]  # type: ignore[misc]

    def tensors_of(self, name: str) -> dict[str, torch.Tensor]:
        """Set `name`'s adapter values by file key: ``affine`` ``(2, sum C)``, or ``lora.{i}.A`` / ``.B``."""
        cfg = self._configs[name]
        if cfg.kind == "affine":
            return {"affine": getattr(self, "affine_" + name)}
        out = {}
        for i, (a, b) in enumerate(self._lora_pairs(name)):
            out[f"lora.{i}.A"], out[f"lora.{i}.B"] = a, b
        return out

    # ------------------------------------------------------------ selection
    def check_selection(self, selection: Selection) -> None:
        """Refuse a per-sample selection that mixes a lora set with anything else."""
        if not isinstance(selection, tuple) or len(set(selection)) < 2:
            return
        lora = sorted({n for n in selection if n is not None and (c := self._configs.get(n)) and c.kind == "lora"})
        if lora:
            raise ValueError(
                f"use({list(selection)}): sets {lora} carry a lora decoder adapter, which PEFT switches per module, "
                "not per sample; run one set per batch (use('name')), or give mixed batches affine decoder adapters"
            )

    def select(self, selection: Selection) -> None:
        """Make the adapters follow the tokens' selection (None: every adapter off, the base decoder)."""
        self.check_selection(selection)
        self._selection = selection
        if not self._lora_targets:
            return
        names = set(selection) if isinstance(selection, tuple) else {selection}
        lora = [n for n in names if n is not None and (c := self._configs.get(n)) and c.kind == "lora"]
        for layer in self._lora_layers():
            if lora:
                layer.set_adapter(lora[0])
                layer.enable_adapters(True)
            else:
                layer.enable_adapters(False)

    def run_stage(self, index: int, out: Any) -> Any:
        """Stage `index`'s output ``(B, C, ...)`` with the selected affine scale and shift applied."""
        selection = self._selection
        names = selection if isinstance(selection, tuple) else (selection,)
        if not any(n is not None and (c := self._configs.get(n)) and c.kind == "affine" for n in names):
            return out
        if not isinstance(out, torch.Tensor) or out.ndim < 2 or out.shape[1] != self.channels[index]:
            shape = tuple(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
            raise ValueError(
                f"decoder stage {index} returned {shape}; its affine adapter expects (B, {self.channels[index]}, ...). "
                "Pass the right decoder_channels= or a stage that returns a feature map"
            )
        start = sum(self.channels[:index])
        width = self.channels[index]
        view = (-1, width) + (1,) * (out.ndim - 2)
        if isinstance(selection, str):
            param = getattr(self, "affine_" + selection)[:, start : start + width].to(out.dtype)  # (2, C)
            return torch.addcmul(param[1].view(view), out, param[0].view(view))  # shift + out * scale, one kernel
        if len(selection) != out.shape[0]:  # type: ignore[arg-type]
            raise ValueError(f"use() was given {len(selection)} per-sample selections but the decoder sees "  # type: ignore[arg-type]
                             f"{out.shape[0]} samples; pass one entry per sample")
        identity = torch.stack([torch.ones(width), torch.zeros(width)]).to(out)
        rows = []
        for name in selection:  # type: ignore[union-attr]
            cfg = self._configs.get(name) if name is not None else None
            if name is not None and cfg is not None and cfg.kind == "affine":
                rows.append(getattr(self, "affine_" + name)[:, start : start + width].to(out.dtype))
            else:
                rows.append(identity)
        params = torch.stack(rows, 1)  # (2, B, C)
        return torch.addcmul(params[1].view(view), out, params[0].view(view))

    # ----------------------------------------------------------- lifecycle
    def _unwrap_lora(self) -> None:
        for parent, child in self._lora_targets:
            layer = getattr(parent, child)
            setattr(parent, child, layer.get_base_layer())
        self._lora_targets = []
        object.__setattr__(self, "_holder", None)

    def remove(self) -> None:
        """Restore every stage's forward and every LoRA-wrapped layer; the model is the base model again."""
        for stage in self._stages:
            forward = stage.__dict__.get("forward")
            if isinstance(forward, StageForward):
                del stage.__dict__["forward"]
                if forward.own_forward is not None:
                    object.__setattr__(stage, "forward", forward.own_forward)
        if self._lora_targets:
            self._unwrap_lora()
        self._configs.clear()

    def extra_repr(self) -> str:
        sets = ", ".join(f"{n}: {c.kind}" + (f" r={c.rank}" if c.kind == "lora" else "") for n, c in self._configs.items())
        return f"stages={len(self._stages)}, sets=[{sets}]"

    # ---- state_dict: the adapters are saved with the tokens, never in the model's checkpoint.
    def _save_to_state_dict(self, destination: dict[str, Any], prefix: str, keep_vars: bool) -> None:
        if prefix == "":
            super()._save_to_state_dict(destination, prefix, keep_vars)

    def _load_from_state_dict(self, state_dict: dict[str, Any], prefix: str, *args: Any, **kwargs: Any) -> None:
        if prefix == "":
            super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def forward(self, *args: Any, **kwargs: Any) -> None:
        raise RuntimeError("DecoderAdapters is not called directly; call the model it is attached to")
