"""The ``tokenadapt`` command: ``train``, ``eval`` and ``predict``. It only parses and calls.

Run ``tokenadapt <command> --help`` for each command's options, or
``torchrun --nproc_per_node N -m tokenadapt train ...`` for several processes.

Errors: a mistake in the command or its inputs ends with one line on stderr,
``tokenadapt <command>: error: <what, the value, the fix>``, and one of these exit codes
(``--debug`` shows the Python traceback instead):

====  ==================================================================================
0     done
1     an unexpected error, i.e. a bug (the line says so; rerun with ``--debug`` and report it)
2     bad command line or input: a flag's value, an option the model or data cannot take, a
      folder that holds a different run, content that breaks a documented format
3     a file or folder is missing or cannot be read: not found, no permission, truncated,
      corrupt, not the format it claims, or a pickle refused because loading it would run code
4     stopped before the end: training loss not finite, out of memory, or interrupted (Ctrl-C);
      a training run keeps its last checkpoint, ``--resume`` continues it
====  ==================================================================================

A ``train`` run that fails before its first checkpoint leaves no new ``--out`` folder behind.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import typing
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from tokenadapt._version import __version__


def _size(text: str) -> tuple[int, int]:
    parts = text.lower().replace("x", " ").split()
    if len(parts) not in (1, 2) or not all(p.isdigit() for p in parts):
        raise argparse.ArgumentTypeError(f"size {text!r}: expected H or HxW, e.g. 518 or 462x616")
    h = int(parts[0])
    return (h, int(parts[-1]))


def _layers(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(p) for p in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"layers {text!r}: expected comma-separated ints, e.g. 0,1,-1") from None


def _flags(f: dataclasses.Field[Any]) -> list[str]:
    return [f.metadata.get("flag") or "--" + f.name.replace("_", "-"), *f.metadata.get("aliases", ())]


def _option_kwargs(name: str, hint: Any, default: Any) -> dict[str, Any]:
    """argparse keywords for a config field of type `hint` (from the dataclass annotations)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is bool:
        return {"action": argparse.BooleanOptionalAction}
    if origin is typing.Literal:
        return {"choices": list(args)}
    if name == "size":
        return {"type": _size, "metavar": "H[xW]"}
    if name == "layers":
        return {"type": _layers, "metavar": "I,J,..."}
    if origin is tuple and len(args) == 2 and args[1] is not Ellipsis:
        return {"type": args[0], "nargs": 2, "metavar": ("LOW", "HIGH")}
    if hint in (int, float, str):
        return {"type": hint}
    raise TypeError(f"TrainConfig.{name}: no command-line form for {hint!r}; give it cli=False or a parser here")


def add_config_options(parser: argparse.ArgumentParser, config: type[Any]) -> None:
    """One flag per field of the dataclass `config` whose metadata offers it (see `recipe.config.option`)."""
    hints = typing.get_type_hints(config)
    group = parser.add_argument_group(f"{config.__name__} options")
    for f in dataclasses.fields(config):
        if not f.metadata.get("cli", False):
            continue
        kwargs = _option_kwargs(f.name, hints[f.name], f.default)
        default, text = f.default, f.metadata["help"]
        if "default" not in text and kwargs.get("action") is None:  # BooleanOptionalAction adds its own
            shown = " ".join(map(str, default)) if isinstance(default, tuple) else default
            text = f"{text} (default: {shown})"
        group.add_argument(*_flags(f), dest=f.name, default=default, help=text, **kwargs)


def config_from_args(args: argparse.Namespace, config: type[Any]) -> Any:
    """The dataclass `config` built from the flags `add_config_options` added."""
    values = {f.name: getattr(args, f.name) for f in dataclasses.fields(config) if f.metadata.get("cli", False)}
    return config(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})


