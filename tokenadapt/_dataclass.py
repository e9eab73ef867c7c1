"""One strict ``from_dict`` for the library's frozen config dataclasses."""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

__all__ = ["strict_from_dict"]

T = TypeVar("T")


def strict_from_dict(cls: type[T], data: object, *, what: str, tuples: tuple[str, ...] = ()) -> T:
    """Build dataclass ``cls`` from ``data``, refusing unknown keys and non-dict input.

    Missing keys take the dataclass defaults (a missing required field is a clear error too).

    Args:
        cls: a dataclass type.
        data: a JSON-like dict of field values.
        what: how errors name the object, e.g. ``"training options"``.
        tuples: fields stored as JSON lists that the dataclass holds as tuples.

    >>> from dataclasses import dataclass
    >>> @dataclass(frozen=True)
    ... class C:
    ...     a: int = 1
    ...     b: tuple = ()
    >>> strict_from_dict(C, {"b": [1, 2]}, what="C options", tuples=("b",))
    C(a=1, b=(1, 2))
    >>> strict_from_dict(C, {"z": 0}, what="C options")
    Traceback (most recent call last):
    ValueError: C options have unknown keys ['z']; known: ['a', 'b']
    """
    if not isinstance(data, dict):
        raise ValueError(f"{what} must be a JSON object (a dict), got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = set(data) - set(fields)
    if unknown:
        raise ValueError(f"{what} have unknown keys {sorted(unknown)}; known: {sorted(fields)}")
    missing = [
        name for name, f in fields.items()
        if name not in data and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    ]
    if missing:
        raise ValueError(f"{what} lack the keys {missing}")
    values: dict[str, Any] = {}
    for key, value in data.items():
        if key in tuples and isinstance(value, list):
            value = tuple(value)
        values[key] = value
    return cls(**values)
