"""The capacity ladder (issue 10, item 3): what each way of adapting the sandbox to fisheye buys.

One table, same data and budget for every row, scored by the library's protocol (ray distance,
aligned by scale and shift in inverse ray distance, binned by angle from the axis):

- **oracle** rows train on true ray-cast fisheye renders with ground truth (the sandbox's own
  scale-and-shift-invariant loss on inverse ray distance): how far each parameter set *can* go;
- **recipe** rows train the paper's way (perspective renders only, the model's own prediction as
  the target) with the options of `tokenadapt.recipe.TrainConfig` (``loss_depth``, ``axis_tilt``,
  ``source_fov``, the camera sampler);
- **fisheye GT (library)** rows train on the oracle's renders through the library's own trainer
  (``TrainConfig(data_kind="fisheye")``, what ``tokenadapt train --data-kind fisheye`` runs);
- **rectify** rows need no training: undistort with the true camera, or with one whose focal
  length (and ``k1``) is off by a few percent.

Every row also reports perspective AbsRel with its adapter off (tokens and LoRA switch off; full
fine-tuning and in-place decoder training cannot, so theirs is the trained model's).
"""

from __future__ import annotations

import contextlib
import copy
import math
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from typing import Any

import torch
from torch import nn

from tokenadapt.attach import add_calibration_tokens
from tokenadapt.fisheye import KannalaBrandt, Pinhole
from tokenadapt.recipe import DEFAULT_SOURCE_FOV, DatasetMeta, TrainConfig, train_tokens
from tokenadapt.recipe.baselines import rectify
from tokenadapt.recipe.loss import GRADIENT_WEIGHT, gradient_matching_loss, normalized_disparity, ssi_loss
from tokenadapt.synthetic import SandboxDepthModel, SyntheticDepthDataset
from tokenadapt_lab.experiment import TestSet, sandbox_adapter, score

__all__ = ["LadderConfig", "OracleRenders", "ROWS", "gap_closed", "make_sets", "run_row"]

_ENCODER = ("patch_embed", "pos_embed", "blocks")  # the sandbox's ViT; the rest is its DPT decoder and head


@dataclass(frozen=True)
class LadderConfig:
    """One ladder run (sizes for a 2-core CPU)."""

    size: int = 64
    families: tuple[str, ...] = ("room", "street")
    lenses: tuple[float, ...] = (120.0, 160.0)  # equidistant test lenses (degrees)
    oracle_fov: tuple[float, float] = (120.0, 160.0)  # equidistant training lenses of the oracle rows
    source_fov: float = DEFAULT_SOURCE_FOV  # the recipe's perspective renders
    train_images: int = 512
    test_images: int = 32
    steps: int = 600
    batch_size: int = 16
    seed: int = 0
    depth_cap: float = 80.0
    lr: dict[str, float] = field(default_factory=lambda: {"tokens": 1e-3, "lora": 1e-3, "decoder": 1e-4,
                                                           "finetune": 1e-4})


@dataclass
class Sets:
    tests: dict[str, TestSet]
    oracle: dict[str, torch.Tensor]  # stacked fisheye renders: image (n, 3, H, W) uint8, raydist, valid
    perspective: dict[str, Any] = field(default_factory=dict)  # source FOV -> cached perspective dataset


def _equidistant_draw(cfg: LadderConfig) -> Callable[[torch.Generator], KannalaBrandt]:
    lo, hi = cfg.oracle_fov

    def draw(gen: torch.Generator) -> KannalaBrandt:
        fov = lo + (hi - lo) * float(torch.rand((), generator=gen, dtype=torch.float64))
        return KannalaBrandt.equidistant(fov, cfg.size, cfg.size)

    return draw


def make_sets(cfg: LadderConfig) -> Sets:
    """Held-out test renders (perspective + each lens, per family) and the oracle's fisheye renders."""
    tests: dict[str, TestSet] = {}
    cams: dict[str, Any] = {"perspective": Pinhole.from_fov(cfg.source_fov, cfg.size, cfg.size)}
    cams.update({f"kb-{int(f)}": KannalaBrandt.equidistant(f, cfg.size, cfg.size) for f in cfg.lenses})
    for f, family in enumerate(cfg.families):
        for kind, camera in cams.items():
            data = SyntheticDepthDataset(family, camera, cfg.test_images, seed=50_000 + 97 * cfg.seed + f)
            items = [data[i] for i in range(len(data))]
            tests[f"{family}/{kind}"] = TestSet(
                f"{family}/{kind}", *(torch.stack([it[k] for it in items]) for k in ("image", "depth", "raydist", "valid")),
                [camera] * len(items), kind != "perspective")
    oracle = SyntheticDepthDataset("mixed", _equidistant_draw(cfg), cfg.train_images, seed=20_000 + cfg.seed,
                                   families=cfg.families).stack()
    return Sets(tests, oracle)


