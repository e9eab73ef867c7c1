"""device_check.py on the CPU: arguments, the time budget, the report, the refusal without CUDA, and
its measurements with the two GPU calls replaced."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

pytest.importorskip("transformers")

import device_check as dc
from bench_helpers import TINY, fake_cuda

ROOT = Path(__file__).resolve().parents[2]


class FakeClock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


def costs(clock, seconds, row=None):
    """An item that takes `seconds` of the fake clock and yields one row."""
    def rows():
        clock.now += seconds
        yield row or {"ok": True, "s": seconds}
    return rows


def test_each_stage_gets_its_share_of_the_time_left():
    clock = FakeClock()
    budget = dc.Budget(100, clock)
    assert budget.stage_end(0.1, 1.0) == pytest.approx(10)
    clock.now = 2.0  # stage 1 used 2 of its 10 s: the rest passes on
    assert budget.stage_end(0.45, 0.9) == pytest.approx(2 + 98 * 0.5)
    clock.now = 120.0
    assert budget.left() == -20 and budget.stage_end(0.15, 0.15) == 100.0  # never past the deadline


def test_a_stage_out_of_time_stops_cleanly_and_the_next_stage_still_runs(tmp_path):
    clock = FakeClock()
    stages = [dc.Stage("one", 0.5, [("slow", costs(clock, 60)), ("never", costs(clock, 1))]),
              dc.Stage("two", 0.5, [("quick", costs(clock, 1))])]
    report = dc.run_stages(stages, dc.Budget(100, clock), {"stages": []}, tmp_path, cleanup=lambda: None)
    one, two = report["stages"]
    assert one["status"].startswith("stopped") and one["not finished"] == ["never"]
    assert [r["item"] for r in one["rows"]] == ["slow"]  # what it measured is kept
    assert two["status"] == "done" and two["rows"][0]["s"] == 1
    assert not report["complete"] and dc.exit_code(report) == dc.PARTIAL
    saved = json.loads((tmp_path / "report.json").read_text())
    assert saved["stages"][0]["not finished"] == ["never"]
    md = (tmp_path / "report.md").read_text()
    assert "## one: stopped" in md and "Not finished (the stage's time ran out): never" in md


def test_a_failing_item_becomes_an_error_row_and_the_rest_run(tmp_path):
    clock = FakeClock()

    def broken():
        raise RuntimeError("CUDA out of memory")
        yield  # a generator, as the real items

    stages = [dc.Stage("one", 1.0, [("bad", broken), ("good", costs(clock, 1))])]
    report = dc.run_stages(stages, dc.Budget(100, clock), {"stages": []}, tmp_path, cleanup=lambda: None)
    rows = report["stages"][0]["rows"]
    assert rows[0] == {"item": "bad", "ok": False, "error": "RuntimeError: CUDA out of memory"}
    assert rows[1]["item"] == "good" and report["complete"] and dc.exit_code(report) == 1


def test_all_done_and_every_check_held_exits_zero(tmp_path):
    clock = FakeClock()
    stages = [dc.Stage("one", 1.0, [("a", costs(clock, 1)), ("b", costs(clock, 1, {"ms": 2.5}))])]
    report = dc.run_stages(stages, dc.Budget(100, clock), {"stages": []}, tmp_path, cleanup=lambda: None)
    assert report["complete"] and dc.exit_code(report) == 0 and report["elapsed_s"] == 2


def test_the_alarm_interrupts_an_item_inside_its_work(tmp_path):
    def sleeper():
        yield {"ok": True, "first": 1}
        time.sleep(30)
        yield {"ok": True, "second": 2}

    t = time.monotonic()
    report = dc.run_stages([dc.Stage("one", 1.0, [("sleep", sleeper)])], dc.Budget(0.3), {"stages": []}, tmp_path,
                           cleanup=lambda: None)
    assert time.monotonic() - t < 5
    stage = report["stages"][0]
    assert stage["status"].startswith("stopped") and stage["rows"] == [{"item": "sleep", "ok": True, "first": 1}]
    assert json.loads((tmp_path / "report.json").read_text())["complete"] is False


def test_the_report_is_replaced_whole_and_a_failed_write_keeps_the_last_one(tmp_path, monkeypatch):
    out = tmp_path / "new" / "folder"  # made on first write
    dc.write_report(out, {"complete": False, "stages": []})
    dc.write_report(out, {"complete": True, "stages": []})
    assert json.loads((out / "report.json").read_text())["complete"] is True
    assert sorted(p.name for p in out.iterdir()) == ["report.json", "report.md"]  # no temporary left

    class Unwritable(str):
        def encode(self, *args, **kwargs):  # fails inside the write, after the temporary is open
            raise OSError("disk full")

    monkeypatch.setattr(dc, "markdown", lambda report: Unwritable("half a table"))
    before = (out / "report.md").read_text()
    with pytest.raises(OSError):
        dc.write_report(out, {"complete": False, "stages": []})
    assert (out / "report.md").read_text() == before
    assert sorted(p.name for p in out.iterdir()) == ["report.json", "report.md"]


def test_markdown_has_the_device_and_one_table_per_set_of_columns():
    report = {"device": {"gpu": "NVIDIA H100", "driver": "550.54"}, "budget_s": 480, "elapsed_s": 12.0,
              "complete": True,
              "stages": [{"stage": "s", "status": "done", "seconds": 3.0, "not finished": [],
                          "rows": [{"item": "a", "ok": True}, {"item": "b", "ms": 1.5}, {"item": "c", "ok": False}]}]}
    md = dc.markdown(report)
    assert "- gpu: NVIDIA H100" in md and "- driver: 550.54" in md and "partial" not in md
    assert "| item | ok |\n|---|---|\n| a | True |\n| c | False |" in md and "| b | 1.5 |" in md


def test_driver_version_reads_nvidia_smi(tmp_path, monkeypatch):
    smi = tmp_path / "nvidia-smi"
    smi.write_text("#!/bin/sh\necho 550.54.15\n")
    smi.chmod(0o755)
    monkeypatch.setenv("PATH", str(tmp_path))
    assert dc.driver_version() == "550.54.15"
    monkeypatch.setenv("PATH", str(tmp_path / "nowhere"))
    assert dc.driver_version().startswith("unknown")


@pytest.mark.parametrize("argv, message", [
    ([], "--out"),
    (["--out", "r", "--budget-s", "0"], "expected seconds > 0"),
    (["--out", "r", "--batches", "0"], "must be >= 1"),
])
def test_bad_arguments_exit_2(capsys, argv, message):
    with pytest.raises(SystemExit) as exc:
        dc.parse_args(argv)
    assert exc.value.code == 2 and message in capsys.readouterr().err


def test_out_must_not_be_a_file(tmp_path, capsys):
    (tmp_path / "f").write_text("")
    with pytest.raises(SystemExit):
        dc.parse_args(["--out", str(tmp_path / "f")])
    assert "is a file" in capsys.readouterr().err


def test_without_cuda_one_line_on_stderr_exit_3_and_nothing_written(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert dc.main(["--out", str(tmp_path / "r")]) == dc.NO_CUDA
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "no CUDA device" in err
    assert not (tmp_path / "r").exists()


def test_the_command_refuses_without_cuda(tmp_path):
    env = {**os.environ, "CUDA_VISIBLE_DEVICES": "", "PYTHONPATH": str(ROOT)}
    p = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "device_check.py"), "--out", str(tmp_path / "r")],
                       capture_output=True, text=True, env=env, timeout=120)
    assert p.returncode == 3 and p.stdout == ""
    assert len(p.stderr.strip().splitlines()) == 1 and "no CUDA device" in p.stderr


def test_the_stages_run_in_the_order_of_the_issue():
    args = dc.parse_args(["--out", "r"])
    stages = dc.stages(args)
    assert [s.name[0] for s in stages] == ["1", "2", "3", "4", "5"] and sum(s.share for s in stages) == pytest.approx(1)
    labels = [label for label, _ in stages[1].items]
    assert labels[:3] == ["da2-s 518x518 eager", "da2-l 518x518 eager", "dpt-l 512x512 eager"]
    assert [label for label, _ in stages[2].items] == ["da2-s none", "da2-l none", "da2-s bf16", "da2-l bf16"]


# ---------------------------------------------------------------- the measurements, on the CPU
def test_inference_rows_yield_one_row_per_dtype_and_batch(monkeypatch):
    fake_cuda(monkeypatch)
    rows = list(dc.inference_rows(TINY["da"], (28, 28), [1, 2], ["fp32", "bf16"], rounds=2, device="cpu"))
    assert [(r["dtype"], r["batch"]) for r in rows] == [("float32", 1), ("float32", 2), ("bfloat16", 1), ("bfloat16", 2)]


@pytest.mark.parametrize("breaks, recompiles, ok", [({"base": 1, "off": 1, "on": 1}, 0, True),
                                                     ({"base": 0, "off": 0, "on": 1}, 0, False),
                                                     ({"base": 0, "off": 0, "on": 0}, 2, False)])
def test_a_compiled_row_fails_on_extra_graph_breaks_or_recompiles(monkeypatch, breaks, recompiles, ok):
    real = dc.overhead.measure_device

    def measured(base, tok, tokens, size, rounds, batch, compile_backend):  # real and eager, the case's counts
        r = real(base, tok, tokens, size, rounds, batch, None)
        extra = max(breaks["on"], breaks["off"]) - breaks["base"]
        return {**r, "graph_breaks": breaks, "extra_graph_breaks": extra, "recompiles_while_timed": recompiles}

    fake_cuda(monkeypatch)
    monkeypatch.setattr(dc.overhead, "measure_device", measured)
    (row,) = dc.inference_rows(TINY["da"], (28, 28), [1], ["fp32"], 1, compile_backend="inductor", device="cpu")
    assert row["ok"] is ok


def test_device_step_cost_compares_a_token_step_with_fine_tuning(monkeypatch):
    fake_cuda(monkeypatch)
    row = dc.device_step_cost(TINY["da"], (28, 28), 2, rounds=2, device="cpu")
    assert row["tokens s"] > 0 and row["finetune s"] > 0 and row["time ratio"] > 0
    assert 0 < row["memory ratio"] < 1  # no weight gradients, no Adam state of the weights
    assert row["tokens img/s"] == pytest.approx(2 / row["tokens s"])


def test_ddp_smoke_runs_the_trainer_in_a_one_process_world():
    row = dc.ddp_smoke(TINY["da"], (28, 28), 2, steps=1, device="cpu", backend="gloo")
    assert row["ok"] and row["backend"] == "gloo" and row["rank / world"] == "0 / 1"
    assert not torch.distributed.is_initialized()  # the group is destroyed again


def test_every_item_calls_its_measurement_with_its_own_arguments(monkeypatch):
    calls = []
    monkeypatch.setattr(dc, "inference_rows", lambda *a: calls.append(("infer", *a)) or [])
    monkeypatch.setattr(dc, "device_step_cost", lambda *a: calls.append(("train", *a)) or {})
    monkeypatch.setattr(dc, "ddp_smoke", lambda *a: calls.append(("ddp", *a)) or {})
    args = dc.parse_args(["--out", "r", "--rounds", "5", "--train-rounds", "3", "--batches", "1", "4"])
    for stage in dc.stages(args)[1:]:
        for _, rows in stage.items:
            list(rows())
    assert calls[0] == ("infer", "da2-s", (518, 518), [1, 4], ["fp32", "bf16"], 5, None)
    assert calls[2] == ("infer", "dpt-l", (512, 512), [1, 4], ["fp32", "bf16"], 5, None)
    assert calls[-4:] == [("infer", "da2-s", (518, 518), [1], ["bf16"], 5, "inductor"),
                          ("infer", "da2-s", (518, 518), [1], ["fp32"], 5, "inductor"),
                          ("infer", "da2-l", (518, 518), [1], ["bf16"], 5, "inductor"),
                          ("infer", "dpt-l", (512, 512), [1], ["bf16"], 5, "inductor")]
    assert [c[1:] for c in calls if c[0] == "train"] == [
        ("da2-s", (518, 518), 4, 3, "none"), ("da2-l", (518, 518), 4, 3, "none"),
        ("da2-s", (518, 518), 4, 3, "bf16"), ("da2-l", (518, 518), 4, 3, "bf16")]
    assert calls[-5][0] == "ddp"


def test_main_on_a_pretend_gpu_writes_the_whole_report(tmp_path, monkeypatch, capsys):
    fake_cuda(monkeypatch)
    monkeypatch.setattr(dc, "cuda_available", lambda: True)  # all work below runs on the CPU
    monkeypatch.setattr(dc, "device_info", lambda: {"gpu": "pretend", "driver": "0"})
    monkeypatch.setattr(dc, "free_gpu", lambda: None)
    tiny = [dc.Stage("2. inference", 0.6, [("tiny eager", lambda: dc.inference_rows(
                TINY["da"], (28, 28), [1], ["fp32"], 2, device="cpu"))]),
            dc.Stage("3. training", 0.2, [("tiny", lambda: [dc.device_step_cost(TINY["da"], (28, 28), 2, 1, device="cpu")])]),
            dc.Stage("4. ddp", 0.2, [("gloo", lambda: [dc.ddp_smoke(TINY["da"], (28, 28), 2, 1, "cpu", "gloo")])])]
    monkeypatch.setattr(dc, "stages", lambda args: tiny)
    # The budget counts from the module's import (its imports are part of a device slot); in a test suite that
    # import happened at collection, so start the clock here or the tests run before this one eat the budget.
    monkeypatch.setattr(dc, "STARTED", time.monotonic())
    assert dc.main(["--out", str(tmp_path / "r"), "--budget-s", "120"]) == 0
    report = json.loads((tmp_path / "r" / "report.json").read_text())
    assert report["complete"] and report["device"]["gpu"] == "pretend"
    assert [len(s["rows"]) for s in report["stages"]] == [1, 1, 1]
    assert "## 4. ddp: done" in capsys.readouterr().out
