"""`TrainConfig`: every option of a training run, declared once.

Each field carries its help text (and, where the flag differs from the field name, its
command-line spelling) in the field's metadata; `tokenadapt train` is generated from these
fields, and choices come from the `Literal` types. A new option is one line here.

Flags are chosen so that ``torchrun ... -m tokenadapt train <flags>`` never confuses them with
torchrun's own options (no flag is a prefix of one of torchrun's; ``tests/recipe/test_cli.py``
checks every flag against torchrun's parser).
"""

from __future__ import annotations

import math
import types
import typing
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Literal, Union

from tokenadapt._dataclass import strict_from_dict
from tokenadapt.config import DEFAULT_M, Mode, check_token_options, normalize_layers
from tokenadapt.decoder import DECODER_KINDS, DecoderKind
from tokenadapt.recipe.loss import LOSSES, LossKind

__all__ = ["DEFAULT_SOURCE_FOV", "TrainConfig", "option"]

# The horizontal FOV (degrees) of the perspective training images when the caller does not know
# better; the paper trains on NYUv2 / Hypersim / Waymo front cameras, 55-65 degrees wide.
DEFAULT_SOURCE_FOV = 60.0

# Options of the paper's synthesis and undo loss, which data_kind="fisheye" has no use for.
SYNTHESIS_ONLY = ("supervised", "loss", "loss_frame", "loss_depth", "axis_tilt", "source_fov", "camera_kind",
                  "coeff_range", "fov_range", "fit", "teacher_cache_gb")

_TUPLES = ("betas", "size", "layers", "coeff_range", "fov_range", "axis_tilt")


def option(default: Any, help: str, *, flag: str | None = None, aliases: tuple[str, ...] = (),
           cli: bool = True) -> Any:
    """A dataclass field with its command-line description.

    Args:
        default: the field's default (the only place it is written).
        help: one line for ``--help``.
        flag: the long flag, if not ``--`` + the field name with ``-`` for ``_``.
        aliases: more flags for the same option.
        cli: False for options the command line does not offer.
    """
    return field(default=default, metadata={"help": help, "flag": flag, "aliases": aliases, "cli": cli})


