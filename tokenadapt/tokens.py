"""`CalibrationTokens`: the learnable tokens of one model, and how blocks use them.

One `CalibrationTokens` module exists per patched model. It holds any number of
named token sets (one per camera), decides per forward pass which set each
sample uses, and does the append/strip of paper Sec. 3.1 inside each selected
block: ``block([z ; phi]) = [z' ; phi']``, and only ``z'`` leaves the block.

It is registered on the model (so ``.to()``, ``.half()``, ``deepcopy`` and DDP
carry the tokens along), but kept out of the model's ``state_dict()``: the
model's own checkpoint keys and values are exactly what they were. Tokens are
saved with `CalibrationTokens.save` instead.

A set may also carry a decoder adapter (`tokenadapt.decoder`): selecting the set turns
both on, ``use(None)`` / `disabled` / `remove` turn both off. A set may hold no tokens at
all (``with_tokens=False``): then it is its decoder adapter alone. (A ``lora`` decoder adapter
is the one exception to the untouched ``state_dict()``: PEFT's layers wrap the decoder's
convolutions while it is attached; `remove` puts the original modules back.)
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence
from os import PathLike
from typing import Any

import torch
from torch import nn

from .backends.registry import BlockSpec
from .config import Init, Mode, TokenSetConfig
from .decoder import DecoderAdapters, DecoderConfig
from .io import class_name, write_token_file
from .patch import TokenForward, unpatch_block

__all__ = ["ATTR", "CalibrationTokens", "get_calibration_tokens", "initial_values"]

ATTR = "_tokenadapt"  # where the manager hangs on the model
_PARAM_PREFIX = "tokens_"

Active = str | tuple[str | None, ...] | None


class CalibrationTokens(nn.Module):
    """The calibration tokens attached to one model.

    Create it with `add_calibration_tokens` or `load_calibration_tokens`; do not
    construct it directly.

    >>> import torch, timm, tokenadapt as ta
    >>> model = timm.create_model("vit_tiny_patch16_224", pretrained=False, depth=2, img_size=32)
    >>> tokens = ta.add_calibration_tokens(model, m=4)
    >>> tokens.num_parameters()  # 2 blocks x 4 tokens x 192 dims
    1536
    >>> x = torch.rand(1, 3, 32, 32)
    >>> with torch.no_grad(), tokens.disabled():
    ...     off = model(x)
    >>> tokens.remove()
    >>> torch.equal(off, model(x).detach())
    True
    """

    _spec: BlockSpec
    _root: nn.Module

    def __init__(self, spec: BlockSpec, model: nn.Module, *, freeze_base: bool = True) -> None:
        super().__init__()
        # Plain attributes (object.__setattr__): the blocks and the model must not be
        # registered as submodules here, or they would appear twice in module trees.
        object.__setattr__(self, "_spec", spec)
        object.__setattr__(self, "_root", model)
        self.model_class = class_name(model)
        self._configs: dict[str, TokenSetConfig] = {}
        self._active: Active = None
        self._enabled = True
        self._removed = False
        self._carry: dict[tuple[str, int], torch.Tensor] = {}
        self._tokenless: set[str] = set()  # sets that are a decoder adapter only
        self.decoder: DecoderAdapters | None = None
        # (parameter, its requires_grad before patching): frozen by attach, restored by remove().
        self._frozen: list[tuple[nn.Parameter, bool]] = (
            [(p, p.requires_grad) for p in model.parameters()] if freeze_base else []
        )

    # ------------------------------------------------------------------ sets
    @property
    def names(self) -> list[str]:
        """Names of the token sets, in the order they were added."""
        return list(self._configs)

    @property
    def num_blocks(self) -> int:
        """How many transformer blocks the model has."""
        return len(self._spec.blocks)

    @property
    def dim(self) -> int:
        """Token width F (the model's embedding size)."""
        return self._spec.dim

    @property
    def family(self) -> str:
        """The backend that found the blocks (``timm``, ``hf`` or ``explicit``)."""
        return self._spec.family

    @property
    def blocks(self) -> tuple[nn.Module, ...]:
        """The model's transformer blocks, in order."""
        return self._spec.blocks

    def config(self, name: str) -> TokenSetConfig:
        """The `TokenSetConfig` of set `name`."""
        self._check_known(name)
        return self._configs[name]

    def __getitem__(self, name: str) -> nn.Parameter:
        """The token tensor of set `name`, shape ``(L, M, F)`` (L = 1 for single/shared)."""
        self._check_known(name)
        if name in self._tokenless:
            raise KeyError(f"set {name!r} holds no tokens (it is a decoder adapter only); see parameters_of({name!r})")
        param: nn.Parameter = getattr(self, _PARAM_PREFIX + name)
        return param

    def has_tokens(self, name: str) -> bool:
        """False for a set that is a decoder adapter only."""
        self._check_known(name)
        return name not in self._tokenless

    def decoder_config(self, name: str) -> DecoderConfig | None:
        """The `DecoderConfig` of set `name`'s decoder adapter, or None."""
        self._check_known(name)
        return self.decoder.config(name) if self.decoder is not None else None

    def parameters_of(self, name: str) -> list[nn.Parameter]:
        """The parameters of one set: its tokens, then its decoder adapter's (what an optimizer for that camera needs)."""
        self._check_known(name)
        tokens = [] if name in self._tokenless else [self[name]]
        return tokens + (self.decoder.parameters_of(name) if self.decoder is not None else [])

    def num_parameters(self, name: str | None = None) -> int:
        """Parameters (tokens and decoder adapter) of set `name`, or of all sets."""
        names = self.names if name is None else [name]
        return sum(p.numel() for n in names for p in self.parameters_of(n))

    def attach_decoder(self, stages: Sequence[nn.Module], channels: Sequence[int] | None = None) -> DecoderAdapters:
        """The decoder adapters over `stages` (created on first use; later calls must name the same stages)."""
        self._check_alive()
        if self.decoder is not None:
            if tuple(stages) != self.decoder.stages:
                raise ValueError("decoder= differs from the stages this model's decoder adapters already use; use the same")
            return self.decoder
        self.decoder = DecoderAdapters(stages, self._root, channels)
        return self.decoder

    def add_set(
        self,
        name: str,
        layers: int | Sequence[int] | None,
        m: int,
        mode: Mode,
        init: Init = "normal",
        init_std: float = 0.02,
        generator: torch.Generator | None = None,
    ) -> TokenSetConfig:
        """Add a token set; see `add_calibration_tokens` for the arguments."""
        cfg = self.new_config(name, layers, m, mode, init, init_std)
        self.insert_set(cfg, initial_values(cfg, generator))
        return cfg

    def new_config(
        self, name: str, layers: int | Sequence[int] | None, m: int, mode: Mode, init: Init, init_std: float
    ) -> TokenSetConfig:
        """The validated `TokenSetConfig` of a new set on this model; changes nothing."""
        self._check_alive()
        cfg = TokenSetConfig(name, mode, layers, m, self.dim, self.num_blocks, init, init_std)  # type: ignore[arg-type]
        self._check_free(cfg.name)
        return cfg

    def insert_set(
        self,
        cfg: TokenSetConfig,
        data: torch.Tensor | None,
        decoder: DecoderConfig | None = None,
        decoder_tensors: dict[str, torch.Tensor] | None = None,
    ) -> None:
        """Register a set with its values ``(L, M, F)`` (any float dtype; moved to the blocks' device).

        The public way in for loaders (`load_calibration_tokens`) and for `add_set`.

        Args:
            cfg: the set's config.
            data: its token values, or None for a set without tokens (then `decoder` is needed).
            decoder: its decoder adapter (`attach_decoder` first), or None.
            decoder_tensors: saved adapter values (`DecoderAdapters.tensors_of`); None: identity init.

        Raises:
            ValueError: `cfg` does not fit this model, its name is taken, or `data` has another shape.
        """
        self._check_alive()
        if (cfg.num_blocks, cfg.dim) != (self.num_blocks, self.dim):
            raise ValueError(
                f"set {cfg.name!r} is for {cfg.num_blocks} blocks of width {cfg.dim}; this model has "
                f"{self.num_blocks} of width {self.dim}"
            )
        self._check_free(cfg.name)
        if data is not None and tuple(data.shape) != cfg.shape:
            raise ValueError(f"set {cfg.name!r}: values of shape {tuple(data.shape)}; its config says {cfg.shape}")
        if data is None and decoder is None:
            raise ValueError(f"set {cfg.name!r} has neither tokens nor a decoder adapter; give it one of them")
        if decoder is not None:
            if self.decoder is None:
                raise ValueError(f"set {cfg.name!r} has a decoder adapter but the model has no decoder stages; "
                                 "pass decoder= (e.g. adapter.decoder_stages())")
            self.decoder.check_fits(decoder, f"set {cfg.name!r}")
        ref = next(self._spec.blocks[0].parameters(), None)
        device = ref.device if ref is not None else torch.device("cpu")
        dtype = ref.dtype if ref is not None and ref.dtype.is_floating_point else torch.float32
        # Allocated before anything changes: running out of memory here leaves the set out entirely.
        param = None if data is None else nn.Parameter(data.to(device=device, dtype=dtype).clone())
        if decoder is not None and self.decoder is not None:  # it validates its tensors before acting
            self.decoder.insert(cfg.name, decoder, decoder_tensors)
        if param is not None:
            self.register_parameter(_PARAM_PREFIX + cfg.name, param)
        else:
            self._tokenless.add(cfg.name)
        self._configs[cfg.name] = cfg
        self._active = cfg.name
        self._sync_decoder()

    def delete_set(self, name: str) -> None:
        """Remove set `name`; if it was active, no set is active afterwards."""
        self._check_known(name)
        del self._configs[name]
        if name not in self._tokenless:
            delattr(self, _PARAM_PREFIX + name)
        self._tokenless.discard(name)
        active = self._active
        if active == name or (isinstance(active, tuple) and name in active):
            self._active = None
        if self.decoder is not None:
            self.decoder.delete(name)
            self._sync_decoder()

    # ------------------------------------------------------------ selection
    @property
    def active(self) -> Active:
        """The active selection: a set name, a per-sample tuple, or None."""
        return self._active

    def use(self, selection: str | Sequence[str | None] | None) -> None:
        """Choose which tokens the next forward passes use.

        Args:
            selection: a set name (the whole batch), None (no tokens: the base
                model), or a list with one entry per sample, each a set name or
                None, for mixed-camera batches.
        """
        self._check_alive()
        if selection is None or isinstance(selection, str):
            if selection is not None:
                self._check_known(selection)
            self._active = selection
            self._sync_decoder()
            return
        if not isinstance(selection, Sequence) or not selection:
            raise TypeError(
                f"use({selection!r}): expected a set name, None, or a non-empty list of names/None "
                "(one per sample)"
            )
        for item in selection:
            if item is not None:
                self._check_known(item)
        if self.decoder is not None:
            self.decoder.check_selection(tuple(selection))
        self._active = tuple(selection)
        self._sync_decoder()

    def _sync_decoder(self) -> None:
        # The decoder adapters follow the selection; they are switched here, not per forward.
        if self.decoder is not None:
            self.decoder.select(self._active if self._enabled and not self._removed else None)

    @property
    def enabled(self) -> bool:
        """False inside `disabled()`: the model then runs exactly as the base model."""
        return self._enabled

    @contextlib.contextmanager
    def disabled(self) -> Iterator[None]:
        """Run the untouched base model inside this block, bit for bit."""
        previous = self._enabled
        self._enabled = False
        self._sync_decoder()
        try:
            yield
        finally:
            self._enabled = previous
            self._sync_decoder()

    # ----------------------------------------------------------- lifecycle
    def remove(self) -> None:
        """Unpatch the model: restore each block's forward, the requires_grad
        flags frozen at patch time, and detach this module from the model."""
        if self._removed:
            return
        for block in self._spec.blocks:
            unpatch_block(block)
        for param, flag in self._frozen:
            param.requires_grad_(flag)
        self._frozen = []
        root = self._root
        if root._modules.get(ATTR) is self:
            del root._modules[ATTR]
        self._carry.clear()
        if self.decoder is not None:
            self.decoder.remove()
        self._removed = True

    def save(
        self,
        path: str | PathLike[str],
        metadata: dict[str, Any] | None = None,
        names: Sequence[str] | None = None,
    ) -> int:
        """Write the token sets to a safetensors file, atomically.

        Args:
            path: where to write, e.g. ``"fisheye.safetensors"``.
            metadata: JSON-serialisable user metadata (e.g. ``{"camera": "..."}``),
                at most 2 KiB once serialised.
            names: which sets to save (default: all).

        Returns:
            The file's size in bytes.
        """
        if isinstance(names, str):
            raise TypeError(f"names={names!r} is one string; pass a list of set names, e.g. names=[{names!r}]")
        selected = list(self.names if names is None else names)
        for name in selected:
            self._check_known(name)
        decoder = self.decoder
        adapters = {n: (c, decoder.tensors_of(n)) for n in selected if decoder and (c := decoder.config(n))}
        return write_token_file(
            path, {n: self[n] for n in selected if n not in self._tokenless}, {n: self._configs[n] for n in selected},
            model_class=self.model_class, family=self.family, metadata=metadata, decoders=adapters,
        )

    def freeze_base(self) -> None:
        """Set ``requires_grad=False`` on the base parameters recorded at creation."""
        for param, _ in self._frozen:
            param.requires_grad_(False)

    def extra_repr(self) -> str:
        sets = ", ".join(f"{c.name}: " + ("no tokens" if c.name in self._tokenless else f"{c.mode} m={c.m} layers="
                         f"{list(c.layers)}") + (f" decoder={d.kind}" if (d := self.decoder_config(c.name)) else "")
                         for c in self._configs.values())
        return f"blocks={self.num_blocks}, dim={self.dim}, active={self._active!r}, sets=[{sets}]"

    # ---- state_dict: the model's checkpoint stays exactly the base model's.
    def _save_to_state_dict(self, destination: dict[str, Any], prefix: str, keep_vars: bool) -> None:
        if prefix == "":  # tokens.state_dict() called directly: include the tokens
            super()._save_to_state_dict(destination, prefix, keep_vars)

    def _load_from_state_dict(self, state_dict: dict[str, Any], prefix: str, *args: Any, **kwargs: Any) -> None:
        if prefix == "":
            super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    # ------------------------------------------------------------- forward
    def forward(self, *args: Any, **kwargs: Any) -> None:
        raise RuntimeError("CalibrationTokens is not called directly; call the model it is attached to")

    def run_block(self, block: nn.Module, index: int, x: torch.Tensor, args: tuple[Any, ...], kwargs: dict[str, Any]) -> Any:
        """The patched forward of block `index`: append, run, strip.

        Args:
            x: the block's input sequence ``(B, N, F)``.
        Returns:
            The block's output with the original length N.
        """
        forward: TokenForward = block.__dict__["forward"]
        active = self._active if self._enabled else None
        if active is None:
            return forward.original(x, *args, **kwargs)
        if isinstance(active, str):
            return self._run_set(forward, active, x, args, kwargs)
        return self._run_mixed(forward, active, x, args, kwargs)

    def _run_mixed(
        self, forward: TokenForward, active: tuple[str | None, ...], x: torch.Tensor, args: tuple[Any, ...], kwargs: dict[str, Any]
    ) -> Any:
        if x.shape[0] != len(active):
            raise ValueError(
                f"use() was given {len(active)} per-sample selections but the batch has {x.shape[0]} "
                "samples; pass one entry per sample"
            )
        groups: dict[str | None, list[int]] = {}
        for i, name in enumerate(active):
            groups.setdefault(name, []).append(i)
        if len(groups) == 1:
            (name,) = groups
            return self._run_set(forward, name, x, args, kwargs)
        self._spec.check_split(args, kwargs, forward.block)
        outputs, order = [], []
        for name, rows in groups.items():
            index = torch.tensor(rows, device=x.device)
            out = self._run_set(forward, name, x.index_select(0, index), args, kwargs)
            if not isinstance(out, torch.Tensor):
                raise NotImplementedError(
                    f"{type(forward.block).__name__} returns {type(out).__name__}; mixed-camera batches "
                    "need blocks that return a tensor"
                )
            outputs.append(out)
            order.extend(rows)
        inverse = torch.empty(len(order), dtype=torch.long, device=x.device)
        inverse[torch.tensor(order, device=x.device)] = torch.arange(len(order), device=x.device)
        return torch.cat(outputs, dim=0).index_select(0, inverse)  # (B, N, F) in batch order

    def _run_set(self, forward: TokenForward, name: str | None, x: torch.Tensor, args: tuple[Any, ...], kwargs: dict[str, Any]) -> Any:
        index = forward.index
        cfg = self._configs.get(name) if name is not None else None
        if cfg is None or index not in cfg.layers or cfg.name in self._tokenless:
            return forward.original(x, *args, **kwargs)
        pos = cfg.layers.index(index)
        param = self[cfg.name]
        batch, length = x.shape[0], x.shape[1]
        if cfg.mode == "layerwise":
            tokens = param[pos].unsqueeze(0).expand(batch, -1, -1)  # (B, M, F)
        elif cfg.mode == "shared" or pos == 0:
            tokens = param[0].unsqueeze(0).expand(batch, -1, -1)
        else:
            tokens = self._carried(cfg, pos, batch, param)
        args, kwargs = self._spec.extend_args(args, kwargs, cfg.m, forward.block)
        out = forward.original(torch.cat([x, tokens.to(x.dtype)], dim=1), *args, **kwargs)  # (B, N+M, F)
        hidden = out if isinstance(out, torch.Tensor) else out[0]
        if cfg.mode == "single" and pos + 1 < len(cfg.layers):
            # Keyed by the producing block, not "the last one", so a block recomputed by
            # gradient checkpointing reads the same carried tokens as in the forward pass.
            self._carry[(cfg.name, index)] = hidden[:, length:]
        stripped = hidden[:, :length]
        return stripped if isinstance(out, torch.Tensor) else (stripped, *out[1:])

    def _carried(self, cfg: TokenSetConfig, pos: int, batch: int, param: torch.Tensor) -> torch.Tensor:
        previous = cfg.layers[pos - 1]
        carried = self._carry.get((cfg.name, previous))
        if carried is None or carried.shape[0] != batch:
            raise RuntimeError(
                f"single-mode set {cfg.name!r} reached block {cfg.layers[pos]} without the tokens of "
                f"block {previous}; the model must run its blocks in order within one forward pass"
            )
        if torch.is_grad_enabled() and param.requires_grad and not carried.requires_grad:
            raise RuntimeError(
                "single-mode tokens lose their gradient under reentrant gradient checkpointing; "
                "use use_reentrant=False (the timm and transformers default) or mode='layerwise'"
            )
        return carried

    # -------------------------------------------------------------- checks
    def _check_known(self, name: object) -> None:
        if name not in self._configs:
            raise KeyError(f"no token set named {name!r}; this model has {self.names}")

    def _check_free(self, name: str) -> None:
        if name in self._configs:
            raise ValueError(f"name={name!r} already names a token set on this model ({self.names}); pick another name")

    def _check_alive(self) -> None:
        if self._removed:
            raise RuntimeError("these calibration tokens were removed from their model; add new ones")


def get_calibration_tokens(model: nn.Module) -> CalibrationTokens | None:
    """The `CalibrationTokens` attached to `model`, or None."""
    found = model._modules.get(ATTR) if isinstance(model, nn.Module) else None
    return found if isinstance(found, CalibrationTokens) else None


def initial_values(cfg: TokenSetConfig, generator: torch.Generator | None = None) -> torch.Tensor:
    """A new set's starting values ``(L, M, F)`` float32: normal(0, ``init_std``) or zeros."""
    data = torch.zeros(cfg.shape, dtype=torch.float32)
    if cfg.init == "normal":
        data.normal_(0.0, cfg.init_std, generator=generator)
    return data
