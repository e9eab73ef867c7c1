"""benchmarks/paper_tables.py end to end at toy size: the report, and a resumed run that redoes nothing."""

import json
import sys
from pathlib import Path

import paper_tables
import pytest
from result_files import SANDBOX_KEY, sandbox_sha256

ALL = ["base", "tokens", "finetune", "rectify", "single+l1", "single+logl1", "fisheye-frame", "shared", "supervised"]


def test_runs_reports_and_resumes_without_rendering_complete_seeds(tmp_path, monkeypatch):
    out = tmp_path / "paper.md"
    argv = ["paper_tables.py", "--seeds", "0", "--steps", "1", "--test-images", "1", "--train-images", "16",
            "--variants", *ALL, "--out", str(out)]
    monkeypatch.setattr(sys, "argv", argv)
    paper_tables.main()
    raw = json.loads(out.with_suffix(".json").read_text())
    assert set(raw) == {"0"} and set(raw["0"]) == set(ALL)
    text = out.read_text()
    assert "## Table 1" in text and "--seeds 0 " in text and "--train-images 16" in text and "weights `shipped`" in text
    shipped = sandbox_sha256(None)
    assert all(row[SANDBOX_KEY] == shipped for row in raw["0"].values())  # each row names the model it ran on
    assert f"SHA-256 {shipped[:12]}..." in text

    renders = []
    original = paper_tables.ex.make_train_set
    monkeypatch.setattr(paper_tables.ex, "make_train_set", lambda cfg: renders.append(cfg.seed) or original(cfg))
    out.write_text("")
    paper_tables.main()
    assert renders == []  # seed 0 was complete: neither rendered nor trained again
    assert json.loads(out.with_suffix(".json").read_text()) == raw
    assert "## Table 1" in out.read_text()  # the report is written again from what was there


def test_the_report_names_the_sandbox_it_ran_on():
    from tokenadapt.synthetic.sandbox import SandboxConfig, SandboxDepthModel

    unet = SandboxDepthModel(SandboxConfig(img_size=32, embed_dim=32, depth=2, num_heads=2, taps=(0, 0, 1, 1), features=8,
                                           stem="hybrid", decoder="unet", patch_size=16, stem_widths=(4, 8, 8, 8)))
    assert paper_tables.sandbox_name(unet).endswith("M sandbox (hybrid ViT, patch 16, U-Net decoder)")
    vit = SandboxDepthModel(SandboxConfig(img_size=32, embed_dim=32, depth=2, num_heads=2, taps=(0, 0, 1, 1), features=8))
    assert paper_tables.sandbox_name(vit).endswith("M sandbox (ViT, patch 8, DPT decoder)")


COMMITTED = Path(__file__).resolve().parents[2] / "benchmarks" / "RESULTS_paper_s16.json"


def _split_seed_1(tmp_path):
    """The committed three-seed run cut the way two processes would leave it: seed 1's variants in two files."""
    raw = json.loads(COMMITTED.read_text())
    variants = list(raw["1"])
    a = {"0": raw["0"], "1": {v: raw["1"][v] for v in variants[:10]}, "2": raw["2"]}
    b = {"1": {v: raw["1"][v] for v in variants[10:]}}
    paths = [tmp_path / "a.json", tmp_path / "b.json"]
    for path, rows in zip(paths, (a, b)):
        path.write_text(json.dumps(rows, indent=1))
    return raw, paths


def test_merge_combines_one_seeds_variants_from_two_runs_and_reports_them_as_one(tmp_path, monkeypatch):
    raw, (a, b) = _split_seed_1(tmp_path)
    whole = tmp_path / "whole.md"
    whole.with_suffix(".json").write_text(COMMITTED.read_text())
    monkeypatch.setattr(sys, "argv", ["paper_tables.py", "--report-only", "--out", str(whole)])
    paper_tables.main()

    out = tmp_path / "merged.md"
    monkeypatch.setattr(sys, "argv", ["paper_tables.py", "--merge", str(a), str(b), "--report-only", "--out", str(out)])
    paper_tables.main()
    assert out.with_suffix(".json").read_text() == json.dumps(raw, indent=1)  # as text: NaN cells are not == NaN
    merged_text, whole_text = out.read_text(), whole.read_text()
    assert f"--merge {a} {b} --report-only" in merged_text
    assert merged_text.split("\n", 3)[3] == whole_text.split("\n", 3)[3]  # every table equals the one-file report


