"""benchmarks/capacity_ladder.py --table-only: rows of several results files in one table."""

import json
from pathlib import Path

import capacity_ladder
import pytest
from result_files import SANDBOX_KEY, sandbox_sha256


def _row(fish: float, persp: float = 0.1) -> dict:
    tests = {f"{f}/{lens}": {"abs_rel": fish if lens != "perspective" else persp}
             for f in ("room", "street") for lens in ("perspective", "kb-120", "kb-160")}
    return {"tests": tests, "trained_parameters": 8, "switchable": True}


def _table(tmp_path, capsys, out: dict, *merge: dict) -> str:
    """The table ``--table-only`` prints for results file ``out`` and the ``merge`` files."""
    paths = []
    for i, data in enumerate((out, *merge)):
        paths.append(tmp_path / f"results{i}.json")
        paths[-1].write_text(json.dumps(data))
    argv = ["--table-only", "--out", str(paths[0])] + (["--merge", *map(str, paths[1:])] if merge else [])
    assert capacity_ladder.main(argv) == 0
    return capsys.readouterr().out


def test_merge_reads_a_committed_results_file_and_a_run_file(tmp_path, capsys):
    run = {"0": {"base": _row(0.2), "fisheye GT (library): tokens m=8": _row(0.15)}}
    committed = {"sandbox": "shipped", "steps": 400, "seeds": {"0": {"base": _row(0.2), "oracle: tokens m=8": _row(0.18)}}}
    table = _table(tmp_path, capsys, run, committed)
    assert "| fisheye GT (library): tokens m=8 | 8 | yes | 0.150 (50%)" in table
    assert "| oracle: tokens m=8 | 8 | yes | 0.180 (20%)" in table


def test_the_by_angle_column_is_the_mean_over_seeds(tmp_path, capsys):
    def with_bins(row: dict, inner: float, outer: float) -> dict:
        row["tests"]["room/kb-160"]["bins"] = {"0-30": {"abs_rel": inner}, "60-90": {"abs_rel": outer}}
        return row

    run = {"0": {"base": with_bins(_row(0.2), 0.1, 0.3)}, "1": {"base": with_bins(_row(0.2), 0.2, 0.5)}}
    row = next(line for line in _table(tmp_path, capsys, run).splitlines() if line.startswith("| base |"))
    assert row.endswith("| 0.150 / - / 0.400 |")  # not seed 0's 0.100 / - / 0.300


def test_a_row_of_only_some_seeds_is_in_the_table_and_names_its_seeds(tmp_path, capsys):
    committed = {"seeds": {"0": {"base": _row(0.2)}}}
    run = {"1": {"base": _row(0.2), "oracle: decoder+head (encoder frozen)": _row(0.12)},
           "2": {"base": _row(0.2), "oracle: decoder+head (encoder frozen)": _row(0.14)}}
    table = _table(tmp_path, capsys, committed, run)
    assert "| oracle: decoder+head (encoder frozen), seeds 1 2 | 8 | yes | 0.130 ± 0.014 (70% ± 14)" in table
    assert "| base | 8 | yes | 0.200 ± 0.000 (0% ± 0)" in table


def test_new_runs_are_not_written_into_a_committed_results_file(tmp_path, capsys):
    committed = tmp_path / "committed.json"
    committed.write_text(json.dumps({"sandbox": "shipped", "seeds": {"0": {"base": _row(0.2)}}}))
    before = committed.read_bytes()
    assert capacity_ladder.main(["--out", str(committed), "--steps", "1"]) == 2
    assert "committed results file" in capsys.readouterr().err and committed.read_bytes() == before


def test_a_row_in_two_files_must_be_one_result_timings_aside(tmp_path, capsys):
    timed = {"0": {"base": {**_row(0.2), "seconds": 3.0}}}
    again = {"0": {"base": {**_row(0.2), "seconds": 9.0}, "oracle: tokens m=8": _row(0.18)}}
    assert "| oracle: tokens m=8 | 8 | yes | 0.180 (20%)" in _table(tmp_path, capsys, timed, again)
    other = {"0": {"base": _row(0.25)}}  # another sandbox's base: its gaps would be measured from the wrong base
    with pytest.raises(SystemExit, match=r"seed 0 row 'base' differs in .*results0.json and .*results1.json"):
        _table(tmp_path, capsys, timed, other)


@pytest.mark.parametrize(("content", "message"), [
    (None, "no such file"), ("{nope", "is not JSON"), ('{"0": [1, 2]}', "is not a map of seeds to rows"),
    ('{"seeds": 3}', "is not a map of seeds to rows"),
])
def test_a_merge_file_it_cannot_read_is_named_before_any_row_runs(tmp_path, capsys, content, message):
    bad, out = tmp_path / "bad.json", tmp_path / "run.json"
    if content is not None:
        bad.write_text(content)
    with pytest.raises(SystemExit, match=f"--merge {bad}.*{message}.*pass a results file capacity_ladder.py wrote"):
        capacity_ladder.main(["--out", str(out), "--steps", "1", "--merge", str(bad)])
    assert not out.exists()  # nothing ran


def test_an_unreadable_out_file_is_named_and_left_alone(tmp_path):
    out = tmp_path / "run.json"
    out.write_text("{half")
    with pytest.raises(SystemExit, match=f"--out {out} is not JSON"):
        capacity_ladder.main(["--out", str(out), "--steps", "1"])
    assert out.read_text() == "{half"


def test_rows_of_two_sandboxes_are_refused_and_one_sandbox_is_named(tmp_path, capsys):
    a = {"0": {"base": {**_row(0.2), "sandbox_sha256": "a" * 64}}}
    b = {"1": {"base": {**_row(0.2), "sandbox_sha256": "b" * 64}}}  # another seed, another model
    with pytest.raises(SystemExit, match=r"results0.json has rows of sandbox sha256 aaaaaaaaaaaa... and .*results1.json"):
        _table(tmp_path, capsys, a, b)
    assert f"sandbox: SHA-256 {'a' * 64}" in _table(tmp_path, capsys, a)
    assert "sandbox: not recorded" in _table(tmp_path, capsys, {"0": {"base": _row(0.2)}})


def test_new_rows_join_only_rows_of_the_same_weights(tmp_path):
    out = tmp_path / "run.json"
    for rows, message in [({"0": {"base": _row(0.2)}}, "record no sandbox"),
                          ({"0": {"base": {**_row(0.2), "sandbox_sha256": "c" * 64}}}, "ran on sandbox sha256 cccc")]:
        out.write_text(json.dumps(rows))
        with pytest.raises(SystemExit, match=message):
            capacity_ladder.main(["--out", str(out), "--steps", "1", "--seeds", "1"])
        assert json.loads(out.read_text()) == rows  # nothing ran, nothing written


def test_the_committed_session_29_ladder_ran_on_the_shipped_sandbox(capsys):
    path = Path(__file__).resolve().parents[2] / "benchmarks" / "RESULTS_ladder_s29.json"
    seeds = json.loads(path.read_text())["seeds"]
    assert set(seeds) == {"0", "1", "2"} and {len(rows) for rows in seeds.values()} == {6}
    assert {r[SANDBOX_KEY] for rows in seeds.values() for r in rows.values()} == {sandbox_sha256(None)}
    assert capacity_ladder.main(["--table-only", "--out", str(path)]) == 0
    assert "| oracle: tokens m=8 | 8,192 | yes | 0.118 ± 0.005 (12% ± 8) |" in capsys.readouterr().out
