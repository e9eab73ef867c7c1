"""Run a model as the base model, with what it carries, or with a token file loaded for a while."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from tokenadapt.attach import load_calibration_tokens
from tokenadapt.models.base import DepthAdapter
from tokenadapt.tokens import CalibrationTokens, get_calibration_tokens

__all__ = ["base_model", "check_token_files", "with_token_file"]


def _attached(adapter: DepthAdapter) -> CalibrationTokens | None:
    return get_calibration_tokens(adapter.model)


@contextlib.contextmanager
def base_model(adapter: DepthAdapter) -> Iterator[None]:
    """Inside: the exact base model (tokens the model carries, if any, are disabled)."""
    tokens = _attached(adapter)
    with tokens.disabled() if tokens is not None else contextlib.nullcontext():
        yield


@contextlib.contextmanager
def with_token_file(adapter: DepthAdapter, path: str | os.PathLike[str], allow_other_model: bool = False) -> Iterator[Any]:
    """Inside: the model with the tokens of ``path`` loaded; afterwards they are removed again.

    ``allow_other_model``: load a file saved from another model class (see ``load_calibration_tokens``).
    """
    if _attached(adapter) is not None:
        raise ValueError(
            f"cannot load {str(path)!r}: the model already carries calibration tokens; call "
            "tokens.remove() first, or evaluate the attached tokens without passing token files"
        )
    # No blocks=: the backends find them, as when the file was written (files recorded "explicit"
    # before the recipe stopped passing blocks= hold the same blocks, and load the same).
    tokens = load_calibration_tokens(adapter.model, path, decoder=adapter.decoder_stages() or None,
                                     allow_other_model=allow_other_model)
    try:
        yield tokens
    finally:
        tokens.remove()


def check_token_files(paths: Any) -> list[Path]:
    """Token file paths as a list, each checked to exist (before any slow work starts)."""
    if paths is None:
        return []
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    files = [Path(p) for p in paths]
    for file in files:
        if not file.is_file():
            raise FileNotFoundError(f"token file {str(file)!r} does not exist; pass paths written by tokens.save()")
    return files
