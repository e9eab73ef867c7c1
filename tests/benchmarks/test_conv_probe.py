"""benchmarks/conv_probe.py: trains the probe on the sandbox's renders and scores unseen and training renders."""

import json

import conv_probe
import pytest


def test_probe_run_scores_every_family_and_its_training_renders(tmp_path, capsys):
    out = tmp_path / "probe.json"
    assert conv_probe.main(["--hold-out", "terrain", "--steps", "2", "--train-images", "14", "--n", "2",
                            "--widths", "8", "16", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())["results"]
    assert rows["terrain"]["held_out"] and "training set" not in rows["terrain"]
    assert rows["room"]["training set"]["model"]["images"] == 2 and rows["room"]["zero_shot"]["model"]["images"] == 2
    assert "| terrain | yes |" in capsys.readouterr().out


def test_snapshots_score_the_probe_mid_schedule(tmp_path, capsys):
    out = tmp_path / "probe.json"
    assert conv_probe.main(["--hold-out", "terrain", "--steps", "3", "--train-images", "14", "--n", "2", "--widths", "8", "16",
                            "--precision", "bf16", "--snapshot-every", "2", "--json", str(out)]) == 0
    record = json.loads(out.read_text())
    assert list(record["snapshots"]) == ["2"] and record["recipe"]["precision"] == "bf16"
    mid, final = record["snapshots"]["2"]["clutter"]["zero_shot"], record["results"]["clutter"]["zero_shot"]
    assert mid["model"]["images"] == 2 and mid["ramp"] == final["ramp"]  # the same renders, another model
    assert mid["model"]["abs_rel"] != final["model"]["abs_rel"]
    assert "after 2 steps (mid-schedule)" in capsys.readouterr().out


@pytest.mark.parametrize(("argv", "message"), [(["--hold-out", "moon"], "not scene families"),
                                               (["--hold-out", "room", "--widths", "12", "16"], "--widths"),
                                               (["--hold-out", "room", "--steps", "0"], "--steps 0"),
                                               (["--hold-out", "room", "--snapshot-every", "-2"], "--snapshot-every -2")])
def test_bad_arguments_are_refused_before_rendering(argv, message, capsys):
    with pytest.raises(SystemExit):
        conv_probe.main(argv)
    assert message in capsys.readouterr().err