def test_merge_refuses_two_different_rows_under_one_name_and_writes_nothing(tmp_path, monkeypatch):
    raw, (a, b) = _split_seed_1(tmp_path)
    rows = json.loads(b.read_text())
    other = dict(rows["1"])
    name = next(iter(other))
    other[name] = raw["0"][name]  # seed 0's numbers filed under seed 1: a different run
    c = tmp_path / "c.json"
    c.write_text(json.dumps({"1": other}))
    out = tmp_path / "merged.md"
    monkeypatch.setattr(sys, "argv", ["paper_tables.py", "--merge", str(a), str(b), str(c), "--report-only",
                                      "--out", str(out)])
    with pytest.raises(SystemExit, match=f"seed 1 variant '{name}' differs between {b} and {c}"):
        paper_tables.main()
    assert not out.exists() and not out.with_suffix(".json").exists()


def test_merge_keeps_the_rows_already_at_out_and_accepts_the_same_rows_twice(tmp_path, monkeypatch):
    raw, (a, b) = _split_seed_1(tmp_path)
    out = tmp_path / "merged.md"
    out.with_suffix(".json").write_text(b.read_text())  # seed 1's last variants, from an earlier combine
    monkeypatch.setattr(sys, "argv", ["paper_tables.py", "--merge", str(a), str(a), "--report-only", "--out", str(out)])
    paper_tables.main()
    combined = json.loads(out.with_suffix(".json").read_text())
    assert {seed: set(rows) for seed, rows in combined.items()} == {seed: set(rows) for seed, rows in raw.items()}


@pytest.mark.parametrize("content, message", [
    (None, "no such file"),
    ("{not json", "is not JSON"),
    ('[1, 2]', "is not a paper_tables result"),
    ('{"0": [1]}', "is not a paper_tables result"),
])
def test_merge_names_a_file_it_cannot_use(tmp_path, content, message):
    path = tmp_path / "bad.json"
    if content is not None:
        path.write_text(content)
    with pytest.raises(SystemExit, match=f"{path}.*{message}.*pass the JSON an earlier run wrote"):
        paper_tables.merge_runs([path])


def test_report_only_without_results_says_where_it_looked(tmp_path, monkeypatch):
    out = tmp_path / "none.md"
    monkeypatch.setattr(sys, "argv", ["paper_tables.py", "--report-only", "--out", str(out)])
    with pytest.raises(SystemExit, match=f"no results at {out.with_suffix('.json')}"):
        paper_tables.main()


def _recorded(path: Path, digest: str) -> Path:
    """``path``'s rows marked as run on the sandbox with ``digest``."""
    raw = json.loads(path.read_text())
    path.write_text(json.dumps({seed: {v: {**row, SANDBOX_KEY: digest} for v, row in rows.items()}
                                for seed, rows in raw.items()}, indent=1))
    return path


def test_merge_refuses_rows_of_two_sandboxes_even_under_different_names(tmp_path, monkeypatch):
    _, (a, b) = _split_seed_1(tmp_path)
    _recorded(a, "a" * 64)  # seed 1's halves, run on two models
    _recorded(b, "b" * 64)
    out = tmp_path / "merged.md"
    monkeypatch.setattr(sys, "argv", ["paper_tables.py", "--merge", str(a), str(b), "--report-only", "--out", str(out)])
    with pytest.raises(SystemExit, match=f"{a} has rows of sandbox sha256 aaaaaaaaaaaa... and {b} rows of "
                                         "sandbox sha256 bbbbbbbbbbbb"):
        paper_tables.main()
    assert not out.exists() and not out.with_suffix(".json").exists()
    (tmp_path / "old").mkdir()
    _, (a, b) = _split_seed_1(tmp_path / "old")
    _recorded(a, "a" * 64)  # a recorded run beside one that names no model
    with pytest.raises(SystemExit, match=f"{a} has rows of sandbox .* {b} rows of sandbox \\(not recorded\\)"):
        paper_tables.merge_runs([a, b])


