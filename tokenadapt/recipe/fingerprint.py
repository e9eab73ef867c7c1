"""What a training run was started on, so that ``--resume`` can refuse a different one.

A run's checkpoint records `run_fingerprint(model, data)`; a resume computes it again and
`describe_difference(saved, now)` names what changed: files added, removed or modified, a
different dataset length or first items, another model class, other config entries, other weights.

- **data**: a dataset that lists its files (any attribute holding a list of paths, e.g.
  `ImageFolder.files`, `DepthDataset.images`) is fingerprinted by each file's path under the
  dataset's ``root``, size and modification time (``stat`` only: cheap on any size). Any other
  dataset by its length and a SHA-256 of its first `SAMPLED_ITEMS` items (tensors by dtype,
  shape and bytes). A dataset may define ``fingerprint() -> dict`` (JSON values) to say it itself,
  e.g. one whose items are random.
- **model**: its class, its ``config`` (a Hugging Face model's ``to_dict()``, without the fields
  that record where and by which version it was saved), and a SHA-256 over every parameter and
  buffer except the calibration tokens (name, dtype, shape, bytes). Take it before training
  moves the weights (full fine-tuning), i.e. when the run starts.

Everything is JSON-serialisable (a checkpoint stores it as text).
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import torch
from torch import nn

from tokenadapt.models.base import DepthAdapter
from tokenadapt.tokens import ATTR, get_calibration_tokens

__all__ = ["SAMPLED_ITEMS", "data_fingerprint", "describe_difference", "model_fingerprint", "run_fingerprint"]

SAMPLED_ITEMS = 4  # items hashed for a dataset without files
_CONFIG_NOISE = ("_name_or_path", "transformers_version", "_commit_hash", "torch_dtype", "dtype", "_attn_implementation",
                 "_attn_implementation_autoset")
_LISTED = 5  # names shown per kind of difference


def run_fingerprint(model: nn.Module, data: Any) -> dict[str, Any]:
    """``{"data": data_fingerprint(data), "model": model_fingerprint(model)}``."""
    return {"data": data_fingerprint(data), "model": model_fingerprint(model)}


def data_fingerprint(data: Any) -> dict[str, Any]:
    """The training data's identity (see the module docstring).

    Args:
        data: a dataset, or a folder path (its files, recursively).

    Returns:
        ``{"kind": "files", "count", "bytes", "files": [[name, size, mtime_ns], ...]}``,
        ``{"kind": "items", "type", "count", "sampled", "sha256"}`` or ``{"kind": "own", ...}``.
    """
    if isinstance(data, (str, os.PathLike)):
        root = Path(data)
        return _files_fingerprint(sorted(p for p in root.rglob("*") if p.is_file()), root)
    inner = data
    while (not _listed_files(inner) and hasattr(inner, "dataset") and not hasattr(inner, "indices")
           and not hasattr(inner, "fingerprint")):
        inner = inner.dataset  # a view (as_image_dataset's): its data is the wrapped one's; a Subset is not
    own = getattr(inner, "fingerprint", None)
    if callable(own):
        return {"kind": "own", "type": type(inner).__name__, "value": own()}
    files = _listed_files(inner)
    if files:
        root = getattr(inner, "root", None)
        return _files_fingerprint(files, Path(root) if root is not None else None)
    return _items_fingerprint(data)


def _listed_files(data: Any) -> list[Path]:
    """Every path in the dataset's list-of-paths attributes (images, depth, masks ...), in order."""
    found: list[Path] = []
    for value in vars(data).values() if hasattr(data, "__dict__") else ():
        if isinstance(value, list) and value and all(isinstance(v, Path) for v in value):
            found += value
    return found


def _files_fingerprint(files: list[Path], root: Path | None) -> dict[str, Any]:
    entries = []
    for file in files:
        stat = file.stat()
        name = file.relative_to(root).as_posix() if root is not None and file.is_relative_to(root) else str(file)
        entries.append([name, stat.st_size, stat.st_mtime_ns])
    return {"kind": "files", "count": len(entries), "bytes": sum(e[1] for e in entries), "files": entries}


def _items_fingerprint(data: Any) -> dict[str, Any]:
    count = len(data)
    digest = hashlib.sha256()
    sampled = min(count, SAMPLED_ITEMS)
    for index in range(sampled):
        _hash_value(digest, data[index])
    return {"kind": "items", "type": type(data).__name__, "count": count, "sampled": sampled,
            "sha256": digest.hexdigest()}


def _hash_value(digest: Any, value: Any) -> None:
    if isinstance(value, torch.Tensor):
        _hash_tensor(digest, value)
    elif isinstance(value, dict):
        for key in sorted(value, key=str):
            digest.update(f"<{key!s}>".encode())
            _hash_value(digest, value[key])
    elif isinstance(value, (list, tuple)):
        digest.update(f"[{len(value)}".encode())
        for item in value:
            _hash_value(digest, item)
    elif hasattr(value, "__array__"):
        _hash_tensor(digest, torch.as_tensor(value))
    else:
        digest.update(repr(value).encode())


