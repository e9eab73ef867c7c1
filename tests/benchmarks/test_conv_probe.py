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


@pytest.mark.parametrize(("argv", "message"), [(["--hold-out", "moon"], "not scene families"),
                                               (["--hold-out", "room", "--widths", "12", "16"], "--widths"),
                                               (["--hold-out", "room", "--steps", "0"], "--steps 0")])
def test_bad_arguments_are_refused_before_rendering(argv, message, capsys):
    with pytest.raises(SystemExit):
        conv_probe.main(argv)
    assert message in capsys.readouterr().err
