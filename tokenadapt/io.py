"""The token file: safetensors tensors ``[L, M, F]`` per set, plus self-describing JSON.

Layout (format version 2; version-1 files, which have no decoder adapters, still load):

- one tensor per set, keyed by the set's name, shape ``(L, M, F)`` where L is the
  number of selected blocks (layerwise) or 1 (single / shared). Tokens are
  indexed by layer, never by module path: module paths change between library
  versions, block indices do not. A set without tokens (a decoder adapter only)
  has no such tensor.
- a set's decoder adapter (`tokenadapt.decoder`), keyed ``decoder.<set>.<key>``:
  ``decoder.<set>.affine`` ``(2, sum C)`` (scales, shifts), or ``decoder.<set>.lora.<i>.A``
  ``(r, in, kh, kw)`` / ``(r, in)`` and ``.B`` for the i-th LoRA layer, layers named by stage
  index and position inside the stage (the set's ``decoder`` header entry), never by module path.
- safetensors metadata ``{"format": "tokenadapt.calibration_tokens",
  "tokenadapt": <JSON>}`` where the JSON holds ``format_version``,
  ``tokenadapt_version``, ``model_class``, ``family``, ``num_blocks``, ``dim``,
  ``sets`` (each set's `TokenSetConfig` plus its ``dtype``, ``tokens`` (false for a set
  without tokens) and ``decoder`` (its `DecoderConfig`, or null)) and ``user`` (the
  caller's metadata).

Loading parses the header with the standard library first (bounds, dtypes,
offsets) before handing the bytes to safetensors, so a corrupt or hostile file
fails with `TokenFileError` and never executes code (there is no pickle here).
"""

from __future__ import annotations

import json
import math
import os
import struct
from collections.abc import Callable
from os import PathLike
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from ._atomic import atomic_write
from ._version import __version__
from .config import TokenSetConfig
from .decoder import DecoderConfig, decoder_shapes

__all__ = [
    "DECODER_PREFIX",
    "FORMAT",
    "FORMAT_VERSION",
    "READABLE_VERSIONS",
    "TokenFileError",
    "class_name",
    "read_metadata",
    "read_token_file",
    "write_token_file",
]

FORMAT = "tokenadapt.calibration_tokens"
FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)
DECODER_PREFIX = "decoder."
MAX_USER_METADATA = 2048  # bytes of JSON; keeps a file within payload + 4 KiB
_MAX_HEADER = 1 << 20
_DTYPES = {"F32": (torch.float32, 4), "F16": (torch.float16, 2), "BF16": (torch.bfloat16, 2), "F64": (torch.float64, 8)}
_DTYPE_NAMES = {v[0]: k for k, v in _DTYPES.items()}
_SET_DTYPES = sorted(str(v[0]).removeprefix("torch.") for v in _DTYPES.values())  # a set entry's "dtype"


class TokenFileError(ValueError):
    """A file that is not a valid tokenadapt token file (corrupt, truncated, foreign)."""


def class_name(obj: object) -> str:
    """``module.QualName`` of `obj`'s class: the ``model_class`` a token file records and load compares."""
    return f"{type(obj).__module__}.{type(obj).__qualname__}"


