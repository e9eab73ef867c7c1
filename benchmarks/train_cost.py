"""One training step of the token recipe against one step of full fine-tuning (same loss), random weights.

Both steps are `TrainingRun.train_step` (tokenadapt's trainer) on the Depth Anything V2 Small architecture:
tokens = teacher forward with tokens off (no_grad) + student forward/backward with tokens on, Adam
on the tokens; finetune = forward of a frozen deepcopy teacher + student forward/backward of all
weights, Adam on all weights. Gradients are released (`zero_grad(set_to_none=True)`) before each
step so fine-tuning is not charged for holding last step's gradients through the forward (the
trainer as written does hold them; `finetune-as-is` measures that).

- time: both runs in one process, steps interleaved A B A B, median per-step seconds and the
  median of paired ratios;
- flops: FlopCounterMode over forward and backward (weight-gradient work shows up in backward);
- saved: bytes autograd keeps for backward, by op, read off the graph (parameters excluded);
- memory: each variant in its own subprocess; peak = tensors alive at the step's start (weights,
  teacher, optimizer state, gradients) + the profiler's peak of tensor bytes allocated during one
  steady-state step; ru_maxrss beside it;
- tokens-full-save: the token step with `TrainConfig(lean_convs=False)`, i.e. autograd's own frozen
  convolutions, which save their input (the trainer's default saves only the weight, see
  tokenadapt/recipe/lean.py);
- ddp: images/s of the token trainer in 2 gloo processes against 1 process, same per-process batch.

On a GPU (`--device cuda`, the default when one is visible) steps are timed with CUDA events, the
phases synchronize at each mark, the memory children read `torch.cuda.max_memory_allocated` (after
`reset_peak_memory_stats`: everything alive, weights to activations), `--amp bf16|fp16` runs the
trainer's autocast, and ddp uses NCCL, one process per GPU (2 processes only with 2 GPUs).

    python benchmarks/train_cost.py                       # everything, ~10 min on 2 idle CPU cores
    python benchmarks/train_cost.py --parts time memory   # a subset
    python benchmarks/train_cost.py --release-memory      # glibc's default malloc (see tokenadapt.runtime)
    python benchmarks/train_cost.py --device cuda --model da2-l --batch 4 --rounds 10 --parts time memory

Like the `tokenadapt` CLI, every process here first calls `tokenadapt.keep_freed_memory()` unless
`--release-memory` is given.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import devices
import torch
from devices import check_device, default_device, gpu_name, size_arg
from overhead import FLOP_MAPPING, build, machine, profile_forward
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from tokenadapt.recipe import TrainConfig, TrainingRun
from tokenadapt.runtime import keep_freed_memory


# ---------------------------------------------------------------- runs
def images(batch: int, size: tuple[int, int], seed: int = 0) -> torch.Tensor:
    return torch.rand(batch, 3, *size, generator=torch.Generator().manual_seed(seed))  # (B, 3, H, W)


SPEC: Any = "da2-s"  # the model every part builds (--model); DDP always uses da2-s
VARIANTS = ["tokens", "tokens-full-save", "finetune", "finetune-as-is", "tokens-cached", "finetune-cached"]
DECODER_VARIANTS = {"tokens+affine": "affine", "tokens+lora": "lora"}  # TrainConfig(adapt="tokens+decoder"), rank 4


def make_run(variant: str, size: tuple[int, int], batch: int, spec: Any = None, out_dir: str | None = None,
             device: str | None = None, amp: str = "none", adapter: Any = None) -> TrainingRun:
    """A `TrainingRun` for `variant` in tokens | tokens-full-save | finetune | finetune-as-is, or tokens-cached /
    finetune-cached (teacher predictions cached; the benchmark's fixed batch hits after the warm-up), or
    tokens+affine / tokens+lora (tokens and a decoder adapter, `DECODER_VARIANTS`).

    `device`: where the model is built (None: the CPU); `amp`: the trainer's autocast (none, bf16, fp16);
    `adapter`: train this one (on its device) instead of building `spec`."""
    adapter = adapter or build(spec or SPEC, image_size=size[0], device=device)
    method = "finetune" if variant.startswith("finetune") else "tokens"
    cfg = TrainConfig(batch_size=batch, size=size, method=method, m=8, lean_convs=variant != "tokens-full-save",
                      teacher_cache_gb=1.0 if variant.endswith("-cached") else 0.0, amp=amp,
                      **({"adapt": "tokens+decoder", "decoder_kind": DECODER_VARIANTS[variant], "decoder_rank": 4}
                         if variant in DECODER_VARIANTS else {}))
    run = TrainingRun(adapter, [None] * batch, cfg, Path(out_dir or tempfile.mkdtemp()))
    run.variant = variant
    return run


def step(run: TrainingRun, x: torch.Tensor) -> float:
    if run.variant != "finetune-as-is":
        run.optimizer.zero_grad(set_to_none=True)  # fair: no gradients held through the forward
    return run.train_step(x)


def persistent_bytes(run: TrainingRun) -> int:
    """Bytes of the distinct tensors alive between steps: weights, buffers, teacher, optimizer state, grads."""
    seen: dict[int, int] = {}
    modules = [run.model] + ([run.teacher.model] if run.teacher is not None else [])
    tensors = [t for m in modules for t in (*m.parameters(), *m.buffers())]
    tensors += [p.grad for p in tensors if isinstance(p, nn.Parameter) and p.grad is not None]
    tensors += [v for s in run.optimizer.state.values() for v in s.values() if torch.is_tensor(v)]
    for t in tensors:
        st = t.untyped_storage()
        seen[st.data_ptr()] = st.nbytes()
    return sum(seen.values())


def saved_bytes(run: TrainingRun, x: torch.Tensor) -> dict[str, int]:
    """Bytes autograd saved for backward in one loss forward, by node type (parameters excluded)."""
    params = {p.untyped_storage().data_ptr() for p in run.model.parameters()}
    loss = run.loss(x)
    by_op: dict[str, int] = defaultdict(int)
    seen, stack, visited = set(), [loss.grad_fn], set()
    while stack:
        node = stack.pop()
        if node is None or node in visited:
            continue
        visited.add(node)
        for attr in dir(node):
            if attr.startswith("_saved_"):
                try:
                    value = getattr(node, attr)
                except RuntimeError:
                    continue
                for t in value if isinstance(value, (tuple, list)) else [value]:
                    if torch.is_tensor(t):
                        st = t.untyped_storage()
                        if st.data_ptr() not in params and st.data_ptr() not in seen:
                            seen.add(st.data_ptr())
                            by_op[type(node).__name__] += st.nbytes()
        stack.extend(fn for fn, _ in node.next_functions)
    by_op["total"] = sum(by_op.values())
    return dict(by_op)


def step_flops(run: TrainingRun, x: torch.Tensor) -> tuple[int, int]:
    """(forward FLOPs of the step: teacher + student + warps, backward FLOPs)."""
    run.optimizer.zero_grad(set_to_none=True)
    with FlopCounterMode(display=False, custom_mapping=FLOP_MAPPING) as fwd:
        loss = run.loss(x)
    with FlopCounterMode(display=False, custom_mapping=FLOP_MAPPING) as bwd:
        loss.backward()
    return fwd.get_total_flops(), bwd.get_total_flops()


def memory_child(variant: str, size: tuple[int, int], batch: int, device: str = "cpu",
                 amp: str = "none") -> dict[str, Any]:
    """In this (fresh) process: one warm-up step, then peak tensor memory of one steady-state step."""
    run = make_run(variant, size, batch, device=None if device == "cpu" else device, amp=amp)
    x = images(batch, size).to(device)
    step(run, x)
    if run.variant != "finetune-as-is":
        run.optimizer.zero_grad(set_to_none=True)  # gradients of the last step would stay into the next forward
    if device == "cpu":
        held = persistent_bytes(run)
        window, _ = profile_forward(lambda: step(run, x))
    else:
        held, peak = devices.cuda_peak_bytes(lambda: step(run, x))  # held: everything alive at the step's start
        window = peak - held
    return {"variant": variant, "held": held, "window_peak": window, "peak": held + window,
            "maxrss": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
            "optimizer_state": sum(v.numel() * v.element_size() for s in run.optimizer.state.values()
                                   for v in s.values() if torch.is_tensor(v) and v.dim() > 0)}


def memory(variants: list[str], size: tuple[int, int], batch: int, release: bool, device: str = "cpu",
           amp: str = "none") -> list[dict[str, Any]]:
    results = []
    for v in variants:
        cmd = [sys.executable, __file__, "--child", v, "--size", f"{size[0]}x{size[1]}", "--batch", str(batch)]
        cmd += ["--release-memory"] if release else []
        cmd += ["--model", SPEC, "--device", device, "--amp", amp]
        out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
        results.append(json.loads(out.strip().splitlines()[-1]))
    return results


def wall_s(fn) -> float:
    """Seconds of `fn()` on the host clock (CPU work is done when it returns)."""
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def gpu_s(fn) -> float:
    """Seconds of `fn()` on the GPU, from CUDA events around it."""
    return devices.cuda_time_ms(fn) / 1e3


def time_steps(runs: dict[str, TrainingRun], x: torch.Tensor, rounds: int, timer=wall_s) -> dict[str, list[float]]:
    """Steps of the warmed-up `runs`, interleaved in a rotating order: seconds per step, by variant."""
    variants = list(runs)
    times: dict[str, list[float]] = {v: [] for v in variants}
    for r in range(rounds):
        for v in variants[r % len(variants):] + variants[:r % len(variants)]:
            times[v].append(timer(lambda v=v: step(runs[v], x)))
    return times


def timing(variants: list[str], size: tuple[int, int], batch: int, rounds: int, device: str = "cpu",
           amp: str = "none") -> dict[str, list[float]]:
    runs = {v: make_run(v, size, batch, device=None if device == "cpu" else device, amp=amp) for v in variants}
    x = images(batch, size).to(device)
    for run in runs.values():
        step(run, x)  # warm-up, and Adam's state exists from here on
    return time_steps(runs, x, rounds, wall_s if device == "cpu" else gpu_s)


def clock_for(device: str):
    """`time.perf_counter`; on a GPU, taken after the GPU has caught up, so a mark closes the work queued before it."""
    if device == "cpu":
        return time.perf_counter

    def now() -> float:
        torch.cuda.synchronize()
        return time.perf_counter()

    return now


def phases(variants: list[str], size: tuple[int, int], batch: int, rounds: int, device: str = "cpu",
           amp: str = "none") -> dict[str, dict[str, float]]:
    """Median seconds of each phase of a step: teacher forward, student forward, the rest of the loss
    (camera draw, warps, loss), backward, optimizer step. Forward hooks on the models time the two
    forwards; steps interleaved as in `timing`."""
    runs = {v: make_run(v, size, batch, device=None if device == "cpu" else device, amp=amp) for v in variants}
    x = images(batch, size).to(device)
    now = clock_for(device)
    marks: list[float] = []
    for run in runs.values():
        for m in [run.model] + ([run.teacher.model] if run.teacher is not None else []):
            m.register_forward_pre_hook(lambda *_: marks.append(now()))
            m.register_forward_hook(lambda *_: marks.append(now()))
        step(run, x)  # warm-up
    out: dict[str, dict[str, list[float]]] = {v: defaultdict(list) for v in variants}
    for r in range(rounds):
        for v in variants[r % len(variants):] + variants[:r % len(variants)]:
            run, marks[:] = runs[v], []
            run.optimizer.zero_grad(set_to_none=True)
            t0 = now()
            loss = run.loss(x)
            t1 = now()
            loss.backward()
            t2 = now()
            run.optimizer.step()
            t3 = now()
            # The teacher runs first in `loss`; with a warm cache it does not run at all.
            if len(marks) == 4:
                teacher, student = marks[1] - marks[0], marks[3] - marks[2]
            else:
                teacher, student = 0.0, marks[1] - marks[0]
            for k, val in (("teacher forward", teacher), ("student forward", student),
                           ("cameras, warps, loss", t1 - t0 - teacher - student), ("backward", t2 - t1),
                           ("optimizer", t3 - t2), ("step", t3 - t0)):
                out[v][k].append(val)
    return {v: {k: statistics.median(ts) for k, ts in d.items()} for v, d in out.items()}


# ---------------------------------------------------------------- DDP
def _ddp_worker(rank: int, world: int, threads: int, size, batch: int, steps: int, init: str, queue,
                release: bool, device: str = "cpu") -> None:
    import torch.distributed as dist

    if not release:
        keep_freed_memory()  # a spawned process starts with glibc's defaults
    torch.set_num_threads(threads)
    where = None if device == "cpu" else f"cuda:{rank}"  # one GPU per process
    if where is not None:
        torch.cuda.set_device(rank)  # NCCL talks to the current device: each rank its own
    if world > 1:
        dist.init_process_group("gloo" if device == "cpu" else "nccl", init_method=init, rank=rank, world_size=world)
    adapter = build("da2-s", image_size=size[0], device=where)
    cfg = TrainConfig(batch_size=batch, size=size, m=8)
    run = TrainingRun(adapter, [None] * (batch * world), cfg, Path(tempfile.mkdtemp()))
    x = images(batch, size, seed=rank).to(where or "cpu")
    now = clock_for(device)
    run.train_step(x)  # warm-up
    if world > 1:
        dist.barrier()
    t = now()
    for _ in range(steps):
        run.optimizer.zero_grad(set_to_none=True)
        run.train_step(x)
    if world > 1:
        dist.barrier()
    elapsed = now() - t
    if rank == 0:
        queue.put(world * batch * steps / elapsed)
    if world > 1:
        dist.destroy_process_group()


def ddp_throughput(world: int, threads: int, size, batch: int, steps: int, release: bool, device: str = "cpu") -> float:
    import torch.multiprocessing as mp

    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    init = f"file://{tempfile.mktemp(prefix='ta_ddp_')}"
    procs = [ctx.Process(target=_ddp_worker,
                         args=(r, world, threads, size, batch, steps, init, queue, release, device))
             for r in range(world)]
    for p in procs:
        p.start()
    rate = queue.get()
    for p in procs:
        p.join()
    return rate


# ---------------------------------------------------------------- main
def mib(b: float) -> str:
    return f"{b / 2**20:.0f} MiB"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device", choices=["cpu", "cuda"], default=default_device(), help="default: cuda when available")
    p.add_argument("--amp", choices=["none", "bf16", "fp16"], default="none", help="the trainer's autocast (fp16: cuda)")
    p.add_argument("--size", type=size_arg, default=(518, 518))
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--rounds", type=int, default=3, help="interleaved timed steps per variant")
    p.add_argument("--parts", nargs="+", default=["time", "phases", "flops", "memory", "ddp"],
                   choices=["time", "phases", "flops", "memory", "ddp"])
    p.add_argument("--variants", nargs="+", default=None, choices=VARIANTS,
                   help="time/phases only these (default: tokens tokens-full-save finetune tokens-cached "
                        "finetune-cached)")
    p.add_argument("--model", default="da2-s", choices=["da2-s", "da2-b", "da2-l", "dpt-l"])
    p.add_argument("--ddp-size", type=size_arg, default=(266, 266), help="smaller than --size so the DDP part stays short")
    p.add_argument("--ddp-steps", type=int, default=2)
    p.add_argument("--release-memory", action="store_true", help="glibc's default malloc (no keep_freed_memory)")
    p.add_argument("--child", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    check_device(p, args)
    if args.amp == "fp16" and args.device == "cpu":
        p.error("--amp fp16 needs --device cuda; use --amp bf16 on the CPU")
    if min(args.batch, args.rounds, args.ddp_steps) < 1:
        p.error(f"--batch {args.batch}, --rounds {args.rounds}, --ddp-steps {args.ddp_steps}: each must be >= 1")
    return args


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    kept = False if args.release_memory else keep_freed_memory()
    global SPEC
    SPEC = args.model
    size, dev, amp = args.size, args.device, args.amp
    if args.child:
        print(json.dumps(memory_child(args.child, size, args.batch, dev, amp)))
        return
    where = gpu_name() if dev == "cuda" else machine()
    print(f"# machine: {where}; load average at start {os.getloadavg()}; keep_freed_memory: {kept}")
    print(f"# {SPEC}, {size[0]}x{size[1]}, batch {args.batch}, m=8 on every block, fp32 weights, amp {amp}"
          + (", CUDA-event times" if dev == "cuda" else ""))
    variants = ["tokens", "tokens-full-save", "finetune"]
    timed = args.variants or variants + ["tokens-cached", "finetune-cached"]
    if "finetune" not in timed:
        timed = timed + ["finetune"]  # the reference of every ratio
    if "time" in args.parts:
        t = timing(timed, size, args.batch, args.rounds, dev, amp)
        base = t["finetune"]
        print("\n| step | median s | ratio to finetune (paired median) | all s |\n|---|---|---|---|")
        for v in timed:
            ratio = statistics.median(a / b for a, b in zip(t[v], base))
            print(f"| {v} | {statistics.median(t[v]):.2f} | {ratio:.3f} | {', '.join(f'{s:.2f}' for s in t[v])} |")
        print(f"# load average {os.getloadavg()}", flush=True)
    if "phases" in args.parts:
        ph = phases(timed, size, args.batch, args.rounds, dev, amp)
        names = list(next(iter(ph.values())))
        print("\n| phase (median s) | " + " | ".join(timed) + " |\n|---|" + "---|" * len(timed))
        for k in names:
            print(f"| {k} | " + " | ".join(f"{ph[v][k]:.3f}" for v in timed) + " |")
        print(f"# load average {os.getloadavg()}", flush=True)
    if "flops" in args.parts:
        print("\n| step | forward GFLOP | backward GFLOP | step GFLOP | ratio to finetune | saved for backward |"
              " of which conv inputs |\n|---|---|---|---|---|---|---|")
        rows = {}
        for v in variants:
            run = make_run(v, size, args.batch, device=None if dev == "cpu" else dev, amp=amp)
            x = images(args.batch, size).to(dev)
            rows[v] = step_flops(run, x), saved_bytes(run, x)
            del run
        total_ft = sum(rows["finetune"][0])
        for v, ((f, b), s) in rows.items():
            conv = s.get("ConvolutionBackward0", 0)
            print(f"| {v} | {f / 1e9:.1f} | {b / 1e9:.1f} | {(f + b) / 1e9:.1f} | {(f + b) / total_ft:.3f} "
                  f"| {mib(s['total'])} | {mib(conv)} |")
        print(f"# load average {os.getloadavg()}", flush=True)
    if "memory" in args.parts:
        res = memory(variants + ["finetune-as-is"], size, args.batch, args.release_memory, dev, amp)
        ft = next(r for r in res if r["variant"] == "finetune")["peak"]
        print("\n| step | held between steps | peak during step | peak total | ratio to finetune | optimizer state "
              "| ru_maxrss |\n|---|---|---|---|---|---|---|")
        for r in res:
            print(f"| {r['variant']} | {mib(r['held'])} | {mib(r['window_peak'])} | {mib(r['peak'])} "
                  f"| {r['peak'] / ft:.3f} | {r['optimizer_state']} B | {mib(r['maxrss'])} |")
        print(f"# load average {os.getloadavg()}", flush=True)
    if "ddp" in args.parts:
        dsize = args.ddp_size
        print(f"\n# token trainer, DA-V2-S {dsize[0]}x{dsize[1]}, batch {args.batch} per process, "
              f"{args.ddp_steps} timed steps after 1 warm-up")
        # CPU: processes x threads on the cores; GPU: one process per GPU (NCCL), threads do not matter.
        grid = [(1, 2), (2, 1), (1, 1), (2, 2)] if dev == "cpu" else [(w, 1) for w in (1, 2)[:torch.cuda.device_count()]]
        ref = grid[0]
        print(f"| processes x threads | images/s | ratio to {ref[0]} x {ref[1]} |\n|---|---|---|")
        rates = {}
        for world, threads in grid:
            rates[(world, threads)] = ddp_throughput(world, threads, dsize, args.batch, args.ddp_steps,
                                                     args.release_memory, dev)
            print(f"| {world} x {threads} | {rates[(world, threads)]:.3f} "
                  f"| {rates[(world, threads)] / rates[ref]:.3f} |", flush=True)
        print(f"# load average {os.getloadavg()}")


if __name__ == "__main__":
    main()
