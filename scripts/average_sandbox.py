"""Average the weights of several sandbox files of one run (its snapshots) into one model, as timm's
``avg_checkpoints.py`` does for classifiers (weight averaging along the trajectory, Izmailov et al. 2018).

    python scripts/average_sandbox.py runs/m.step12000.safetensors runs/m.step14000.safetensors \
        runs/m.safetensors --out runs/m.avg.safetensors

Every file must hold the same architecture (config); the average is taken in float32 and written like any
sandbox model (float16, atomically), its metadata naming the files averaged. The sandbox normalises with
GroupNorm, so there are no batch statistics to recompute after averaging; a model with running statistics
(BatchNorm) is refused.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import torch

from tokenadapt.synthetic.sandbox import SandboxDepthModel, load_sandbox_model, sandbox_metadata, save_sandbox_model


def average(paths: list[Path]) -> tuple[SandboxDepthModel, dict[str, Any]]:
    """The model whose floating-point weights are the mean of ``paths``' (one architecture), and its metadata.

    Raises:
        ValueError: fewer than two files, a file that is not a sandbox model, files of different architectures,
            or a model with batch statistics.
        FileNotFoundError: a file that does not exist.
    """
    if len(paths) < 2:
        raise ValueError(f"{len(paths)} file(s) given; average needs two or more sandbox files of one run")
    models = [load_sandbox_model(p) for p in paths]  # validates each: missing, truncated or foreign files raise
    for path, model in zip(paths[1:], models[1:]):
        if model.config != models[0].config:
            diff = {k: (v, getattr(model.config, k)) for k, v in vars(models[0].config).items()
                    if getattr(model.config, k) != v}
            raise ValueError(f"{path} is another architecture than {paths[0]}: {diff}; average snapshots of one run")
    if any(name.endswith("running_mean") for name, _ in models[0].named_buffers()):
        raise ValueError(f"{paths[0]} has batch statistics (BatchNorm): an average of its weights needs them "
                         "recomputed, which this script does not do")
    states = [m.state_dict() for m in models]
    mean = {k: torch.stack([s[k].float() for s in states]).mean(0) if v.is_floating_point() else states[-1][k]
            for k, v in states[0].items()}
    out = SandboxDepthModel(models[0].config)
    out.load_state_dict(mean)
    extras = [sandbox_metadata(p) for p in paths]
    meta = {"averaged": [str(p) for p in paths], "snapshot_steps": [e.get("snapshot_step") for e in extras],
            "recipe": extras[-1].get("recipe")}
    return out.eval(), meta


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("weights", type=Path, nargs="+", help="sandbox files of one run (snapshots, final weights)")
    parser.add_argument("--out", type=Path, required=True, help="where to write the averaged model")
    args = parser.parse_args(argv)
    if args.out.resolve() in {p.resolve() for p in args.weights}:
        parser.error(f"--out {args.out} is one of the files averaged; write the average to a new file")
    try:
        model, meta = average(args.weights)
    except (ValueError, FileNotFoundError) as err:
        parser.error(str(err))
    path = save_sandbox_model(model, args.out, extra=meta)
    print(f"wrote {path}: the mean of {len(args.weights)} files ({', '.join(map(str, args.weights))})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