def write_token_file(
    path: str | PathLike[str],
    tensors: dict[str, torch.Tensor],
    configs: dict[str, TokenSetConfig],
    *,
    model_class: str,
    family: str,
    metadata: dict[str, Any] | None = None,
    decoders: dict[str, tuple[DecoderConfig, dict[str, torch.Tensor]]] | None = None,
) -> int:
    """Write token sets to `path` atomically (temp file in the same folder, then rename).

    Args:
        path: the target file, e.g. ``fisheye.safetensors``; its folder must exist.
        tensors: ``{set name: (L, M, F) tensor}``; a set without tokens has none.
        configs: ``{set name: TokenSetConfig}``, one per set.
        model_class: ``module.QualName`` of the model the tokens belong to.
        family: the backend that found its blocks.
        metadata: the caller's JSON-serialisable metadata (at most 2 KiB).
        decoders: ``{set name: (DecoderConfig, {key: tensor})}`` for sets with a decoder adapter.

    Returns:
        The file size in bytes.
    """
    path = Path(path)
    if not path.parent.is_dir():
        raise FileNotFoundError(f"cannot save to {str(path)!r}: folder {str(path.parent)!r} does not exist; create it first")
    if path.is_dir():
        raise IsADirectoryError(f"cannot save to {str(path)!r}: it is a folder; give a file name like fisheye.safetensors")
    decoders = dict(decoders or {})
    if not configs:
        raise ValueError("there are no token sets to save; add one with add_calibration_tokens first")
    for name in configs:
        if name not in tensors and name not in decoders:
            raise ValueError(f"set {name!r} has neither tokens nor a decoder adapter to save")
    user = _check_user_metadata(metadata)
    cpu = {name: t.detach().to("cpu").contiguous() for name, t in tensors.items()}
    for name, (_, parts) in decoders.items():
        cpu.update({f"{DECODER_PREFIX}{name}.{key}": t.detach().to("cpu").contiguous() for key, t in parts.items()})
    for name, tensor in cpu.items():
        if not torch.isfinite(tensor).all():
            raise ValueError(
                f"token set {name!r} holds NaN or infinite values; nothing was written. Its training "
                "diverged: lower the learning rate or reload the last good file"
            )
    any_config = next(iter(configs.values()))
    header = {
        "format_version": FORMAT_VERSION,
        "tokenadapt_version": __version__,
        "model_class": model_class,
        "family": family,
        "num_blocks": any_config.num_blocks,
        "dim": any_config.dim,
        "sets": {name: _set_entry(name, configs[name], cpu, decoders) for name in configs},
        "user": user,
    }
    data = st_save(cpu, metadata={"format": FORMAT, "tokenadapt": json.dumps(header, sort_keys=True)})
    atomic_write(path, lambda handle: handle.write(data))
    return len(data)


def _set_entry(
    name: str, cfg: TokenSetConfig, cpu: dict[str, torch.Tensor], decoders: dict[str, tuple[DecoderConfig, Any]]
) -> dict[str, Any]:
    decoder = decoders.get(name)
    dtype = cpu[name].dtype if name in cpu else next(iter(decoder[1].values())).dtype  # type: ignore[index]
    return {**cfg.to_dict(), "dtype": str(dtype).removeprefix("torch."), "tokens": name in cpu,
            "decoder": decoder[0].to_dict() if decoder is not None else None}


def _check_user_metadata(metadata: dict[str, Any] | None) -> dict[str, Any]:
    if metadata is None:
        return {}
    if not isinstance(metadata, dict) or not all(isinstance(k, str) for k in metadata):
        raise TypeError(f"metadata must be a dict with str keys, got {metadata!r}")
    try:
        text = json.dumps(metadata, sort_keys=True, allow_nan=False)
    except (TypeError, ValueError) as err:
        raise TypeError(f"metadata must be JSON-serialisable (str, numbers, lists, dicts): {err}") from None
    if len(text.encode()) > MAX_USER_METADATA:
        raise ValueError(
            f"metadata is {len(text.encode())} bytes of JSON; at most {MAX_USER_METADATA} are stored in a "
            "token file. Keep large records (logs, configs) in a separate file and store its name"
        )
    return metadata