def perspective_set(sets: Sets, cfg: LadderConfig, fov: float) -> Any:
    """Perspective training renders at horizontal FOV `fov` (cached per FOV): the recipe's data."""
    if fov not in sets.perspective:
        data = SyntheticDepthDataset("mixed", Pinhole.from_fov(fov, cfg.size, cfg.size), cfg.train_images,
                                     seed=10_000 + cfg.seed, families=cfg.families)
        items = [data[i] for i in range(len(data))]
        sets.perspective[fov] = [{"image": it["image"], "depth": it["depth"]} for it in items]
    return sets.perspective[fov]


# ------------------------------------------------------------------ what each row trains
@dataclass
class Trainable:
    params: list[nn.Parameter]
    on: Callable[[], contextlib.AbstractContextManager[Any]]  # the adapter on (fisheye)
    off: Callable[[], contextlib.AbstractContextManager[Any]]  # the adapter off (perspective); may be a no-op
    switchable: bool


def _using(tokens: Any) -> Callable[[], contextlib.AbstractContextManager[None]]:
    """A context factory that selects the row's set ("fisheye") for the fisheye test sets."""

    @contextlib.contextmanager
    def on() -> Iterator[None]:
        tokens.use("fisheye")
        yield

    return on


def _tokens(model: nn.Module, m: int) -> Trainable:
    tokens = add_calibration_tokens(model, m=m, name="fisheye", generator=torch.Generator().manual_seed(0))

    return Trainable(tokens.parameters_of("fisheye"), _using(tokens), tokens.disabled, True)


def _switchable_decoder(model: nn.Module, kind: str, with_tokens: bool, m: int = 8) -> Trainable:
    """A decoder adapter owned by a token set (`tokenadapt.decoder`): on with the set, off with it."""
    tokens = add_calibration_tokens(model, m=m, name="fisheye", generator=torch.Generator().manual_seed(0),
                                    decoder=model.decoder_stages(), decoder_kind=kind, decoder_rank=4,
                                    with_tokens=with_tokens)

    return Trainable(tokens.parameters_of("fisheye"), _using(tokens), tokens.disabled, True)


def _lora(model: nn.Module, rank: int) -> Trainable:
    from peft import LoraConfig, inject_adapter_in_model
    from peft.tuners.tuners_utils import BaseTunerLayer

    config = LoraConfig(r=rank, lora_alpha=rank, target_modules=r"blocks\.\d+\.attn\.(qkv|proj)", lora_dropout=0.0)
    inject_adapter_in_model(config, model, adapter_name="fisheye")
    layers = [m for m in model.modules() if isinstance(m, BaseTunerLayer)]
    params = [p for n, p in model.named_parameters() if "lora_" in n]
    for n, p in model.named_parameters():
        p.requires_grad_("lora_" in n)

    @contextlib.contextmanager
    def switched(enabled: bool) -> Iterator[None]:
        for layer in layers:
            layer.enable_adapters(enabled)
        try:
            yield
        finally:
            for layer in layers:
                layer.enable_adapters(True)

    return Trainable(params, lambda: switched(True), lambda: switched(False), True)


def _in_place(model: nn.Module, decoder_only: bool) -> Trainable:
    return _only(model, lambda top: not (decoder_only and top in _ENCODER))


def _only(model: nn.Module, trains: Callable[[str], bool]) -> Trainable:
    """The model's own weights whose top-level module name ``trains`` accepts, trained in place (not switchable)."""
    params = [p for n, p in model.named_parameters() if trains(n.split(".")[0])]
    if not params:
        raise ValueError(f"no parameters of {type(model).__name__} to train; its top-level modules are "
                         f"{sorted({n.split('.')[0] for n, _ in model.named_parameters()})}")
    for p in model.parameters():
        p.requires_grad_(False)
    for p in params:
        p.requires_grad_(True)
    return Trainable(params, contextlib.nullcontext, contextlib.nullcontext, False)