def test_a_run_will_not_add_rows_to_results_of_another_sandbox(tmp_path, monkeypatch):
    out = tmp_path / "paper.md"
    json_path = out.with_suffix(".json")
    json_path.write_text(COMMITTED.read_text())  # rows that record no model (session 16's)
    before = json_path.read_bytes()
    renders = []
    monkeypatch.setattr(paper_tables.ex, "make_train_set", lambda cfg: renders.append(cfg.seed))
    monkeypatch.setattr(sys, "argv", ["paper_tables.py", "--seeds", "3", "--variants", "base", "--out", str(out)])
    with pytest.raises(SystemExit, match="record no sandbox .* write this run to a new --out"):
        paper_tables.main()
    _recorded(json_path, "c" * 64)
    recorded = json_path.read_bytes()
    with pytest.raises(SystemExit, match="ran on sandbox sha256 cccccccccccc..., but --weights the shipped sandbox"):
        paper_tables.main()
    assert renders == [] and json_path.read_bytes() == recorded and not out.exists()
    assert before != recorded


def test_report_only_says_when_the_rows_name_no_sandbox_and_refuses_other_weights(tmp_path, monkeypatch):
    out = tmp_path / "old.md"
    out.with_suffix(".json").write_text(COMMITTED.read_text())
    monkeypatch.setattr(sys, "argv", ["paper_tables.py", "--report-only", "--out", str(out)])
    paper_tables.main()
    assert "SHA-256 not recorded by this older run" in out.read_text()
    _recorded(out.with_suffix(".json"), "d" * 64)
    with pytest.raises(SystemExit, match="ran on sandbox sha256 dddddddddddd"):
        paper_tables.main()


def test_a_run_of_some_variants_saves_its_rows_and_says_how_to_report_them(tmp_path, monkeypatch, capsys):
    out = tmp_path / "half.md"
    monkeypatch.setattr(sys, "argv", ["paper_tables.py", "--seeds", "0", "--steps", "1", "--test-images", "1",
                                      "--train-images", "16", "--variants", "base", "--out", str(out)])
    paper_tables.main()  # not a KeyError on the rows the report needs
    assert set(json.loads(out.with_suffix(".json").read_text())["0"]) == {"base"} and not out.exists()
    err = capsys.readouterr().err
    assert "needs variants ['tokens', 'finetune'," in err and f"--merge {out.with_suffix('.json')} OTHER.json" in err


def test_the_committed_session_29_tables_ran_on_the_shipped_sandbox_and_report_what_their_rows_hold(tmp_path, monkeypatch):
    committed = COMMITTED.with_name("RESULTS_paper_s29.json")
    raw = json.loads(committed.read_text())
    assert set(raw) == {"0", "1", "2"} and all(set(rows) == set(paper_tables.VARIANTS) for rows in raw.values())
    assert {row[SANDBOX_KEY] for rows in raw.values() for row in rows.values()} == {sandbox_sha256(None)}, (
        "the shipped sandbox changed: the paper tables (and the README's token rows) are another model's")
    out = tmp_path / "again.md"
    out.with_suffix(".json").write_text(committed.read_text())
    monkeypatch.setattr(sys, "argv", ["paper_tables.py", "--report-only", "--out", str(out)])
    paper_tables.main()
    tables = committed.with_suffix(".md").read_text().split("\n", 3)[3]
    assert out.read_text().split("\n", 3)[3] == tables  # the report is its JSON's
