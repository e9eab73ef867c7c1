"""The description of one set of calibration tokens, as a frozen dataclass.

The same dictionary (`TokenSetConfig.to_dict`) rides inside every token file's
metadata, so a file describes itself without any side-car JSON.
"""

from __future__ import annotations

import math
import re
from dataclasses import asdict, dataclass
from typing import Any, Literal, get_args

from ._dataclass import strict_from_dict

Mode = Literal["layerwise", "single", "shared"]
Init = Literal["normal", "zeros"]

MODES: tuple[str, ...] = get_args(Mode)
INITS: tuple[str, ...] = get_args(Init)
DEFAULT_M = 8  # tokens per block (paper: 8); every default of ``m`` in the library reads this

# Set names become parameter names and safetensors keys: keep them plain.
_NAME_PATTERN = re.compile(r"^[A-Za-z_][A-Za-z0-9_]{0,63}$")


def check_name(name: object, option: str = "name") -> str:
    """Return `name` if it is a valid token-set name, else raise naming `option` (the caller's keyword).

    >>> check_name("cam_b")
    'cam_b'
    """
    if not isinstance(name, str) or not _NAME_PATTERN.match(name):
        raise ValueError(
            f"{option}={name!r} is not a valid token-set name; use letters, digits and "
            "underscores, starting with a letter or underscore (at most 64 characters), "
            f"e.g. {option}='fisheye_a'"
        )
    return name


def normalize_layers(layers: object, num_blocks: int | None) -> tuple[int, ...]:
    """Turn the user's `layers` into sorted, unique, non-negative block indices.

    Args:
        layers: None (every block), an int, or a sequence of ints; negative
            indices count from the end, as in Python. An empty sequence (``[]`` or
            ``()``) is an error, never "every block".
        num_blocks: how many transformer blocks the model has; None checks only the
            types and duplicates (before the model is known) and returns the indices as given.

    >>> normalize_layers(None, 4)
    (0, 1, 2, 3)
    >>> normalize_layers([-1, 0], 4)
    (0, 3)
    """
    if layers is None:
        return tuple(range(num_blocks)) if num_blocks is not None else ()
    if isinstance(layers, bool) or not isinstance(layers, (int, list, tuple, range)):
        raise TypeError(
            f"layers={layers!r} has type {type(layers).__name__}; expected None, an int "
            "or a list of ints, e.g. layers=[0, 1, 2]"
        )
    items = [layers] if isinstance(layers, int) else list(layers)
    if not items:
        raise ValueError(f"layers={layers!r} selects no block; pass None for every block or a non-empty list")
    out = []
    for item in items:
        if isinstance(item, bool) or not isinstance(item, int):
            raise TypeError(f"layers={layers!r} contains {item!r}; every entry must be an int")
        if num_blocks is None:
            out.append(item)
            continue
        if not -num_blocks <= item < num_blocks:
            raise ValueError(
                f"layers={list(items)} has {item}, out of range for a {num_blocks}-block model; "
                f"use indices in [{-num_blocks}, {num_blocks})"
            )
        out.append(item % num_blocks)
    if len(set(out)) != len(out):
        raise ValueError(f"layers={list(items)} names a block twice; list each block once")
    return tuple(sorted(out)) if num_blocks is not None else tuple(out)


def check_token_options(
    name: object, mode: object, m: object, init: object, init_std: object, name_option: str = "name"
) -> None:
    """Validate the options of a token set that do not depend on the model.

    `TokenSetConfig` calls this, and so does every front end that takes these options
    (``TrainConfig``, the CLI), so a bad value fails before any model is touched, with one message.

    >>> check_token_options("a", "layerwise", 0, "normal", 0.02)
    Traceback (most recent call last):
    ValueError: m=0; expected an int >= 1 (tokens per block)

    `name_option` is the keyword the caller's user wrote the name under (``TrainConfig``: ``set_name``).
    """
    check_name(name, name_option)
    if mode not in MODES:
        raise ValueError(f"mode={mode!r} is not a mode; use one of {list(MODES)}")
    if init not in INITS:
        raise ValueError(f"init={init!r} is not an init; use one of {list(INITS)}")
    if isinstance(m, bool) or not isinstance(m, int) or m < 1:
        raise ValueError(f"m={m!r}; expected an int >= 1 (tokens per block)")
    if (
        isinstance(init_std, bool)
        or not isinstance(init_std, (int, float))
        or not math.isfinite(init_std)
        or not 0 <= init_std <= 10
    ):
        raise ValueError(f"init_std={init_std!r}; expected a finite float in [0, 10] (the paper's scale is 0.02)")


@dataclass(frozen=True)
class TokenSetConfig:
    """What one named set of calibration tokens is.

    Attributes:
        name: the set's name (also its safetensors key).
        mode: ``layerwise``: a unique ``(M, F)`` set per selected block (paper
            Sec. 3.1); ``single``: one set enters the first selected block and its
            outputs are carried on into the next selected blocks (paper Table 4,
            "Single Token"); ``shared``: one set re-appended at every selected
            block (supplement, "Same token added").
        layers: selected block indices, sorted, non-negative.
        m: tokens per block (M).
        dim: token width (F), the model's embedding dimension.
        num_blocks: how many blocks the model has (checked on load).
        init: how the tokens were initialized (``normal`` with ``init_std``, or ``zeros``).
        init_std: standard deviation for ``normal`` init.
    """

    name: str
    mode: Mode
    layers: tuple[int, ...]
    m: int
    dim: int
    num_blocks: int
    init: Init = "normal"
    init_std: float = 0.02

    def __post_init__(self) -> None:
        check_token_options(self.name, self.mode, self.m, self.init, self.init_std)
        for field_name in ("dim", "num_blocks"):
            value = getattr(self, field_name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{field_name}={value!r}; expected an int >= 1")
        # layers may arrive as the user gave them (None, an int, a list): normalized here, once.
        object.__setattr__(self, "layers", normalize_layers(self.layers, self.num_blocks))
        object.__setattr__(self, "init_std", float(self.init_std))

    @property
    def num_slots(self) -> int:
        """Leading size L of the stored tensor: one slot per block, or 1 when shared/single."""
        return len(self.layers) if self.mode == "layerwise" else 1

    @property
    def shape(self) -> tuple[int, int, int]:
        """Shape ``(L, M, F)`` of the stored token tensor."""
        return (self.num_slots, self.m, self.dim)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict; `from_dict` inverts it."""
        out = asdict(self)
        out["layers"] = list(self.layers)
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TokenSetConfig:
        """Build from `to_dict` output, rejecting unknown or missing keys.

        >>> c = TokenSetConfig("a", "layerwise", (0, 1), 4, 8, 2)
        >>> TokenSetConfig.from_dict(c.to_dict()) == c
        True
        """
        if isinstance(data, dict) and not isinstance(data.get("layers"), list):
            raise ValueError(f"token-set config layers={data.get('layers')!r}; expected a list of ints")
        return strict_from_dict(cls, data, what="token-set configs", tuples=("layers",))
