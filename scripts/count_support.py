"""Count the timm model names and Hugging Face setups that take calibration tokens.

    PYTHONPATH=. python scripts/count_support.py                 # this checkout's tokenadapt
    PYTHONPATH=/path/to/other/checkout python scripts/count_support.py --families tests/core/families.py

A timm name "works" when `add_calibration_tokens` accepts the model (built with
``depth=1``, random weights, default input size; names that cannot be built with
``depth=1`` are listed and not counted as working), a forward pass with tokens
keeps the output shape and changes the output, and ``tokens.disabled()`` gives
the untouched output bit for bit. Names whose model class no backend lists are
counted as not working without being built (their class is read by stopping
timm's builder before any weights exist). A Hugging Face setup is a case or
refusal of tests/core/families.py, built and run the same way.
"""

from __future__ import annotations

import argparse
import collections
import importlib.util
import sys
import time
from pathlib import Path

import torch

import tokenadapt as ta

# Every class any version of the timm backend accepts; the others are refused by class name.
CANDIDATES = {"VisionTransformer", "VisionTransformerDistilled", "Eva", "Beit", "VisionTransformerRelPos"}


class _Found(Exception):
    pass


def timm_classes() -> dict[str, str]:
    """Model name -> model class, read without building any model."""
    import timm

    def stop(cls, *args, **kwargs):
        raise _Found(cls.__name__)

    modules = [m for n, m in list(sys.modules.items()) if n.startswith("timm.models.") and hasattr(m, "build_model_with_cfg")]
    saved = [(m, m.build_model_with_cfg) for m in modules]
    found = {}
    try:
        for m in modules:
            m.build_model_with_cfg = stop
        for name in timm.list_models():
            try:
                timm.create_model(name, pretrained=False)
            except _Found as cls:
                found[name] = str(cls)
    finally:
        for m, fn in saved:
            m.build_model_with_cfg = fn
    return found


def check(model: torch.nn.Module, call) -> str:
    """"ok" or the reason the model does not work with tokens."""
    model.eval()
    try:
        with torch.no_grad():
            base = call(model)
            tokens = ta.add_calibration_tokens(model, m=2)
            on = call(model)
            with tokens.disabled():
                off = call(model)
    except Exception as error:
        return f"{type(error).__name__}: {str(error)[:100]}"
    if on.shape != base.shape or torch.equal(on, base) or not torch.equal(off, base):
        return "wrong output"
    return "ok"


def count_timm() -> tuple[int, int, collections.Counter]:
    import timm

    classes = timm_classes()
    failures: collections.Counter = collections.Counter()
    works = 0
    for name, cls in classes.items():
        if cls not in CANDIDATES:
            continue
        torch.manual_seed(0)
        try:
            model = timm.create_model(name, pretrained=False, depth=1)
        except (AssertionError, ValueError, TypeError, IndexError) as error:
            # Per-block settings (e.g. a kv-head count per block): building it whole may not fit in memory.
            failures[f"{cls}: not built with depth=1 ({type(error).__name__})"] += 1
            print(f"  {name}: not built with depth=1: {str(error)[:80]}", flush=True)
            continue
        size = model.pretrained_cfg.get("input_size", (3, 224, 224))
        images = torch.rand(1, *size)
        verdict = check(model, lambda m, x=images: m(x))
        works += verdict == "ok"
        if verdict != "ok":
            failures[f"{cls}: {verdict}"] += 1
            print(f"  {name}: {verdict}", flush=True)
    return works, len(classes), failures


def count_hf(families_path: Path) -> tuple[int, int, list[str]]:
    spec = importlib.util.spec_from_file_location("families", families_path)
    families = importlib.util.module_from_spec(spec)
    sys.modules["families"] = families  # dataclasses look their module up while it loads
    spec.loader.exec_module(families)
    setups = [(c.name, c.build, c.size, c.run) for c in families.CASES if c.library == "transformers"]
    setups += [(r.name, r.build, 32, families._hf_run) for r in families.REFUSALS if r.library == "transformers"]
    working = []
    for name, build, size, run in setups:
        torch.manual_seed(0)
        images = torch.rand(2, 3, size, size, generator=torch.Generator().manual_seed(1))
        if check(build(), lambda m, r=run, x=images: families.features(r(m, x))[0]) == "ok":
            working.append(name)
    return len(working), len(setups), working


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--families", type=Path, default=Path(__file__).resolve().parents[1] / "tests/core/families.py")
    parser.add_argument("--skip-timm", action="store_true", help="count only the Hugging Face setups")
    parser.add_argument("--skip-hf", action="store_true", help="count only the timm names")
    args = parser.parse_args(argv)
    print(f"tokenadapt from {ta.__file__}")
    start = time.perf_counter()
    if not args.skip_hf:
        works, total, working = count_hf(args.families)
        print(f"Hugging Face setups: {works} of {total} work: {working}", flush=True)
    if not args.skip_timm:
        works, total, failures = count_timm()
        print(f"timm model names: {works} of {total} work")
        for reason, n in failures.most_common():
            print(f"  {n:4d}  {reason}")
    print(f"{time.perf_counter() - start:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
