"""benchmarks/train_precision.py: times fit in fp32 and bf16 side by side; bad arguments refused."""

import pytest
import train_precision


def test_table_has_both_precisions_and_their_ratio(monkeypatch, capsys):
    from tokenadapt.synthetic.sandbox import SandboxConfig, SandboxDepthModel

    monkeypatch.setattr(train_precision, "build", lambda name: SandboxDepthModel(
        SandboxConfig(embed_dim=32, depth=2, num_heads=2, taps=(0, 0, 1, 1), features=8)))
    assert train_precision.main(["--models", "vit", "--steps", "1", "--repeats", "1", "--batch-size", "2"]) == 0
    row = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("| vit |"))
    gflop, fp32, bf16, fp32_rel, bf16_rel, ratio = (float(cell) for cell in row.strip("|").split("|")[1:])
    assert gflop > 0 and fp32 > 0 and bf16 > 0
    # the cells are rounded (times to 3 places, the ratio to 2), so the ratio of the printed times brackets it
    half = 0.0005
    assert (fp32 - half) / (bf16 + half) - 0.005 <= ratio <= (fp32 + half) / (bf16 - half) + 0.005
    assert fp32_rel == bf16_rel == 1.0  # the first model against itself


def test_models_are_compared_against_the_first_and_the_stride_2_stem_costs_fewer_flops(monkeypatch, capsys):
    from tokenadapt.synthetic.sandbox import SandboxConfig, SandboxDepthModel

    def tiny(name):
        return SandboxDepthModel(SandboxConfig(embed_dim=32, depth=2, num_heads=2, taps=(0, 0, 1, 1), features=8,
                                               stem="hybrid", decoder="unet", patch_size=16,
                                               **({"stem_widths": (8, 16, 16), "stem_stride": 2} if name == "hybrid16s2"
                                                  else {"stem_widths": (4, 8, 16, 16)})))

    monkeypatch.setattr(train_precision, "build", tiny)
    assert train_precision.main(["--models", "hybrid16", "hybrid16s2", "--precisions", "bf16", "--steps", "1",
                                 "--repeats", "1", "--batch-size", "2"]) == 0
    out = capsys.readouterr().out
    assert "| model | GFLOP/step | bf16 s/step | bf16 / hybrid16's |" in out
    rows = {line.split("|")[1].strip(): [float(c) for c in line.strip("|").split("|")[1:]]
            for line in out.splitlines() if line.startswith("| hybrid16")}
    assert rows["hybrid16"][2] == 1.0 and rows["hybrid16s2"][2] > 0
    assert train_precision.step_flops("hybrid16s2", 2, 64) < train_precision.step_flops("hybrid16", 2, 64)


def test_the_session_models_are_the_sizes_it_names():
    sizes = {name: sum(p.numel() for p in train_precision.build(name).parameters()) / 1e6 for name in train_precision.MODELS}
    assert round(sizes["vit"], 1) == 2.8 and round(sizes["hybrid"], 1) == 3.2 and round(sizes["unet"], 1) == 2.8
    assert round(sizes["hybrid16"], 2) == 2.89 and round(sizes["hybrid16s2"], 2) == 2.86


@pytest.mark.parametrize("argv", [["--steps", "0"], ["--models", "resnet"], ["--threads", "-1"]])
def test_bad_arguments_are_refused(argv, capsys):
    with pytest.raises(SystemExit) as info:
        train_precision.main(argv)
    assert info.value.code == 2 and argv[1] in capsys.readouterr().err
