"""benchmarks/capacity_ladder.py --table-only: rows of several results files in one table."""

import json

import capacity_ladder


def _row(fish: float, persp: float = 0.1) -> dict:
    tests = {f"{f}/{lens}": {"abs_rel": fish if lens != "perspective" else persp}
             for f in ("room", "street") for lens in ("perspective", "kb-120", "kb-160")}
    return {"tests": tests, "trained_parameters": 8, "switchable": True}


def test_merge_reads_a_committed_results_file_and_a_run_file(tmp_path, capsys):
    run = {"0": {"base": _row(0.2), "fisheye GT (library): tokens m=8": _row(0.15)}}
    committed = {"sandbox": "shipped", "steps": 400, "seeds": {"0": {"base": _row(0.2), "oracle: tokens m=8": _row(0.18)}}}
    (tmp_path / "run.json").write_text(json.dumps(run))
    (tmp_path / "committed.json").write_text(json.dumps(committed))
    assert capacity_ladder.main(["--table-only", "--out", str(tmp_path / "run.json"), "--merge",
                                 str(tmp_path / "committed.json")]) == 0
    table = capsys.readouterr().out
    assert "| fisheye GT (library): tokens m=8 | 8 | yes | 0.150 (50%)" in table
    assert "| oracle: tokens m=8 | 8 | yes | 0.180 (20%)" in table