def add_dataset_options(parser: argparse.ArgumentParser, purpose: str | tuple[str, ...],
                        skip: tuple[str, ...] = ()) -> None:
    """``--dataset NAME --root DIR`` and one flag per option of the readers of `purpose` (one or several)."""
    from tokenadapt.recipe.datasets import dataset_names, dataset_options

    purposes = (purpose,) if isinstance(purpose, str) else purpose
    names = sorted({n for p in purposes for n in dataset_names(p)})
    group = parser.add_argument_group("dataset readers (--dataset NAME --root DIR, the owners' layouts)")
    group.add_argument("--dataset", choices=names, default=None, help="read a dataset as its owner ships it")
    group.add_argument("--root", default=None, help="the dataset's root folder (with --dataset)")
    owners: dict[str, list[Any]] = {}  # option name -> [(reader name, its DatasetOption)], in reader order
    for name in names:
        for o in dataset_options(name):
            if o.name not in skip:
                owners.setdefault(o.name, []).append((name, o))
    for opt_name, found in owners.items():
        o = found[0][1]
        kwargs: dict[str, Any] = {"action": argparse.BooleanOptionalAction} if o.type is bool else {
            "type": o.type, "metavar": opt_name.upper()}
        choices = {tuple(sorted(x.choices)) if x.choices else None for _, x in found}
        if len(choices) == 1 and None not in choices:  # readers that differ in the choices check the value themselves
            kwargs["choices"] = list(choices.pop())
            kwargs.pop("metavar", None)
        text = o.help if len(found) == 1 else "; ".join(f"{n}: {x.help}" for n, x in found)
        defaults = ", ".join(f"{n}: {x.default}" for n, x in found)
        group.add_argument("--" + opt_name.replace("_", "-"), dest=f"dataset_{opt_name}", default=None,
                           help=f"{text} (default {defaults})", **kwargs)


def dataset_from_args(args: argparse.Namespace, **fixed: Any) -> Any:
    """The dataset `add_dataset_options`'s flags name; options the reader does not take are refused."""
    from tokenadapt.recipe.datasets import dataset_options, load_dataset

    known = {o.name for o in dataset_options(args.dataset)}
    given = {k.removeprefix("dataset_"): v for k, v in vars(args).items()
             if k.startswith("dataset_") and v is not None}
    foreign = sorted(set(given) - known)
    if foreign:
        flags = ", ".join("--" + f.replace("_", "-") for f in foreign)
        raise ValueError(f"--dataset {args.dataset} does not take {flags}; its options: {sorted(known)}")
    if args.root is None:
        raise ValueError(f"--dataset {args.dataset} needs --root, the folder the dataset was downloaded to")
    return load_dataset(args.dataset, args.root, **given, **fixed)


def _train_parser(sub: argparse._SubParsersAction) -> None:
    from tokenadapt.recipe.config import TrainConfig

    p = sub.add_parser("train", help="train calibration tokens self-supervised on perspective images (or on "
                       "fisheye images with ground truth)", allow_abbrev=False,
                       description="Train calibration tokens: teacher = the model on perspective images (tokens off), "
                       "student = the model with tokens on synthetic fisheye images, loss after undoing the warp (Eq. 3). "
                       "With --data-kind fisheye: the model with tokens on fisheye images with ground truth (an "
                       "evaluation folder or a fisheye dataset reader), scale-and-shift-invariant on inverse ray distance.")
    p.add_argument("--model", required=True, help="a local Hugging Face depth model folder (save_pretrained layout)")
    p.add_argument("--data", default=None, help="folder of perspective images (searched recursively, jpg/png); with "
                   "--data-kind fisheye an evaluation folder (images/, depth/, dataset.json with the camera)")
    p.add_argument("--out", required=True, help="run folder: checkpoint, log.jsonl, loss.png, tokens.safetensors")
    p.add_argument("--device", default=None, help="cpu, cuda, cuda:1 ... (default: cuda if available)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out exactly where it stopped")
    p.add_argument("--strict", action="store_true", help="fail on an unreadable image instead of skipping it")
    add_config_options(p, TrainConfig)
    add_dataset_options(p, ("train", "eval"), skip=("size",))


def _angle(text: str) -> float:
    try:
        return float(text)  # "inf" too: the last bin's open end
    except ValueError:
        raise argparse.ArgumentTypeError(f"angle {text!r}: expected degrees, e.g. 30 or inf") from None