def _hash_tensor(digest: Any, tensor: torch.Tensor) -> None:
    flat = tensor.detach().cpu().contiguous()
    digest.update(f"{flat.dtype}{tuple(flat.shape)}".encode())
    digest.update(flat.reshape(-1).view(torch.uint8).numpy() if flat.numel() else b"")  # the buffer, no copy


def model_fingerprint(model: nn.Module) -> dict[str, Any]:
    """The base model's identity: class, config and a SHA-256 of its weights (tokens left out).

    Args:
        model: the model, or a `DepthAdapter` (its ``.model`` is taken).
    """
    model = model.model if isinstance(model, DepthAdapter) else model
    tokens = get_calibration_tokens(model)
    skip = {id(t) for t in tokens.parameters()} if tokens is not None else set()
    digest = hashlib.sha256()
    count = 0
    for name, tensor in [*model.named_parameters(), *model.named_buffers()]:
        if id(tensor) in skip or name.startswith(f"{ATTR}."):
            continue
        digest.update(name.encode())
        _hash_tensor(digest, tensor)
        count += tensor.numel()
    return {"class": f"{type(model).__module__}.{type(model).__qualname__}", "config": _config(model),
            "parameters": count, "sha256": digest.hexdigest()}


def _config(model: nn.Module) -> dict[str, Any] | None:
    config = getattr(model, "config", None)
    as_dict = getattr(config, "to_dict", None)
    if not callable(as_dict):
        return None
    values = {k: v for k, v in as_dict().items() if k not in _CONFIG_NOISE}
    return json.loads(json.dumps(values, default=str))  # plain JSON values, as stored


def describe_difference(saved: dict[str, Any], now: dict[str, Any]) -> list[str]:
    """What differs between two `run_fingerprint` (or two `data_fingerprint` / `model_fingerprint`)
    results, one phrase per difference; ``[]`` when they match.

    >>> a = {"kind": "files", "count": 1, "bytes": 3, "files": [["x.png", 3, 1]]}
    >>> describe_difference(a, {**a, "count": 2, "bytes": 5, "files": [["x.png", 3, 1], ["y.png", 2, 1]]})
    ['the data has 1 file(s) more: y.png']
    """
    if "data" in saved or "model" in saved:
        found = []
        for part in ("data", "model"):
            if part in saved and part in now:
                found += describe_difference(saved[part], now[part])
        return found
    if "kind" in saved:
        return _data_difference(saved, now)
    return _model_difference(saved, now)


def _data_difference(saved: dict[str, Any], now: dict[str, Any]) -> list[str]:
    if saved.get("kind") != now.get("kind"):
        return [f"the data was {_what(saved)} and is now {_what(now)}"]
    if saved["kind"] == "files":
        return _file_difference(saved["files"], now["files"])
    if saved["kind"] == "own":
        return [] if saved == now else [f"the data's own fingerprint ({saved['type']}) changed"]
    found = []  # the class is recorded, not compared: a wrapper around the same items is the same data
    if saved["count"] != now["count"]:
        found.append(f"the data had {saved['count']} items and has {now['count']}")
    if saved["sha256"] != now["sha256"]:
        found.append(f"the data's first {min(saved['sampled'], now['sampled'])} item(s) differ")
    return found


def _what(data: dict[str, Any]) -> str:
    return f"{data.get('count')} files" if data.get("kind") == "files" else f"a {data.get('type')}"


def _file_difference(saved: list[list[Any]], now: list[list[Any]]) -> list[str]:
    before = {name: (size, mtime) for name, size, mtime in saved}
    after = {name: (size, mtime) for name, size, mtime in now}
    found = []
    added = [n for n in after if n not in before]
    gone = [n for n in before if n not in after]
    resized = [n for n in after if n in before and after[n][0] != before[n][0]]
    touched = [n for n in after if n in before and after[n][0] == before[n][0] and after[n][1] != before[n][1]]
    for names, what in ((added, "file(s) more"), (gone, "file(s) fewer"), (resized, "file(s) of another size"),
                        (touched, "file(s) modified since (same size, another modification time)")):
        if names:
            shown = ", ".join(names[:_LISTED]) + (f" and {len(names) - _LISTED} more" if len(names) > _LISTED else "")
            found.append(f"the data has {len(names)} {what}: {shown}")
    return found


def _model_difference(saved: dict[str, Any], now: dict[str, Any]) -> list[str]:
    if saved.get("class") != now.get("class"):
        return [f"the model was a {saved.get('class')} and is now a {now.get('class')}"]
    found = []
    old, new = saved.get("config") or {}, now.get("config") or {}
    keys = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
    if keys:
        shown = ", ".join(f"{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in keys[:_LISTED])
        found.append(f"the model's config differs in {len(keys)} entr{'y' if len(keys) == 1 else 'ies'} ({shown})")
    if saved.get("sha256") != now.get("sha256"):
        found.append(f"the model's weights differ (SHA-256 {str(saved.get('sha256'))[:12]}... -> "
                     f"{str(now.get('sha256'))[:12]}...)")
    return found
