"""Which adapter a model gets: `adapter_for`, `as_adapter`, `registered_adapters`, `load_depth_model`.

Importing this module imports the built-in adapters (they register themselves with
`tokenadapt.models.base.register_adapter`), so the lookup always sees them.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch
from torch import nn

from tokenadapt.models import depth_pro as _builtin_depth_pro  # noqa: F401  (the built-in adapters register on import)
from tokenadapt.models import hf as _builtin_hf  # noqa: F401
from tokenadapt.models.base import DepthAdapter, OutputKind, adapter_registry

__all__ = ["adapter_for", "as_adapter", "load_depth_model", "registered_adapters"]


def registered_adapters() -> dict[str, type[DepthAdapter]]:
    """A copy of the registry: model class name -> adapter class.

    >>> "DepthAnythingForDepthEstimation" in registered_adapters()
    True
    """
    return adapter_registry()


def adapter_for(model: nn.Module, **overrides: Any) -> DepthAdapter:
    """The registered adapter for ``model``, matched on its class name or a base class's name.

    Args:
        model: the depth model.
        **overrides: constructor arguments to replace the family defaults (``patch_size``,
            ``mean``, ``std``, ``output_kind``); ``None`` values are ignored.

    Raises:
        TypeError: no adapter is registered; the message names the class and the supported ones.
    """
    registry = adapter_registry()
    for klass in type(model).__mro__:
        if klass.__name__ in registry:
            kwargs = {k: v for k, v in overrides.items() if v is not None}
            return registry[klass.__name__].from_model(model, **kwargs)
    raise TypeError(
        f"no depth adapter is registered for {type(model).__name__}; supported: "
        f"{', '.join(sorted(registry))}. For your own model use "
        "tokenadapt.models.GenericAdapter(model, forward=..., blocks=..., patch_size=...), "
        "or register one with @register_adapter"
    )


def as_adapter(model: DepthAdapter | nn.Module | str) -> DepthAdapter:
    """Accept an adapter, a model (see :func:`adapter_for`) or a local checkpoint directory."""
    if isinstance(model, DepthAdapter):
        return model
    if isinstance(model, nn.Module):
        return adapter_for(model)
    if isinstance(model, (str, bytes)) or hasattr(model, "__fspath__"):
        return load_depth_model(model)
    raise TypeError(
        f"expected a DepthAdapter, a torch.nn.Module or a checkpoint directory, got {type(model).__name__}"
    )


def _require_transformers() -> Any:
    try:
        import transformers
    except ImportError as err:  # pragma: no cover - exercised only without the extra
        raise ImportError(
            "loading Hugging Face depth models needs transformers; install it with "
            "pip install 'tokenadapt[hf]'"
        ) from err
    return transformers


def _normalization(path: Path) -> dict[str, tuple[float, float, float]]:
    file = path / "preprocessor_config.json"
    if not file.is_file():
        return {}
    config = json.loads(file.read_text())
    found = {k: tuple(float(v) for v in config[f"image_{k}"])
             for k in ("mean", "std") if isinstance(config.get(f"image_{k}"), list)}
    return found  # type: ignore[return-value]


def load_depth_model(
    path: str | os.PathLike[str],
    *,
    device: torch.device | str | None = None,
    dtype: torch.dtype | None = None,
    output_kind: OutputKind | None = None,
) -> DepthAdapter:
    """Load a Hugging Face depth checkpoint from a local directory (never the hub) as an adapter.

    The model is put in eval mode. Input normalization comes from ``preprocessor_config.json``
    when the directory has one, else from the model family's defaults.

    Args:
        path: a directory written by ``save_pretrained`` (``config.json`` and weights).
        device: where to put the model; ``None`` leaves it on the CPU.
        dtype: parameter dtype, e.g. ``torch.float16``; ``None`` keeps the checkpoint's.
        output_kind: override the adapter's ``"disparity"`` / ``"depth"`` (e.g. for a DPT
            checkpoint fine-tuned to metric depth).

    Raises:
        FileNotFoundError: ``path`` is not a directory with a ``config.json``.
        ImportError: transformers is missing (install ``tokenadapt[hf]``).
    """
    root = Path(path)
    if not (root / "config.json").is_file():
        raise FileNotFoundError(
            f"{str(path)!r} is not a model directory with a config.json; tokenadapt loads checkpoints "
            "only from disk. Download one first, e.g. `hf download depth-anything/Depth-Anything-V2-Small-hf "
            "--local-dir ./da2-small`, and pass that directory"
        )
    transformers = _require_transformers()
    model = transformers.AutoModelForDepthEstimation.from_pretrained(
        str(root), local_files_only=True, **({"dtype": dtype} if dtype is not None else {})
    )
    model.eval()
    if device is not None:
        model.to(device)
    return adapter_for(model, output_kind=output_kind, **_normalization(root))