def _tokens_and_decoder(model: nn.Module, m: int) -> Trainable:
    tok = _tokens(model, m)
    dec = [p for n, p in model.named_parameters() if n.split(".")[0] not in _ENCODER and "tokens_" not in n
           and not n.startswith("_tokenadapt")]
    for p in dec:
        p.requires_grad_(True)
    return Trainable(tok.params + dec, tok.on, tok.off, False)


# row name -> (kind of parameters, builder); every row below trains the same batches for cfg.steps
ADAPTERS: dict[str, tuple[str, Callable[[nn.Module], Trainable]]] = {
    "tokens m=8": ("tokens", lambda m: _tokens(m, 8)),
    "tokens m=32": ("tokens", lambda m: _tokens(m, 32)),
    "LoRA r=1 (attn)": ("lora", lambda m: _lora(m, 1)),
    "LoRA r=8 (attn)": ("lora", lambda m: _lora(m, 8)),
    "decoder affine (switchable)": ("tokens", lambda m: _switchable_decoder(m, "affine", False)),
    "decoder LoRA r=4 (switchable)": ("lora", lambda m: _switchable_decoder(m, "lora", False)),
    "tokens m=8 + decoder affine (switchable)": ("tokens", lambda m: _switchable_decoder(m, "affine", True)),
    "tokens m=8 + decoder LoRA r=4 (switchable)": ("lora", lambda m: _switchable_decoder(m, "lora", True)),
    "decoder+head (encoder frozen)": ("decoder", lambda m: _in_place(m, True)),
    # where the fisheye error can be reached: the ViT alone bounds what any adapter inside it (tokens, LoRA) can do;
    # the convolutional stem alone (hybrid sandboxes: its maps skip the ViT into the decoder) is the path around it
    "ViT blocks only (stem, decoder frozen)": ("decoder", lambda m: _only(m, lambda top: top in ("blocks", "pos_embed"))),
    "patch embedding / conv stem only": ("decoder", lambda m: _only(m, lambda top: top == "patch_embed")),
    "tokens m=8 + decoder+head": ("decoder", lambda m: _tokens_and_decoder(m, 8)),
    "full fine-tuning": ("finetune", lambda m: _in_place(m, False)),
}

# recipe rows: TrainConfig overrides (tokens m=8, the paper's self-supervised loss)
RECIPES: dict[str, dict[str, Any]] = {
    "recipe (paper)": {},
    "recipe + raydist loss": {"loss_depth": "raydist"},
    "recipe + raydist + axis tilt 30-80": {"loss_depth": "raydist", "axis_tilt": (30.0, 80.0)},
    "recipe + raydist + FOV sampler 120-200": {"loss_depth": "raydist", "camera_kind": "fov", "fov_range": (120.0, 200.0)},
    # a 100-degree source is too wide for the paper's k1..k4 range: the FOV sampler draws its lenses
    "recipe + raydist + tilt + wide source 100": {"loss_depth": "raydist", "axis_tilt": (30.0, 80.0), "source_fov": 100.0,
                                                  "camera_kind": "fov", "fov_range": (120.0, 200.0)},
    "recipe + raydist + tilt + decoder affine": {"loss_depth": "raydist", "axis_tilt": (30.0, 80.0),
                                                 "adapt": "tokens+decoder", "decoder_kind": "affine"},
    "recipe + decoder affine": {"adapt": "decoder", "decoder_kind": "affine"},
    "recipe + decoder LoRA r=4": {"adapt": "decoder", "decoder_kind": "lora"},
    "recipe + tokens + decoder affine": {"adapt": "tokens+decoder", "decoder_kind": "affine"},
    "recipe + tokens + decoder LoRA r=4": {"adapt": "tokens+decoder", "decoder_kind": "lora"},
    "recipe full fine-tuning": {"method": "finetune"},
}

# rows through the library's own trainer for fisheye ground truth (TrainConfig(data_kind="fisheye")), on the
# oracle's renders: what `tokenadapt train --data-kind fisheye` gives (epoch order instead of the oracle's
# draws with replacement; the same loss, lr and steps)
GROUND_TRUTH: dict[str, dict[str, Any]] = {
    "fisheye GT (library): tokens m=8": {},
    "fisheye GT (library): tokens m=8 + decoder LoRA r=4": {"adapt": "tokens+decoder", "decoder_kind": "lora"},
}