@dataclass(frozen=True)
class TrainConfig:
    """Everything a run depends on; saved in checkpoints and in the token file's metadata."""

    steps: int = option(1000, "optimizer steps in total (a resumed run continues up to this)")
    batch_size: int = option(8, "images per step, per process")
    lr: float = option(1e-4, "Adam learning rate (paper: 1e-4)")
    betas: tuple[float, float] = option((0.9, 0.999), "Adam betas (paper: 0.9, 0.999)", cli=False)
    size: tuple[int, int] = option((518, 518), "training size H or HxW (paper: 518)")
    m: int = option(DEFAULT_M, "calibration tokens per block (paper: 8)",
                    flag="--tokens-per-block", aliases=("--num-tokens",))  # never --m: torchrun reads it
    layers: tuple[int, ...] | None = option(None, "block indices that get tokens, e.g. 0,1,-1 (default: every block)")
    mode: Mode = option("layerwise", "layerwise: a set per block (paper); single: one set carried on; shared: one re-used")
    adapt: Literal["tokens", "decoder", "tokens+decoder"] = option(
        "tokens", "what trains: calibration tokens (paper), a decoder adapter alone (the set holds no tokens), or both")
    decoder_kind: DecoderKind = option(
        "affine", "decoder adapter: affine (per-channel scale and shift per decoder stage) or lora (PEFT, on its convs)")
    decoder_rank: int = option(4, "LoRA rank of --decoder-kind lora")
    init_std: float = option(0.02, "standard deviation of the tokens' normal init")
    loss: LossKind = option("log_l1", "log_l1 (paper Eq. 3) or l1")
    loss_frame: Literal["perspective", "fisheye"] = option(
        "perspective", "compare in the perspective frame (undo the warp; paper) or warp the teacher to fisheye")
    loss_depth: Literal["zdepth", "raydist"] = option(
        "zdepth", "what the undo loss compares: the teacher's prediction as is (paper), or converted to inverse "
        "ray distance with the source intrinsics (a relative model's shift is taken as 0)")
    axis_tilt: tuple[float, float] = option(
        (0.0, 0.0), "fisheye axis turned from the source's by an angle uniform in LOW..HIGH degrees (random "
        "direction), so perspective content reaches the fisheye periphery; needs --loss-depth raydist")
    supervised: bool = option(False, "ground-truth depth as the target (needs a dataset with depth)")
    data_kind: Literal["perspective", "fisheye"] = option(
        "perspective", "perspective: images warped to random fisheye cameras, the model's own prediction as the "
        "target (paper); fisheye: fisheye images with ground truth (an evaluation folder or reader), trained "
        "scale-and-shift-invariantly on inverse ray distance, no synthesis")
    method: Literal["tokens", "finetune"] = option("tokens", "tokens, or finetune: the full fine-tuning baseline")
    source_fov: float = option(DEFAULT_SOURCE_FOV, "horizontal FOV (degrees) of the perspective training images")
    camera_kind: Literal["paper", "fov"] = option(
        "paper", "random fisheye cameras: paper (k1..k4 uniform in --coeff-range) or fov (FOV uniform in --fov-range)")
    coeff_range: tuple[float, float] = option((-1.0, -0.01), "k1..k4 range for --camera-kind paper")
    fov_range: tuple[float, float] = option((120.0, 200.0), "FOV range (degrees) for --camera-kind fov")
    fit: Literal["fill", "fit"] = option("fill", "fisheye focal length: fill the frame or fit the whole source")
    amp: Literal["none", "bf16", "fp16"] = option("none", "autocast dtype (fp16 needs CUDA)")
    lean_convs: bool = option(True, "frozen convolutions save only their weight (same gradients, less memory)", cli=False)
    teacher_cache_gb: float = option(
        0.0, "keep teacher predictions between epochs, up to this many GiB per process (1 MiB per 518x518 image)")
    num_workers: int = option(0, "data-loading processes (use 2-8 on a GPU machine)", aliases=("--workers",))
    log_every: int = option(10, "steps between log.jsonl records")
    checkpoint_every: int = option(200, "steps between checkpoints")
    seed: int = option(0, "seed of the token init, the data order and the random cameras")
    set_name: str = option("default", "name of the token set in the file")

    def __post_init__(self) -> None:
        _check_types(self)
        for name in ("steps", "batch_size", "log_every", "checkpoint_every"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}={value!r}; expected an int >= 1")
        if isinstance(self.num_workers, bool) or not isinstance(self.num_workers, int) or self.num_workers < 0:
            raise ValueError(f"num_workers={self.num_workers!r}; expected an int >= 0")
        check_token_options(self.set_name, self.mode, self.m, "normal", self.init_std, name_option="set_name")
        if self.layers is not None:
            normalize_layers(self.layers, None)  # types, emptiness, duplicates; the range once the model is known
        if self.loss not in LOSSES:
            raise ValueError(f"loss={self.loss!r}; use one of {list(LOSSES)}")
        choices = {"loss_frame": ("perspective", "fisheye"), "method": ("tokens", "finetune"),
                   "amp": ("none", "bf16", "fp16"), "camera_kind": ("paper", "fov"), "fit": ("fill", "fit")}
        for name, options in choices.items():
            if getattr(self, name) not in options:
                raise ValueError(f"{name}={getattr(self, name)!r}; use one of {list(options)}")
        self._check_adapt()
        self._check_data_kind()
        if not (isinstance(self.teacher_cache_gb, (int, float)) and self.teacher_cache_gb >= 0):
            raise ValueError(f"teacher_cache_gb={self.teacher_cache_gb!r}; expected GiB >= 0 (0 turns the cache off)")
        if not (isinstance(self.lr, (int, float)) and math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"lr={self.lr!r}; expected a finite learning rate > 0 (paper: 1e-4)")
        if not 0 < self.source_fov < 180:
            raise ValueError(f"source_fov={self.source_fov!r}; expected a pinhole FOV in (0, 180) degrees")
        self._check_range("fov_range", self.fov_range, 0.0, 360.0)
        self._check_range("axis_tilt", self.axis_tilt, 0.0, 179.0)
        if self.loss_depth not in ("zdepth", "raydist"):
            raise ValueError(f"loss_depth={self.loss_depth!r}; use one of ['zdepth', 'raydist']")
        if self.axis_tilt[1] > 0 and self.loss_depth != "raydist":
            raise ValueError(
                f"axis_tilt={tuple(self.axis_tilt)!r} turns the fisheye away from the source, and z-depth changes "
                "under that rotation; use loss_depth='raydist' (ray distance does not), or axis_tilt=(0, 0)")
        self._check_range("coeff_range", self.coeff_range, -math.inf, math.inf)
        if not all(0 <= b < 1 for b in self.betas):
            raise ValueError(f"betas={tuple(self.betas)!r}; expected two Adam betas in [0, 1), e.g. (0.9, 0.999)")
        if len(self.size) != 2 or not all(isinstance(s, int) and s > 0 for s in self.size):
            raise ValueError(f"size={self.size!r}; expected (height, width) in pixels, e.g. (518, 518)")

    def _check_adapt(self) -> None:
        if self.adapt not in ("tokens", "decoder", "tokens+decoder"):
            raise ValueError(f"adapt={self.adapt!r}; use one of ['tokens', 'decoder', 'tokens+decoder']")
        if self.decoder_kind not in DECODER_KINDS:
            raise ValueError(f"decoder_kind={self.decoder_kind!r}; use one of {list(DECODER_KINDS)}")
        if isinstance(self.decoder_rank, bool) or not isinstance(self.decoder_rank, int) or self.decoder_rank < 1:
            raise ValueError(f"decoder_rank={self.decoder_rank!r}; expected an int >= 1 (e.g. 4)")
        if self.method == "finetune" and self.adapt != "tokens":
            raise ValueError(f"adapt={self.adapt!r} with method='finetune': fine-tuning trains every weight; "
                             "use method='tokens' with a decoder adapter, or adapt='tokens'")

    def _check_data_kind(self) -> None:
        if self.data_kind not in ("perspective", "fisheye"):
            raise ValueError(f"data_kind={self.data_kind!r}; use one of ['perspective', 'fisheye']")
        if self.data_kind == "perspective":
            return
        defaults = {f.name: f.default for f in fields(self)}
        changed = [f"{name}={getattr(self, name)!r}" for name in SYNTHESIS_ONLY
                   if _as_tuple(getattr(self, name)) != defaults[name]]
        if changed:
            raise ValueError(
                f"data_kind='fisheye' trains on the fisheye images and their ground truth (no synthesis, no teacher), "
                f"so {', '.join(changed)} do(es) not apply; leave them at their defaults (the loss is "
                "tokenadapt.recipe.loss.fisheye_depth_loss), or use data_kind='perspective'")

    @staticmethod
    def _check_range(name: str, value: tuple[float, float], low: float, high: float) -> None:
        if len(value) != 2 or not low <= value[0] <= value[1] <= high:
            raise ValueError(f"{name}={tuple(value)!r}; expected (low, high) with {low} <= low <= high <= {high}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        return strict_from_dict(cls, data, what="training options", tuples=_TUPLES)


def _as_tuple(value: Any) -> Any:
    return tuple(value) if isinstance(value, list) else value


def _check_types(cfg: object) -> None:
    """Every field of dataclass `cfg` holds its annotated type; the choices and ranges are checked after."""
    hints = typing.get_type_hints(type(cfg))
    for f in fields(cfg):  # type: ignore[arg-type]
        value = getattr(cfg, f.name)
        if not _fits(value, hints[f.name]):
            raise ValueError(f"{f.name}={value!r}; expected {_expected(hints[f.name])}")


def _fits(value: object, hint: Any) -> bool:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is Literal:
        return True  # a choice: __post_init__ names the options
    if origin in (Union, types.UnionType):
        return any(_fits(value, a) for a in args)
    if origin is tuple:
        items = args[:1] * len(value) if isinstance(value, (tuple, list)) and args[-1] is Ellipsis else args
        return isinstance(value, (tuple, list)) and len(value) == len(items) and all(map(_fits, value, items))
    if hint in (int, float) and isinstance(value, bool):
        return False
    if hint is float:
        return isinstance(value, (int, float)) and math.isfinite(value)
    return isinstance(value, hint)


def _expected(hint: Any) -> str:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (Union, types.UnionType):
        return " or ".join(_expected(a) for a in args)
    if origin is tuple:
        return ("a tuple" if args[-1] is Ellipsis else "a pair") + f" of {_PLURAL.get(args[0], args[0])}"
    names = {type(None): "None", bool: "True or False", int: "an int", float: "a finite number", str: "a string"}
    return names.get(hint, getattr(hint, "__name__", str(hint)))


_PLURAL = {int: "ints", float: "finite numbers"}