def read_token_file(path: str | PathLike[str]) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """Parse and validate a token file without touching any model.

    Returns:
        ``(header, tensors)``: the ``tokenadapt`` JSON header (with ``sets``
        turned into `TokenSetConfig` objects, plus ``has_tokens`` ``{set: bool}`` and
        ``decoders`` ``{set: DecoderConfig | None}``) and the tensors by key (set name, or
        ``decoder.<set>.<key>``).

    Raises:
        FileNotFoundError: no such file.
        TokenFileError: the file is not a valid token file.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"token file {str(path)!r} does not exist (or is not a file)")
    # The header is parsed and bounded before the body is read: a huge junk file is refused
    # after reading at most 1 MiB of it.
    with path.open("rb") as handle:
        file_size = os.fstat(handle.fileno()).st_size
        prefix = handle.read(8)
        if len(prefix) < 8:
            raise TokenFileError(f"{path}: {file_size} bytes is too short for a safetensors file (truncated?)")
        (size,) = struct.unpack("<Q", prefix)
        if size > _MAX_HEADER:
            raise TokenFileError(
                f"{path}: the safetensors header claims {size} bytes; token file headers are under "
                f"{_MAX_HEADER} bytes (not a token file, or corrupt)"
            )
        if size > file_size - 8:
            raise TokenFileError(f"{path}: header length {size} does not fit in a {file_size}-byte file (truncated?)")
        meta = _parse_safetensors_header(handle.read(size), file_size - 8 - size, path)
        handle.seek(0)
        data = handle.read()
    try:
        tensors = st_load(data)
    except Exception as err:  # safetensors raises its own error types
        raise TokenFileError(f"{path}: safetensors could not read the file: {err}") from None
    header = _parse_tokenadapt_header(meta, path)
    described: set[str] = set()
    for name, cfg in header["sets"].items():
        if header["has_tokens"][name]:
            tensor = tensors.get(name)
            if tensor is None:
                raise TokenFileError(f"{path}: set {name!r} is described but its tensor is missing")
            if tuple(tensor.shape) != cfg.shape:
                raise TokenFileError(f"{path}: set {name!r} has shape {tuple(tensor.shape)}; its config says {cfg.shape}")
            described.add(name)
        decoder = header["decoders"][name]
        if decoder is not None:
            for key, shape in decoder_shapes(decoder).items():
                full = f"{DECODER_PREFIX}{name}.{key}"
                if full not in tensors or tuple(tensors[full].shape) != shape:
                    found = tuple(tensors[full].shape) if full in tensors else "missing"
                    raise TokenFileError(f"{path}: set {name!r} decoder tensor {key!r} is {found}; its config says {shape}")
                described.add(full)
    for name in described:
        if not torch.isfinite(tensors[name]).all():
            raise TokenFileError(f"{path}: tensor {name!r} contains NaN or infinite values")
    extra = set(tensors) - described
    if extra:
        raise TokenFileError(f"{path}: tensors {sorted(extra)} are not described in the metadata")
    return header, tensors


def _parse_safetensors_header(raw: bytes, body: int, path: Path) -> dict[str, str]:
    """Check the safetensors framing by hand (`raw`: the header bytes, `body`: the bytes after it).

    Returns:
        The header's ``__metadata__``.
    """
    try:
        header = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise TokenFileError(f"{path}: the safetensors header is not valid JSON (corrupt or not safetensors)") from None
    if not isinstance(header, dict):
        raise TokenFileError(f"{path}: the safetensors header is not a JSON object")
    meta = header.pop("__metadata__", None)
    end_max = 0
    for name, entry in header.items():
        if not isinstance(entry, dict) or set(entry) != {"dtype", "shape", "data_offsets"}:
            raise TokenFileError(f"{path}: tensor entry {name!r} is malformed")
        dtype, shape, offsets = entry["dtype"], entry["shape"], entry["data_offsets"]
        if dtype not in _DTYPES:
            raise TokenFileError(f"{path}: tensor {name!r} has dtype {dtype!r}; expected one of {sorted(_DTYPES)}")
        ndims = range(1, 5) if name.startswith(DECODER_PREFIX) else (3,)
        if not (isinstance(shape, list) and len(shape) in ndims and all(type(s) is int and 0 < s < 1 << 24 for s in shape)):
            raise TokenFileError(f"{path}: tensor {name!r} has shape {shape!r}; expected [L, M, F] of positive ints")
        if not (isinstance(offsets, list) and len(offsets) == 2 and all(type(o) is int for o in offsets)):
            raise TokenFileError(f"{path}: tensor {name!r} has data_offsets {offsets!r}")
        start, end = offsets
        numel = math.prod(shape)
        if not 0 <= start <= end <= body or end - start != numel * _DTYPES[dtype][1]:
            raise TokenFileError(f"{path}: tensor {name!r} points outside the file's {body} data bytes (truncated?)")
        end_max = max(end_max, end)
    if end_max != body:
        raise TokenFileError(f"{path}: the file has {body} data bytes but its tensors use {end_max} (truncated or padded)")
    if not isinstance(meta, dict) or meta.get("format") != FORMAT or not isinstance(meta.get("tokenadapt"), str):
        raise TokenFileError(
            f"{path}: this safetensors file is not a tokenadapt token file (no '{FORMAT}' metadata); "
            "token files are written by CalibrationTokens.save"
        )
    return meta


def _parse_tokenadapt_header(meta: dict[str, str], path: Path) -> dict[str, Any]:
    try:
        header = json.loads(meta["tokenadapt"])
    except json.JSONDecodeError:
        raise TokenFileError(f"{path}: the tokenadapt metadata is not valid JSON") from None
    if not isinstance(header, dict):
        raise TokenFileError(f"{path}: the tokenadapt metadata is {_shape_of(header)}; expected a JSON object "
                             "(the file is corrupt or was not written by tokenadapt)")
    required = {"format_version", "num_blocks", "dim", "sets", "model_class"}
    if not required <= set(header):
        raise TokenFileError(f"{path}: the tokenadapt metadata lacks {sorted(required - set(header))}")
    version = header["format_version"]
    if type(version) is not int or version not in READABLE_VERSIONS:
        raise TokenFileError(
            f"{path}: format_version {version!r}; this tokenadapt {__version__} reads "
            f"versions {list(READABLE_VERSIONS)}. Upgrade tokenadapt"
        )
    _check_fields(header, path)
    sets = header["sets"]
    if not isinstance(sets, dict) or not sets:
        raise TokenFileError(f"{path}: the tokenadapt metadata has sets={_short(sets)}; expected a non-empty JSON "
                             "object {set name: config} (the file describes no token sets)")
    configs, has_tokens, decoders = {}, {}, {}
    for name, raw in sets.items():
        if not isinstance(raw, dict):
            raise TokenFileError(f"{path}: set {name!r} config is {_shape_of(raw)}; expected a JSON object")
        raw = dict(raw)
        if raw.get("dtype", "float32") not in _SET_DTYPES:
            raise TokenFileError(f"{path}: set {name!r} has dtype {raw['dtype']!r}; expected one of {_SET_DTYPES}")
        raw.pop("dtype", None)
        has_tokens[name] = raw.pop("tokens", True)
        decoders[name] = _parse_decoder(raw.pop("decoder", None), name, path)
        if has_tokens[name] is not True and (has_tokens[name] is not False or decoders[name] is None):
            raise TokenFileError(f"{path}: set {name!r} has tokens={has_tokens[name]!r} (a set without tokens "
                                 "needs a decoder adapter)")
        try:
            cfg = TokenSetConfig.from_dict(raw)
        except (TypeError, ValueError) as err:
            raise TokenFileError(f"{path}: set {name!r} has an invalid config: {err}") from None
        for key, want in (("name", name), ("dim", header["dim"]), ("num_blocks", header["num_blocks"])):
            if getattr(cfg, key) != want:
                raise TokenFileError(f"{path}: set {name!r} has {key}={getattr(cfg, key)!r} but the file header says "
                                     f"{want!r} (corrupt metadata)")
        configs[name] = cfg
    return {**header, "sets": configs, "has_tokens": has_tokens, "decoders": decoders}


def _check_fields(header: dict[str, Any], path: Path) -> None:
    """The header's scalar fields have their types (``family``, ``tokenadapt_version``, ``user`` may be absent)."""
    expected: dict[str, tuple[str, Callable[[Any], bool]]] = {
        "num_blocks": ("an int >= 1", lambda v: type(v) is int and v >= 1),
        "dim": ("an int >= 1", lambda v: type(v) is int and v >= 1),
        "model_class": ("a class name (a string)", lambda v: isinstance(v, str) and v != ""),
        "family": ("a backend name (a string)", lambda v: isinstance(v, str)),
        "tokenadapt_version": ("a version string", lambda v: isinstance(v, str)),
        "user": ("a JSON object (the metadata given to save)", lambda v: v is None or isinstance(v, dict)),
    }
    for key, (what, ok) in expected.items():
        if key in header and not ok(header[key]):
            raise TokenFileError(f"{path}: the tokenadapt metadata has {key}={_short(header[key])}; expected {what} "
                                 "(the file is corrupt or was not written by tokenadapt)")


def _shape_of(value: object) -> str:
    """What a JSON value is, for a message: ``a list [[1]]``, ``a number 5``."""
    kinds = {dict: "an object", list: "a list", str: "a string", bool: "a boolean", int: "a number", float: "a number"}
    return "null" if value is None else f"{kinds.get(type(value), type(value).__name__)} {_short(value)}"


def _short(value: object) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _parse_decoder(raw: object, name: str, path: Path) -> DecoderConfig | None:
    if raw is None:
        return None
    try:
        return DecoderConfig.from_dict(raw)  # type: ignore[arg-type]
    except (TypeError, ValueError) as err:
        raise TokenFileError(f"{path}: set {name!r} has an invalid decoder adapter config: {err}") from None


def read_metadata(path: str | PathLike[str]) -> dict[str, Any]:
    """The user metadata stored in a token file (what ``save(metadata=...)`` got)."""
    header, _ = read_token_file(path)
    return dict(header.get("user") or {})