RECTIFY: dict[str, float] = {"rectify (true camera)": 0.0, "rectify f +5%": 0.05, "rectify f -5%": -0.05,
                             "rectify f +10%": 0.10, "rectify f -10%": -0.10}

ROWS = ["base", *[f"oracle: {k}" for k in ADAPTERS], *RECIPES, *GROUND_TRUTH, *RECTIFY]


def _oracle_train(adapter: Any, trainable: Trainable, sets: Sets, cfg: LadderConfig, lr: float) -> float:
    """Adam on `trainable` over the oracle's fisheye renders; identical batches for every row."""
    data = sets.oracle
    opt = torch.optim.Adam(trainable.params, lr=lr)
    gen = torch.Generator().manual_seed(cfg.seed)
    n, loss_value = data["image"].shape[0], float("nan")
    adapter.model.train(False)  # the sandbox has no dropout or batch norm; eval keeps it deterministic
    for _ in range(cfg.steps):
        idx = torch.randint(n, (cfg.batch_size,), generator=gen)
        images = data["image"][idx].float() / 255
        mask = data["valid"][idx]
        target = normalized_disparity(data["raydist"][idx], mask)  # inverse ray distance, per-image mean 1
        with trainable.on():
            pred = adapter(images)
        loss, aligned = ssi_loss(pred, target, mask)
        loss = loss + GRADIENT_WEIGHT * gradient_matching_loss(aligned, target, mask)  # fisheye_depth_loss's terms
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        loss_value = float(loss.detach())
    return loss_value


@torch.no_grad()
def _predict(adapter: Any, images: torch.Tensor, batch: int = 32) -> torch.Tensor:
    return torch.cat([adapter(images[i : i + batch]) for i in range(0, len(images), batch)])


def _score_all(adapter: Any, sets: Sets, cfg: LadderConfig, on: Callable[[], Any], off: Callable[[], Any]) -> dict:
    out = {}
    for name, test in sets.tests.items():
        with (on() if test.fisheye else off()):
            out[name] = score(_predict(adapter, test.images), test, cfg)  # type: ignore[arg-type]
    return out


def _miscalibrated(camera: KannalaBrandt, error: float) -> KannalaBrandt:
    """The camera with focal length (and k1, where it is not 0) scaled by ``1 + error``."""
    p = camera.params()
    return KannalaBrandt(p["fx"] * (1 + error), p["fy"] * (1 + error), p["cx"], p["cy"], p["k1"] * (1 + error),
                         p["k2"], p["k3"], p["k4"], camera.width, camera.height)


def _rectify_scores(adapter: Any, sets: Sets, cfg: LadderConfig, error: float) -> dict:
    out = {}
    for name, test in sets.tests.items():
        if not test.fisheye:
            out[name] = score(_predict(adapter, test.images), test, cfg)  # type: ignore[arg-type]
            continue
        camera = _miscalibrated(test.cameras[0], error)
        fov = min(120.0, float(test.cameras[0].fov_deg()))
        with torch.no_grad():
            pred, covered = rectify(adapter, test.images, camera, fov_deg=fov)
        out[name] = score(pred, test, cfg, covered)  # type: ignore[arg-type]
    return out


def run_row(row: str, base: SandboxDepthModel, sets: Sets, cfg: LadderConfig) -> dict[str, Any]:
    """Train (if the row trains) and score one row on every test set.

    Returns:
        ``{"tests": {test name: metrics}, "trained_parameters": int, "switchable": bool, "seconds": float}``.
    """
    started = time.perf_counter()
    model = copy.deepcopy(base).eval()
    adapter = sandbox_adapter(model)
    info: dict[str, Any] = {"trained_parameters": 0, "switchable": True}
    if row == "base":
        tests = _score_all(adapter, sets, cfg, contextlib.nullcontext, contextlib.nullcontext)
    elif row in RECTIFY:
        tests = _rectify_scores(adapter, sets, cfg, RECTIFY[row])
    elif row.startswith("oracle: "):
        kind, build = ADAPTERS[row.removeprefix("oracle: ")]
        trainable = build(model)
        info.update(trained_parameters=sum(p.numel() for p in trainable.params), switchable=trainable.switchable)
        info["final_loss"] = _oracle_train(adapter, trainable, sets, cfg, cfg.lr[kind])
        tests = _score_all(adapter, sets, cfg, trainable.on, trainable.off)
    elif row in RECIPES:
        tests, info = _recipe_row(row, model, adapter, sets, cfg)
    elif row in GROUND_TRUTH:
        tests, info = _ground_truth_row(row, model, adapter, sets, cfg)
    else:
        raise ValueError(f"row={row!r}; use one of {ROWS}")
    return {"tests": tests, **info, "seconds": time.perf_counter() - started}