def _eval_parser(sub: argparse._SubParsersAction) -> None:
    from tokenadapt.recipe.align import ALIGNMENTS
    from tokenadapt.recipe.protocol import DEPTHS, PROTOCOLS

    p = sub.add_parser("eval", help="evaluate base vs token files on a depth dataset folder", allow_abbrev=False,
                       description="Evaluate AbsRel, RMSE and d1-d3 of the base model and of each token file, "
                       "over the whole frame and by angle from the optical axis.")
    p.add_argument("--model", required=True, help="a local Hugging Face depth model folder")
    p.add_argument("--data", default=None, help="dataset folder (images/, depth/, optional masks/, dataset.json)")
    p.add_argument("--tokens", nargs="*", default=None, help="token files to compare with the base model")
    p.add_argument("--allow-other-model", action="store_true",
                   help="load token files saved from another model class or backend family (a deliberate transfer)")
    p.add_argument("--out", default=None, help="write results.json, results.md and figures here")
    p.add_argument("--depth", choices=DEPTHS, default=None,
                   help="compare ray distance or z-depth (default: ray distance for a fisheye camera, else z-depth)")
    p.add_argument("--alignment", choices=ALIGNMENTS, default=None,
                   help="fitted in the compared depth's inverse (default: scale_shift for relative models, scale "
                        "for metric ones)")
    p.add_argument("--protocol", choices=PROTOCOLS, default="sound",
                   help="sound (the above), or legacy-zdisparity: whole-frame fit in z-depth disparity")
    p.add_argument("--angle-bins", type=_angle, nargs="*", default=None, metavar="DEG",
                   help="bin edges in degrees from the axis (default: 0 30 60 90 inf; none given: no bins)")
    p.add_argument("--max-angle", type=float, default=None, help="score only pixels within this angle of the axis")
    p.add_argument("--no-legacy", dest="legacy", action="store_false", help="leave out the legacy-protocol columns")
    p.add_argument("--depth-cap", type=float, default=None, help="evaluation cap in metres (default: the dataset's)")
    p.add_argument("--min-depth", type=float, default=None)
    p.add_argument("--max-depth", type=float, default=None)
    p.add_argument("--baselines", nargs="*", default=(), choices=["rectify"])
    p.add_argument("--size", type=_size, default=None)
    p.add_argument("--batch-size", type=int, default=1)
    p.add_argument("--device", default=None)
    add_dataset_options(p, "eval")


def _predict_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("predict", help="predict depth for images (no camera intrinsics needed)", allow_abbrev=False,
                       description="Write <name>.npy and a colorized <name>.png per image.")
    p.add_argument("inputs", nargs="+", help="image files or folders")
    p.add_argument("--model", required=True, help="a local Hugging Face depth model folder")
    p.add_argument("--out", required=True)
    p.add_argument("--tokens", default=None, help="a token file (omit for the base model)")
    p.add_argument("--allow-other-model", action="store_true",
                   help="load token files saved from another model class or backend family (a deliberate transfer)")
    p.add_argument("--size", type=_size, default=None)
    p.add_argument("--device", default=None)


def _add_common_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--debug", action="store_true", help="show the Python traceback of an error")
    p.add_argument("--release-memory", action="store_true",
                   help="let malloc return freed memory to the OS between steps (default: keep it for reuse, "
                        "no page zeroing per large tensor; see tokenadapt.runtime)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tokenadapt", description=__doc__, allow_abbrev=False,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"tokenadapt {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    _train_parser(sub)
    _eval_parser(sub)
    _predict_parser(sub)
    for p in sub.choices.values():
        _add_common_flags(p)
    return parser


def _device(name: str | None) -> str:
    """The device to run on, checked before the model loads (``--device bogus`` names the choices)."""
    import torch

    if not name:
        local = int(os.environ.get("LOCAL_RANK", "0"))
        return f"cuda:{local}" if torch.cuda.is_available() else "cpu"
    try:
        device = torch.device(name)
    except (RuntimeError, ValueError):
        raise ValueError(f"--device {name!r} is not a device; use cpu, cuda, cuda:1 or mps") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"--device {name}: CUDA is not available on this machine; use --device cpu")
    if device.type == "cuda" and device.index is not None and device.index >= torch.cuda.device_count():
        raise ValueError(f"--device {name}: this machine has {torch.cuda.device_count()} CUDA device(s); "
                         f"use cuda:0 .. cuda:{torch.cuda.device_count() - 1}")
    if device.type == "mps" and not torch.backends.mps.is_available():
        raise ValueError(f"--device {name}: MPS is not available on this machine; use --device cpu")
    if device.type not in ("cpu", "cuda", "mps"):
        raise ValueError(f"--device {name}: tokenadapt runs on cpu, cuda or mps")
    return name


def _load_model(path: str, device: str) -> Any:
    """`load_depth_model`, with a broken folder named as such (exit 3) instead of a deep traceback."""
    import pickle

    from tokenadapt.models import load_depth_model
    from tokenadapt.recipe.errors import unreadable

    try:
        return load_depth_model(path, device=device)
    except (FileNotFoundError, ImportError):
        raise
    except (OSError, EOFError, pickle.UnpicklingError, RuntimeError, ValueError, KeyError) as err:
        raise unreadable(path, "model folder", err, "pass a folder written by save_pretrained (config.json and "
                         "model.safetensors), or download the model again") from err
    except Exception as err:
        if type(err).__name__ == "SafetensorError":  # safetensors' own type: a truncated or corrupt file
            raise unreadable(path, "model folder", err, "its model.safetensors is truncated or corrupt; "
                             "download or save the model again") from err
        raise


