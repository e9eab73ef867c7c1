"""How a block's forward is replaced and restored.

We replace ``forward`` on the block *instance* (an instance attribute shadows the
class method) rather than wrapping the block in a new module or registering a
forward hook. Wrapping changes module paths and state-dict keys; hooks, and the
hooks transformers >= 5 uses to record hidden states, would see the sequence with
the tokens still in it. With the instance forward replaced, everything outside
the block, hooks included, sees the original sequence length.

The replacement is a small callable object (not a bound method) so the patched
model survives `copy.deepcopy` and `pickle` with the tokens still attached.

Some blocks compute something sized by the sequence *inside* themselves (a
relative-position bias, the attention map they return). A backend handles those
with `Swap`s: its ``extend_args`` passes them under the reserved keyword `INNER`,
and `TokenForward.original` replaces the named methods of those submodules for
that one call only, restoring them afterwards. Nothing is swapped when the
block runs without tokens, so the untouched model runs its exact op sequence.

transformers >= 5 checkpoints a layer by wrapping its class ``forward`` and
replays that forward during backward, after our call (and its swaps) ended. What
the replay must see again is therefore installed with `install` instead: a
wrapper that works from its own arguments, kept until `unpatch_block`.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import torch
from torch import nn


class BlockRunner(Protocol):
    """What a patched block calls: the token manager."""

    def run_block(
        self, block: nn.Module, index: int, x: torch.Tensor, args: tuple[Any, ...], kwargs: dict[str, Any]
    ) -> Any: ...


INNER = "_tokenadapt_inner"  # reserved keyword: the Swaps for one call, popped before the block runs
_MISSING = object()


@dataclass(frozen=True)
class Swap:
    """Replace ``module.<name>`` with ``wrap(current method)`` for one block call.

    Attributes:
        module: a submodule of the block (e.g. its attention).
        name: the method to replace, e.g. ``"forward"`` or ``"get_bias"``.
        wrap: ``wrap(method) -> replacement``; the replacement usually calls
            `method` and adapts its result to the longer sequence.
    """

    module: nn.Module
    name: str
    wrap: Callable[[Callable[..., Any]], Callable[..., Any]]


@contextlib.contextmanager
def swapped(swaps: Sequence[Swap]) -> Iterator[None]:
    """Apply `swaps` (instance attributes shadowing the methods), then restore them."""
    saved: list[tuple[Swap, Any]] = []
    try:
        for swap in swaps:
            own = swap.module.__dict__.get(swap.name, _MISSING)
            replacement = swap.wrap(getattr(swap.module, swap.name))
            object.__setattr__(swap.module, swap.name, replacement)  # never a registered submodule
            saved.append((swap, own))
        yield
    finally:
        for swap, own in reversed(saved):
            if own is _MISSING:
                del swap.module.__dict__[swap.name]
            else:
                object.__setattr__(swap.module, swap.name, own)


class TokenForward:
    """The forward installed on a patched block.

    Args:
        block: the block it is installed on.
        index: the block's position in the model (0-based).
        runner: the manager that appends and strips tokens.
        own_forward: an instance-level forward the block already had (another
            library's patch), restored by `unpatch_block`; None when the block
            used its class's forward.
    """

    def __init__(self, block: nn.Module, index: int, runner: BlockRunner, own_forward: Any) -> None:
        self.block = block
        self.index = index
        self.runner = runner
        self.own_forward = own_forward
        # (module, name, previous instance attribute or None), restored by unpatch_block.
        # Data, not closures, so deepcopy maps the modules to the copy's.
        self.installed: list[tuple[nn.Module, str, Any]] = []

    def __call__(self, x: torch.Tensor, *args: Any, **kwargs: Any) -> Any:
        return self.runner.run_block(self.block, self.index, x, args, kwargs)

    def original(self, *args: Any, **kwargs: Any) -> Any:
        """Run the block as it ran before patching, with the `Swap`s passed
        under `INNER` (by a backend's ``extend_args``) applied for this call."""
        swaps = kwargs.pop(INNER, ())
        forward = self.own_forward if self.own_forward is not None else type(self.block).forward.__get__(self.block)
        if not swaps:
            return forward(*args, **kwargs)
        with swapped(swaps):
            return forward(*args, **kwargs)


def patched_forward(block: nn.Module) -> TokenForward | None:
    """The `TokenForward` installed on `block`, or None if it is not patched."""
    forward = block.__dict__.get("forward")
    return forward if isinstance(forward, TokenForward) else None


def patch_block(block: nn.Module, index: int, runner: BlockRunner) -> None:
    """Install a `TokenForward` on `block`.

    Raises:
        ValueError: the block is already patched (by another token manager).
    """
    if patched_forward(block) is not None:
        raise ValueError(
            f"block {index} ({type(block).__name__}) already carries calibration tokens from another "
            "manager; call remove() on that one first"
        )
    own = block.__dict__.get("forward")
    # object.__setattr__: a plain instance attribute, never a registered submodule.
    object.__setattr__(block, "forward", TokenForward(block, index, runner, own))


def install(block: nn.Module, module: nn.Module, name: str, make: Callable[[Any], Any]) -> None:
    """Set ``module.<name> = make(previous instance attribute or None)`` until
    `unpatch_block(block)`; does nothing if it is already installed.

    For wrappers that must also act when transformers replays a checkpointed
    layer. They must work from their own arguments (the replay happens outside
    any call of ours) and pass everything through unchanged when the block runs
    without tokens. Make them callable objects, not closures, so deepcopy maps
    the module they hold to the copy's.
    """
    forward = patched_forward(block)
    if forward is None:
        raise ValueError(f"{type(block).__name__} is not patched; install() only applies to patched blocks")
    if any(m is module and n == name for m, n, _ in forward.installed):
        return
    own = module.__dict__.get(name)
    object.__setattr__(module, name, make(own))
    forward.installed.append((module, name, own))


def unpatch_block(block: nn.Module) -> None:
    """Restore the forward `block` had before `patch_block`, and what `install` replaced."""
    forward = patched_forward(block)
    if forward is None:
        return
    for module, name, own in reversed(forward.installed):
        if own is None:
            module.__dict__.pop(name, None)
        else:
            object.__setattr__(module, name, own)
    forward.installed.clear()
    del block.__dict__["forward"]
    if forward.own_forward is not None:
        object.__setattr__(block, "forward", forward.own_forward)