def _recipe_row(row: str, model: nn.Module, adapter: Any, sets: Sets, cfg: LadderConfig) -> tuple[dict, dict]:
    overrides = dict(RECIPES[row])
    method = overrides.pop("method", "tokens")
    source_fov = overrides.pop("source_fov", cfg.source_fov)
    train_cfg = TrainConfig(steps=cfg.steps, batch_size=cfg.batch_size, size=(cfg.size, cfg.size), m=8,
                            lr=cfg.lr["tokens" if method == "tokens" else "finetune"], source_fov=source_fov,
                            seed=cfg.seed, log_every=50, checkpoint_every=cfg.steps, method=method, set_name="fisheye")
    train_cfg = replace(train_cfg, **overrides)
    with tempfile.TemporaryDirectory() as tmp:
        train_tokens(adapter, perspective_set(sets, cfg, source_fov), tmp, train_cfg, progress=False)
    model.eval()
    from tokenadapt.tokens import get_calibration_tokens

    tokens = get_calibration_tokens(model)
    if tokens is None:  # fine-tuned in place: nothing to switch off
        tests = _score_all(adapter, sets, cfg, contextlib.nullcontext, contextlib.nullcontext)
        n = sum(p.numel() for p in model.parameters())
        return tests, {"trained_parameters": n, "switchable": False}

    tests = _score_all(adapter, sets, cfg, _using(tokens), tokens.disabled)
    return tests, {"trained_parameters": tokens.num_parameters(), "switchable": True}


class OracleRenders(torch.utils.data.Dataset):
    """The oracle's stacked fisheye renders as an evaluation dataset (ray distance, 0 where invalid)."""

    meta = DatasetMeta(depth_kind="raydist")

    def __init__(self, stacked: dict[str, torch.Tensor]) -> None:
        self.stacked = stacked

    def __len__(self) -> int:
        return self.stacked["image"].shape[0]

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        valid = self.stacked["valid"][i]
        return {"image": self.stacked["image"][i].float() / 255,
                "depth": torch.where(valid, self.stacked["raydist"][i], torch.zeros(()))}


def _ground_truth_row(row: str, model: nn.Module, adapter: Any, sets: Sets, cfg: LadderConfig) -> tuple[dict, dict]:
    overrides = GROUND_TRUTH[row]
    kind = "lora" if overrides.get("decoder_kind") == "lora" else "tokens"
    train_cfg = TrainConfig(steps=cfg.steps, batch_size=cfg.batch_size, size=(cfg.size, cfg.size), m=8, lr=cfg.lr[kind],
                            seed=cfg.seed, log_every=50, checkpoint_every=cfg.steps, set_name="fisheye",
                            data_kind="fisheye", **overrides)
    with tempfile.TemporaryDirectory() as tmp:
        train_tokens(adapter, OracleRenders(sets.oracle), tmp, train_cfg, progress=False)
    model.eval()
    from tokenadapt.tokens import get_calibration_tokens

    tokens = get_calibration_tokens(model)
    tests = _score_all(adapter, sets, cfg, _using(tokens), tokens.disabled)
    return tests, {"trained_parameters": tokens.num_parameters(), "switchable": True}


def gap_closed(results: dict[str, dict[str, Any]], row: str, family: str, lens: str, metric: str = "abs_rel") -> float:
    """Share of the base model's fisheye gap a row closes: ``(base - row) / (base - base on perspective)``."""
    base = results["base"]["tests"]
    gap = base[f"{family}/{lens}"][metric] - base[f"{family}/perspective"][metric]
    value = results[row]["tests"][f"{family}/{lens}"][metric]
    return (base[f"{family}/{lens}"][metric] - value) / gap if gap > 0 else math.nan
