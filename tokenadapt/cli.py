"""The ``tokenadapt`` command: ``train``, ``eval`` and ``predict``. It only parses and calls.

Run ``tokenadapt <command> --help`` for each command's options, or
``torchrun --nproc_per_node N -m tokenadapt train ...`` for several processes.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence

from tokenadapt import __version__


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


def _train_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train calibration tokens self-supervised on perspective images",
                       description="Train calibration tokens: teacher = the model on perspective images (tokens off), "
                       "student = the model with tokens on synthetic fisheye images, loss after undoing the warp (Eq. 3).")
    p.add_argument("--model", required=True, help="a local Hugging Face depth model folder (save_pretrained layout)")
    p.add_argument("--data", required=True, help="folder of perspective images (searched recursively, jpg/png)")
    p.add_argument("--out", required=True, help="run folder: checkpoint, log.jsonl, loss.png, tokens.safetensors")
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--batch-size", type=int, default=8, help="per process (default 8)")
    p.add_argument("--lr", type=float, default=1e-4, help="Adam learning rate (paper: 1e-4)")
    p.add_argument("--size", type=_size, default=(518, 518), help="training size H or HxW (default 518)")
    p.add_argument("--m", type=int, default=8, help="tokens per block (paper: 8)")
    p.add_argument("--layers", type=_layers, default=None, help="block indices, e.g. 0,1,2 (default: all)")
    p.add_argument("--mode", choices=["layerwise", "single", "shared"], default="layerwise")
    p.add_argument("--loss", choices=["log_l1", "l1"], default="log_l1")
    p.add_argument("--loss-frame", choices=["perspective", "fisheye"], default="perspective")
    p.add_argument("--supervised", action="store_true", help="ground-truth depth as target (needs a depth dataset)")
    p.add_argument("--method", choices=["tokens", "finetune"], default="tokens", help="finetune: full fine-tuning baseline")
    p.add_argument("--source-fov", type=float, default=60.0, help="horizontal FOV of the training images (degrees)")
    p.add_argument("--camera-kind", choices=["paper", "fov"], default="paper")
    p.add_argument("--fov-range", type=float, nargs=2, default=(120.0, 200.0), metavar=("LOW", "HIGH"))
    p.add_argument("--amp", choices=["none", "bf16", "fp16"], default="none")
    p.add_argument("--teacher-cache-gb", type=float, default=0.0,
                   help="keep the teacher's predictions between epochs, up to this many GiB per process "
                        "(1 MiB per 518x518 image; skips the teacher forward from the 2nd epoch on)")
    p.add_argument("--workers", type=int, default=2, help="data loading processes")
    p.add_argument("--checkpoint-every", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default=None, help="cpu, cuda, cuda:1 ... (default: cuda if available)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out exactly where it stopped")
    p.add_argument("--strict", action="store_true", help="fail on an unreadable image instead of skipping it")


def _eval_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="evaluate base vs token files on a depth dataset folder",
                       description="Evaluate AbsRel, RMSE, d1-d3 of the base model and of each token file.")
    p.add_argument("--model", required=True, help="a local Hugging Face depth model folder")
    p.add_argument("--data", required=True, help="dataset folder (images/, depth/, optional masks/, dataset.json)")
    p.add_argument("--tokens", nargs="*", default=None, help="token files to compare with the base model")
    p.add_argument("--out", default=None, help="write results.json, results.md and figures here")
    p.add_argument("--alignment", choices=["none", "median", "scale_shift"], default=None)
    p.add_argument("--depth-cap", type=float, default=None)
    p.add_argument("--baselines", nargs="*", default=(), choices=["rectify"])
    p.add_argument("--size", type=_size, default=None)
    p.add_argument("--batch-size", type=int, default=1)
    p.add_argument("--device", default=None)


def _predict_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("predict", help="predict depth for images (no camera intrinsics needed)",
                       description="Write <name>.npy and a colorized <name>.png per image.")
    p.add_argument("inputs", nargs="+", help="image files or folders")
    p.add_argument("--model", required=True, help="a local Hugging Face depth model folder")
    p.add_argument("--out", required=True)
    p.add_argument("--tokens", default=None, help="a token file (omit for the base model)")
    p.add_argument("--size", type=_size, default=None)
    p.add_argument("--device", default=None)


def _add_memory_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument("--release-memory", action="store_true",
                   help="let malloc return freed memory to the OS between steps (default: keep it for reuse, "
                        "no page zeroing per large tensor; see tokenadapt.runtime)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tokenadapt", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"tokenadapt {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    _train_parser(sub)
    _eval_parser(sub)
    _predict_parser(sub)
    for p in sub.choices.values():
        _add_memory_flag(p)
    return parser


def _device(name: str | None) -> str:
    import torch

    if name:
        return name
    local = int(os.environ.get("LOCAL_RANK", "0"))
    return f"cuda:{local}" if torch.cuda.is_available() else "cpu"


def _train(args: argparse.Namespace) -> None:
    import torch
    import torch.distributed as dist

    from tokenadapt.models import load_depth_model
    from tokenadapt.recipe import ImageFolder, TrainConfig, train_tokens

    distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
    device = _device(args.device)
    if distributed:
        dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
        if device.startswith("cuda"):
            torch.cuda.set_device(device)
    try:
        adapter = load_depth_model(args.model, device=device)
        data = ImageFolder(args.data, args.size, crop="center", strict=args.strict)
        cfg = TrainConfig(
            steps=args.steps, batch_size=args.batch_size, lr=args.lr, size=args.size, m=args.m, layers=args.layers,
            mode=args.mode, loss=args.loss, loss_frame=args.loss_frame, supervised=args.supervised, method=args.method,
            source_fov=args.source_fov, camera_kind=args.camera_kind, fov_range=tuple(args.fov_range), amp=args.amp,
            teacher_cache_gb=args.teacher_cache_gb,
            num_workers=args.workers, checkpoint_every=args.checkpoint_every, seed=args.seed,
        )
        result = train_tokens(adapter, data, args.out, cfg, resume=args.resume)
        if not distributed or dist.get_rank() == 0:
            print(json.dumps({"steps": result.steps, "tokens": str(result.tokens_path or ""),
                              "model": str(result.model_path or ""), "interrupted": result.interrupted,
                              "skipped_images": len(data.skipped)}))
    finally:
        if distributed:
            dist.destroy_process_group()


def _eval(args: argparse.Namespace) -> None:
    from tokenadapt.recipe import evaluate

    report = evaluate(args.model, args.data, tokens=args.tokens, out_dir=args.out, alignment=args.alignment,
                      depth_cap=args.depth_cap, baselines=tuple(args.baselines), size=args.size,
                      batch_size=args.batch_size, device=args.device)
    print(report.to_markdown())


def _predict(args: argparse.Namespace) -> None:
    from tokenadapt.recipe import predict

    written = predict(args.model, args.inputs, args.out, tokens=args.tokens, size=args.size, device=args.device)
    print(f"wrote {len(written)} depth maps to {args.out}")


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    handlers = {"train": _train, "eval": _eval, "predict": _predict}
    if not args.release_memory:
        from tokenadapt.runtime import keep_freed_memory

        keep_freed_memory()  # before the first large tensor: later blocks reuse the heap (no-op off glibc)
    try:
        handlers[args.command](args)
    except (ValueError, TypeError, FileNotFoundError, FileExistsError, NotImplementedError) as err:
        print(f"tokenadapt {args.command}: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
