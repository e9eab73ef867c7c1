"""benchmarks/train_precision.py: times fit in fp32 and bf16 side by side; bad arguments refused."""

import pytest
import train_precision


def test_table_has_both_precisions_and_their_ratio(monkeypatch, capsys):
    from tokenadapt.synthetic.sandbox import SandboxConfig, SandboxDepthModel

    monkeypatch.setattr(train_precision, "build", lambda name: SandboxDepthModel(
        SandboxConfig(embed_dim=32, depth=2, num_heads=2, taps=(0, 0, 1, 1), features=8)))
    assert train_precision.main(["--models", "vit", "--steps", "1", "--repeats", "1", "--batch-size", "2"]) == 0
    row = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("| vit |"))
    fp32, bf16, ratio = (float(cell) for cell in row.strip("|").split("|")[1:])
    assert fp32 > 0 and bf16 > 0 and ratio > 0


def test_the_session_models_are_the_sizes_it_names():
    sizes = {name: sum(p.numel() for p in train_precision.build(name).parameters()) / 1e6 for name in train_precision.MODELS}
    assert round(sizes["vit"], 1) == 2.8 and round(sizes["hybrid"], 1) == 3.2 and round(sizes["unet"], 1) == 2.8


@pytest.mark.parametrize("argv", [["--steps", "0"], ["--models", "resnet"], ["--threads", "-1"]])
def test_bad_arguments_are_refused(argv, capsys):
    with pytest.raises(SystemExit) as info:
        train_precision.main(argv)
    assert info.value.code == 2 and argv[1] in capsys.readouterr().err