def _train(args: argparse.Namespace) -> int:
    import torch
    import torch.distributed as dist

    from tokenadapt.recipe import ImageFolder, TrainConfig, train_tokens

    distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
    device = _device(args.device)  # before init_process_group: a bad name fails on every rank alike
    if distributed:
        dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
        if device.startswith("cuda"):
            torch.cuda.set_device(device)
    try:
        cfg = config_from_args(args, TrainConfig)  # every option checked before the model loads
        _one_source(args)
        if cfg.data_kind == "fisheye":
            data = _fisheye_data(args)
        elif args.dataset is not None:
            _check_reader(args.dataset, "train", "--data-kind fisheye (it holds fisheye images with ground truth)")
            data = dataset_from_args(args, size=cfg.size)
            fov = getattr(data, "source_fov", None)
            if fov is not None and (args.dataset_camera is not None or args.dataset_fov_deg is not None):
                cfg = dataclasses.replace(cfg, source_fov=float(fov))  # the images' own field of view
        else:
            data = ImageFolder(args.data, cfg.size, crop="center", strict=args.strict)
        if distributed and dist.get_rank() != 0:
            _quiet_progress_bars()
        adapter = _load_model(args.model, device)
        rank = dist.get_rank() if distributed else 0
        result = train_tokens(adapter, data, args.out, cfg, resume=args.resume, progress=rank == 0)
        summary = {"steps": result.steps, "tokens": str(result.tokens_path or ""),
                   "model": str(result.model_path or ""), "interrupted": result.interrupted,
                   "skipped_images": len(getattr(data, "skipped", ())), "trained_sha256": _trained_digest(adapter, cfg)}
        if rank == 0:
            from tokenadapt.recipe.artifacts import trained_summary

            summary.update(trained_summary(Path(args.out)))  # parameter counts and the file's size  # one summary on the console; the other ranks leave theirs beside the run
            print(json.dumps(summary))
        else:
            from tokenadapt.recipe.files import save_json

            save_json(Path(args.out) / f"rank{rank}.json", summary)
        if result.interrupted:
            if rank == 0:
                print(f"tokenadapt train: interrupted at step {result.steps} of {cfg.steps}; the checkpoint in "
                      f"{args.out} is kept, rerun with --resume to continue", file=sys.stderr)
            return EXIT_STOPPED
        return EXIT_OK
    finally:
        if distributed:
            dist.destroy_process_group()


def _fisheye_data(args: argparse.Namespace) -> Any:
    """The evaluation dataset that ``--data-kind fisheye`` trains on (train_tokens wraps it at the training size)."""
    from tokenadapt.recipe import DepthDataset

    if args.dataset is None:
        return DepthDataset(args.data)
    _check_reader(args.dataset, "eval", "--data-kind perspective (it holds perspective images for the recipe)")
    return dataset_from_args(args)


def _check_reader(name: str, purpose: str, fix: str) -> None:
    from tokenadapt.recipe.datasets import dataset_names

    if name not in dataset_names(purpose):
        kind = "perspective training images" if purpose == "train" else "fisheye images with ground truth"
        raise ValueError(f"--dataset {name} does not read {kind}; use {fix}")


def _one_source(args: argparse.Namespace) -> None:
    if (args.data is None) == (args.dataset is None):
        raise ValueError("give either --data FOLDER or --dataset NAME --root DIR (one of them)")


def _quiet_progress_bars() -> None:
    """No transformers loading bars on ranks > 0 (rank 0 shows the run's progress)."""
    try:
        from transformers.utils import logging as hf_logging
    except ImportError:
        return
    hf_logging.disable_progress_bar()


