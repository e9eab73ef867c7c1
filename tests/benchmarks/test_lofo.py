"""benchmarks/lofo.py: hold-out trainings (cached), scored against the priors on the family left out."""

import json
from pathlib import Path

import lofo
import pytest
import zero_shot
from bench_helpers import prior_ratios

TINY = ["--recipe", "first", "--steps", "2", "--train-images", "8", "--embed-dim", "32", "--depth", "2", "--heads", "2"]


def test_trains_each_hold_out_once_and_scores_the_family_it_never_saw(tmp_path, capsys):
    out = tmp_path / "lofo"
    base = ["--out", str(out), "--families", "room", "street", "--n", "4"]
    assert lofo.main([*base, "--jobs", "2", "--fisheye", "160", "--", *TINY]) == 0
    saved = json.loads((out / "lofo.json").read_text())
    assert saved["threads"] == max(1, lofo.usable_cores() // 2)  # the cores shared out among the jobs
    assert saved["recipe"] == "first"  # recorded, so the file keeps saying it when the trainer's default changes
    assert f"--threads {saved['threads']} --recipe first" in capsys.readouterr().out
    assert set(saved["train_seconds"]) == {"room", "street"}
    for family in ("room", "street"):
        assert lofo.weights_for(out, family).is_file()
        assert set(saved["results"][family]) == {"pinhole 70", "KB 160"}
        row = saved["results"][family]["pinhole 70"]
        assert row["model"]["images"] == 4 and row["ramp"]["abs_rel"] > 0
    from safetensors import safe_open
    with safe_open(str(lofo.weights_for(out, "room")), "pt") as fh:
        families = json.loads(fh.metadata()["extra"])["recipe"]["families"]
    assert "room" not in families and "street" in families  # trained without the family it is scored on
    text = (out / "lofo.md").read_text()
    assert "| room | pinhole 70 |" in text and "credible" in text

    stamp = lofo.weights_for(out, "room").stat().st_mtime_ns
    ref = lofo.weights_for(out, "street")
    assert lofo.main([*base, "--reference", str(ref), "--threads", "1", "--", *TINY]) == 0  # cached: no training
    again = json.loads((out / "lofo.json").read_text())
    assert again["train_seconds"] == {} and again["threads"] == 1 and lofo.weights_for(out, "room").stat().st_mtime_ns == stamp
    assert "reference" in again["results"]["room"]["pinhole 70"]
    assert "reference (trained on it)" in (out / "lofo.md").read_text()


@pytest.mark.parametrize(("argv", "message"), [
    (["--families", "nope"], "not scene families"),
    (["--jobs", "0"], "at least 1"),
    (["--threads", "0"], "--threads 0; expected at least 1"),
    (["--", "--threads", "2"], "pass it before --"),
    (["--reference", "missing.safetensors"], "does not exist"),
    (["--", "--hold-out", "room"], "set per family"),
])
def test_bad_arguments_are_refused_before_any_training(tmp_path, argv, message, capsys):
    with pytest.raises(SystemExit) as info:
        lofo.main(["--out", str(tmp_path / "o"), *argv])
    assert info.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_a_failed_training_stops_with_its_log(tmp_path):
    with pytest.raises(SystemExit, match="training without room failed"):
        lofo.main(["--out", str(tmp_path / "o"), "--families", "room", "--", "--steps", "0"])


def test_a_resumed_run_keeps_the_log_of_its_earlier_steps(tmp_path):
    out = tmp_path / "o"
    out.mkdir()
    (out / "lofo_room.log").write_text("step 8000/16000 loss 0.06\n")  # what the interrupted run logged
    with pytest.raises(SystemExit):
        lofo.main(["--out", str(out), "--families", "room", "--", "--steps", "0"])
    log = (out / "lofo_room.log").read_text()
    assert log.startswith("step 8000/16000 loss 0.06\n") and "--steps" in log  # the new run's refusal follows


def test_ratio_intervals_are_paired_over_the_test_images():
    import torch

    prior = torch.rand(64, generator=torch.Generator().manual_seed(0)).add(0.1).tolist()
    assert lofo.ratio_interval(prior, prior) == pytest.approx((1.0, 1.0))  # the same images: no spread at all
    half = [0.5 * p for p in prior]
    assert lofo.ratio_interval(half, prior) == pytest.approx((0.5, 0.5))
    noisy = [p * (0.6 + 0.4 * float(u)) for p, u in zip(prior, torch.rand(64, generator=torch.Generator().manual_seed(1)))]
    lo, hi = lofo.ratio_interval(noisy, prior)
    point = sum(noisy) / sum(prior)
    assert lo < point < hi and lo > 0.6 and hi < 1.0
    assert lofo.ratio_interval([*noisy, None], [*prior, 0.3]) == (lo, hi)  # an unscored image drops out of both
    with pytest.raises(ValueError, match="1 images scored by both"):
        lofo.ratio_interval([0.1, None], [0.2, 0.3])


def test_the_table_shows_each_ratio_with_its_interval():
    scores = {"abs_rel": 0.1, "delta1": 0.9, "per_image": [0.1, 0.12, 0.08]}
    prior = {"abs_rel": 0.2, "delta1": 0.7, "per_image": [0.2, 0.2, 0.2]}
    text = lofo.table({"room": {"pinhole 70": {"model": scores, "ramp": prior, "mean map": prior}}})
    assert "| 0.50 (0.40-0.60) | 0.50 (0.40-0.60) | yes |" in text
    old = {k: v for k, v in scores.items() if k != "per_image"}  # results written before per-image scores
    assert "| 0.50 | 0.50 | yes |" in lofo.table({"room": {"pinhole 70": {"model": old, "ramp": prior, "mean map": prior}}})


COMMITTED = sorted((Path(__file__).resolve().parents[2] / "benchmarks").glob("RESULTS_lofo_s*.json"))


def test_table_only_makes_one_table_of_the_committed_runs_and_says_what_is_left(capsys):
    assert len(COMMITTED) >= 4  # sessions 13, 15, 16 and 17 at least
    assert lofo.main(["--table-only", *map(str, COMMITTED)]) == 0
    out = capsys.readouterr().out
    results, source, recipe = lofo.combine(COMMITTED)
    assert recipe == "zero-shot" and "Recipe zero-shot: " in out  # every committed run held out a zero-shot family
    for family in results:
        assert f"| {family} | pinhole 70 |" in out and f"{family} {source[family]}" in out
    assert {"terrain", "clutter", "shaped_room", "street", "room", "corridor", "town"} <= set(results)
    ratios = {f: max(r["model"]["abs_rel"] / r[p]["abs_rel"] for p in ("ramp", "mean map"))
              for f, lenses in results.items() for r in lenses.values()}
    passed, failed = [f for f, q in ratios.items() if q <= 0.8], [f for f, q in ratios.items() if q > 0.8]
    assert f"{len(passed)} of 8 families pass the bar" in out  # zero-shot's eight, not the registry's nine
    assert "town" in failed and "fail: town" in out  # session 18: 1.02x prior (b) held out
    assert all(f in out.split("fail: ")[1] for f in failed)
    missing = [f for f in ("town", "tabletop") if f not in results]
    assert ("not held out yet: " + ", ".join(missing)) in out if missing else "not held out" not in out


def _run(path, family, abs_rel, argv=(), train=(), **fields):
    row = {"model": {"abs_rel": abs_rel, "delta1": 0.8}, "ramp": {"abs_rel": 0.2, "delta1": 0.6},
           "mean map": {"abs_rel": 0.2, "delta1": 0.6}}
    path.write_text(json.dumps({"argv": ["--out", "x", *argv, "--", "--steps", "9", *train],
                                "results": {family: {"pinhole 70": row}}, **fields}))
    return path


def test_table_only_says_which_families_fail():
    assert lofo.combine([])[:2] == ({}, {})
    text = lofo.summary({"room": {"pinhole 70": {"model": {"abs_rel": 0.18}, "ramp": {"abs_rel": 0.2},
                                                 "mean map": {"abs_rel": 0.3}}}}, ["room", "town"])
    assert text == "0 of 2 families pass the bar (model <= 0.8x both priors on every lens); fail: room; not held out yet: town."


def test_table_only_refuses_a_family_scored_differently_or_runs_scored_by_other_protocols(tmp_path, capsys):
    a = _run(tmp_path / "a.json", "room", 0.1)
    assert lofo.combine([a, _run(tmp_path / "same.json", "room", 0.1)])[1] == {"room": a}  # one run copied twice
    with pytest.raises(SystemExit, match=f"family 'room' is scored differently in {a} and .*b.json"):
        lofo.combine([a, _run(tmp_path / "b.json", "room", 0.12)])
    with pytest.raises(SystemExit, match=r"score by different test protocols \(--n 128 vs 64, --seed 777 vs 3\)"):
        lofo.combine([a, _run(tmp_path / "c.json", "town", 0.1, ["--n", "64", "--seed", "3"])])
    assert lofo.combine([a, _run(tmp_path / "d.json", "town", 0.1, ["--families", "town", "--threads", "2"])])[0].keys() \
        == {"room", "town"}  # settings that do not change the scores may differ


def test_table_only_counts_the_families_of_the_runs_recipe_and_refuses_two_recipes(tmp_path, capsys):
    nine = _run(tmp_path / "nine.json", "avenue", 0.1, train=["--recipe", "zero-shot-9"])
    assert lofo.main(["--table-only", str(nine)]) == 0
    out = capsys.readouterr().out
    assert "Recipe zero-shot-9: 1 of 9 families pass the bar" in out and out.rstrip().endswith("tabletop.")
    assert lofo.combine([nine])[2] == "zero-shot-9"
    eight = _run(tmp_path / "eight.json", "room", 0.1, train=["--recipe=zero-shot"])
    with pytest.raises(SystemExit, match=f"{nine} holds out families of recipe 'zero-shot-9' and {eight} of 'zero-shot'"):
        lofo.combine([nine, eight])
    old = _run(tmp_path / "old.json", "room", 0.1)  # no --recipe and none recorded: a file from before lofo.py recorded it
    assert lofo.combine([eight, old])[2] == "zero-shot"


def test_a_recorded_recipe_wins_and_unrecorded_files_stay_zero_shot_when_the_shipped_recipe_changes(tmp_path, monkeypatch):
    from tokenadapt_lab import sandbox_train

    old = _run(tmp_path / "old.json", "room", 0.1)
    recorded = _run(tmp_path / "new.json", "room", 0.1, recipe="zero-shot-9")  # trained by the default, recorded
    for shipped in ("zero-shot", "zero-shot-9"):
        monkeypatch.setattr(sandbox_train, "SHIPPED_RECIPE", shipped)
        assert lofo.combine([old])[2] == "zero-shot" and lofo.combine([recorded])[2] == "zero-shot-9"
        assert lofo.combine([])[2] == shipped  # nothing to read: the trainer's default
    bad = _run(tmp_path / "bad.json", "room", 0.1, recipe=["zero-shot"])
    with pytest.raises(SystemExit, match=r"bad.json has recipe \['zero-shot'\], not a recipe's name"):
        lofo.combine([bad])


def test_holding_out_a_family_the_recipe_never_trains_on_is_refused_before_training(tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        lofo.main(["--out", str(tmp_path / "o"), "--families", "avenue", "--", "--recipe", "zero-shot"])
    assert info.value.code == 2 and "recipe 'zero-shot' does not train on them" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
    with pytest.raises(SystemExit, match="--recipe 'best' is not a training recipe"):
        lofo.main(["--out", str(tmp_path / "o"), "--", "--recipe", "best"])


@pytest.mark.parametrize(("content", "message"), [
    (None, "no such file"), ("{nope", "is not JSON"), ('{"results": {}}', "has no 'argv' and 'results'"),
])
def test_table_only_names_a_file_it_cannot_read(tmp_path, content, message):
    path = tmp_path / "lofo.json"
    if content is not None:
        path.write_text(content)
    with pytest.raises(SystemExit, match=f"{path}.*{message}.*pass the lofo.json a run of benchmarks/lofo.py wrote"):
        lofo.main(["--table-only", str(path)])


def test_a_run_without_out_or_table_only_is_refused(capsys):
    with pytest.raises(SystemExit) as info:
        lofo.main(["--families", "room"])
    assert info.value.code == 2 and "--out is required" in capsys.readouterr().err


NINE_RATIOS = {  # zero-shot-9, step 16,000 (sessions 20-30; avenue's model is the zero-shot recipe's, session 26)
    "town": [0.39, 0.52], "tabletop": [0.58, 0.59], "clutter": [0.78, 0.73], "terrain": [0.69, 0.71],
    "shaped_room": [0.73, 0.68], "room": [0.54, 0.54], "avenue": [0.55, 0.60], "street": [0.37, 0.62],
    "corridor": [0.57, 0.57],
}
NINE = sorted((Path(__file__).resolve().parents[2] / "benchmarks").glob("RESULTS_lofo9_s*.json"))


def test_table_only_of_the_committed_zero_shot_9_runs_counts_nine_families(capsys):
    assert NINE  # sessions 20-30: every family held out of zero-shot-9 once
    assert lofo.main(["--table-only", *map(str, NINE)]) == 0
    out = capsys.readouterr().out
    results, _, recipe = lofo.combine(NINE)
    assert recipe == "zero-shot-9" and set(results) == set(NINE_RATIOS)
    passed = [f for f, lenses in results.items() if all(zero_shot.credible(r) for r in lenses.values())]
    assert len(passed) == 9 and "Recipe zero-shot-9: 9 of 9 families pass the bar" in out
    assert "not held out yet" not in out
    for family, expected in NINE_RATIOS.items():  # what RESULTS.md sessions 20-26 say
        row = results[family]["pinhole 70"]
        assert prior_ratios(row) == expected
        assert (family in passed) == (max(prior_ratios(row, digits=None)) <= 0.8)
    with pytest.raises(SystemExit, match="holds out families of recipe"):
        lofo.combine([*NINE, *COMMITTED])  # the zero-shot runs make a table of their own
