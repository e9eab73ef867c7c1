"""The GPU measurements of overhead.py / train_cost.py, run on the CPU with the two GPU calls replaced."""

import contextlib
import warnings

import pytest
import torch

pytest.importorskip("transformers")

import devices
import overhead
import train_cost
from bench_helpers import TINY, fake_cuda

SIZE = {"da": (28, 28), "dpt": (32, 32)}


@pytest.mark.parametrize("family", ["da", "dpt"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_measure_device_times_interleaved_variants_and_counts_token_bytes(monkeypatch, family, dtype):
    fake_cuda(monkeypatch)
    base, tok, tokens = overhead.device_pair(TINY[family], "cpu", m=4)
    base.model.to(dtype)
    tok.model.to(dtype)
    r = overhead.measure_device(base, tok, tokens, SIZE[family], rounds=3, batch=2, warmup=1)
    assert {k: len(v) for k, v in r["times_ms"].items()} == {"base": 3, "off": 3, "on": 3}
    assert r["params"]["on"] - r["params"]["base"] == 2 * 4 * 32 * dtype.itemsize  # L * M * F * bytes
    row = overhead.device_summary("tiny", SIZE[family], r)
    assert row["dtype"] == str(dtype).removeprefix("torch.") and row["mode"] == "eager"
    assert row["token bytes"] == 2 * 4 * 32 * dtype.itemsize and row["graph breaks base/off/on"] is None
    assert tokens.enabled  # the off variant's context was left


def test_compiled_graphs_counts_graph_breaks_as_explain_does():
    def f(x):
        y = x.sin()
        torch._dynamo.graph_break()
        return y.cos()

    x = torch.rand(3)
    explained = torch._dynamo.explain(f)(x).graph_break_count
    torch._dynamo.reset()
    before = devices.compiled_graphs()
    torch.compile(f, backend="eager")(x)
    assert explained == 1 and devices.compiled_graphs() - before - 1 == explained


@pytest.mark.slow  # ~10-20 s on the 2-core dev box: Dynamo traces the model six times
def test_tokens_compile_without_graph_breaks_the_model_does_not_have(monkeypatch):
    fake_cuda(monkeypatch)
    base, tok, tokens = overhead.device_pair(TINY["da"], "cpu", m=4)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        r = overhead.measure_device(base, tok, tokens, SIZE["da"], rounds=2, batch=1, compile_backend="eager", warmup=1)
    assert not [w for w in caught if "Dynamo detected" in str(w.message)]  # e.g. tracing through a functools.cache
    assert r["graph_breaks"] == {"base": 0, "off": 0, "on": 0} and r["extra_graph_breaks"] == 0
    assert r["recompiles_while_timed"] == 0  # the off / on switch reuses its two compiled graphs
    assert r["mode"] == "compile:eager" and r["warmup_s"]["on"] > 0
    assert overhead.device_summary("tiny", SIZE["da"], r)["graph breaks base/off/on"] == "0/0/0"


class _Forward:
    """A stand-in adapter: sin, an optional graph break, cos."""

    def __init__(self, breaks: bool) -> None:
        self.breaks = breaks

    def __call__(self, x):
        y = x.sin()
        if self.breaks:
            torch._dynamo.graph_break()
        return y.cos()


class _Tokens:
    def __init__(self):
        self.disabled_calls = 0

    @contextlib.contextmanager
    def disabled(self):
        self.disabled_calls += 1
        yield


def test_graph_breaks_counts_each_variant_on_its_own():
    tokens = _Tokens()
    breaks = overhead.graph_breaks(_Forward(False), _Forward(True), tokens, torch.rand(3))
    assert breaks == {"base": 0, "off": 1, "on": 1} and tokens.disabled_calls == 1


def test_markdown_table_orders_columns_formats_floats_and_escapes_pipes():
    table = devices.markdown_table([{"a": 1.23456789, "b": "x|y"}, {"c": None, "a": 2}])
    assert table.splitlines() == ["| a | b | c |", "|---|---|---|", "| 1.235 | x\\|y |  |", "| 2 |  |  |"]
    assert devices.markdown_table([]) == ""


class _FakeRun:
    """What `train_cost.step` touches: an optimizer and train_step."""

    def __init__(self, name, log):
        self.variant, self.name, self.log = name, name, log
        self.optimizer = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=0.1)

    def train_step(self, x):
        self.log.append(self.name)
        return 0.0


def test_time_steps_rotates_the_order_every_round():
    log = []
    runs = {v: _FakeRun(v, log) for v in ("a", "b", "c")}
    times = train_cost.time_steps(runs, torch.zeros(1), rounds=3, timer=lambda fn: fn() or 1.0)
    assert log == ["a", "b", "c", "b", "c", "a", "c", "a", "b"]
    assert times == {v: [1.0, 1.0, 1.0] for v in "abc"}


def test_make_run_builds_on_the_device_with_the_trainers_autocast():
    run = train_cost.make_run("tokens", SIZE["da"], 2, spec=TINY["da"], device="cpu", amp="bf16")
    assert run.cfg.amp == "bf16" and run.adapter.device.type == "cpu" and run.lean
    assert train_cost.step(run, train_cost.images(2, SIZE["da"])) > 0


def test_overhead_cuda_main_prints_one_table_row_per_measurement(monkeypatch, capsys):
    fake_cuda(monkeypatch)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)  # parsing only; the run below is on the CPU
    monkeypatch.setattr(overhead, "MODELS", {"tiny": TINY["da"]})
    monkeypatch.setattr(overhead, "gpu_name", lambda: "pretend GPU")
    args = overhead.parse_args(["--models", "tiny", "--sizes", "28x28", "--modes", "eager", "--dtypes", "bf16", "fp32",
                                "--batch", "1", "2", "--rounds", "2"])
    args.device = "cpu"
    overhead.main_cuda(args)
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("# device: pretend GPU") and lines[1].startswith("| model | size | dtype |")
    rows = [line.split(" | ") for line in lines[3:]]
    assert [(r[2], r[4]) for r in rows] == [("float32", "1"), ("float32", "2"), ("bfloat16", "1"), ("bfloat16", "2")]