def _trained_digest(adapter: Any, cfg: Any) -> str:
    """SHA-256 of the trained values on this rank: equal on every rank of a correct DDP run."""
    import hashlib

    from tokenadapt.tokens import get_calibration_tokens

    tokens = get_calibration_tokens(adapter.model)
    params = tokens.parameters_of(cfg.set_name) if cfg.method == "tokens" and tokens is not None else list(
        adapter.model.parameters())
    digest = hashlib.sha256()
    for param in params:
        digest.update(param.detach().float().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()


def _eval(args: argparse.Namespace) -> int:
    from tokenadapt.recipe import evaluate
    from tokenadapt.recipe.data import DepthDataset
    from tokenadapt.recipe.token_files import check_token_files

    _one_source(args)
    device = _device(args.device)
    data = dataset_from_args(args) if args.dataset is not None else DepthDataset(args.data)
    check_token_files(args.tokens)  # every input checked before the model loads
    report = evaluate(_load_model(args.model, device), data, tokens=args.tokens,
                      allow_other_model=args.allow_other_model, out_dir=args.out, depth=args.depth,
                      alignment=args.alignment, protocol=args.protocol,
                      angle_bins=None if args.angle_bins is None else tuple(args.angle_bins),
                      max_angle=args.max_angle, legacy=args.legacy, depth_cap=args.depth_cap,
                      min_depth=args.min_depth, max_depth=args.max_depth, baselines=tuple(args.baselines),
                      size=args.size, batch_size=args.batch_size)
    print(report.to_markdown())
    return EXIT_OK


def _predict(args: argparse.Namespace) -> int:
    from tokenadapt.recipe import predict
    from tokenadapt.recipe.predict import plan_outputs
    from tokenadapt.recipe.token_files import check_token_files

    device = _device(args.device)
    plan_outputs(args.inputs, args.out)  # every input checked before the model loads
    check_token_files(args.tokens)
    written = predict(_load_model(args.model, device), args.inputs, args.out, tokens=args.tokens, size=args.size,
                      allow_other_model=args.allow_other_model)
    print(f"wrote {len(written)} depth maps to {args.out}")
    return EXIT_OK


EXIT_OK, EXIT_BUG, EXIT_USAGE, EXIT_FILE, EXIT_STOPPED = 0, 1, 2, 3, 4


def describe_error(err: BaseException) -> tuple[int, str]:
    """``(exit code, one line)`` for an error that reached the command (see the module docstring).

    >>> describe_error(ValueError("steps=0; expected an int >= 1"))
    (2, 'steps=0; expected an int >= 1')
    >>> describe_error(KeyError("x"))[0]
    1
    """
    import pickle
    import zipfile

    from tokenadapt.io import TokenFileError
    from tokenadapt.recipe.errors import UnreadableFileError, read_reason
    from tokenadapt.recipe.run import TrainingError

    text = " ".join(str(err).split()) or type(err).__name__
    if isinstance(err, KeyboardInterrupt):
        return EXIT_STOPPED, "interrupted"
    cpu_oom = isinstance(err, RuntimeError) and "can't allocate memory" in text  # torch's CPU allocator
    if isinstance(err, MemoryError) or type(err).__name__ == "OutOfMemoryError" or cpu_oom:
        reason = "the CPU allocator refused" if cpu_oom else text.split(".")[0]
        return EXIT_STOPPED, f"out of memory ({reason}); lower --batch-size or --size"
    if isinstance(err, TrainingError):
        return EXIT_STOPPED, text
    if isinstance(err, FileExistsError):
        return EXIT_USAGE, text
    if isinstance(err, (UnreadableFileError, TokenFileError, FileNotFoundError)):
        return EXIT_FILE, text
    if isinstance(err, OSError):  # permission denied, disk full, a folder where a file belongs
        where = f" {err.filename!r}" if err.filename else ""
        return EXIT_FILE, f"cannot use{where}: {err.strerror or text}" if err.strerror else text
    if isinstance(err, (pickle.UnpicklingError, EOFError, zipfile.BadZipFile)):
        return EXIT_FILE, read_reason(err)
    if isinstance(err, (ValueError, TypeError, NotImplementedError, ImportError)):
        return EXIT_USAGE, text
    return EXIT_BUG, (f"unexpected {type(err).__name__}: {text}. This is likely a bug in tokenadapt; rerun with "
                      "--debug for the traceback and report it")


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command; returns its exit code (argparse exits with 2 itself for a bad command line)."""
    args = build_parser().parse_args(argv)
    handlers = {"train": _train, "eval": _eval, "predict": _predict}
    if not args.release_memory:
        from tokenadapt.runtime import keep_freed_memory

        keep_freed_memory()  # before the first large tensor: later blocks reuse the heap (no-op off glibc)
    try:
        return handlers[args.command](args)
    except (Exception, KeyboardInterrupt) as err:  # the one broad catch: the boundary to the user
        if args.debug:
            raise
        code, text = describe_error(err)
        print(f"tokenadapt {args.command}: error: {text}", file=sys.stderr)
        return code


if __name__ == "__main__":
    raise SystemExit(main())
