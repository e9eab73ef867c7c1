"""benchmarks/token_scale.py: the share of the gap per sandbox size, from ladder results files."""

import json
from pathlib import Path

import pytest
import token_scale

from tokenadapt.synthetic.sandbox import SandboxConfig, SandboxDepthModel, save_sandbox_model


def _ladder(base: float, persp: float, rows: dict[str, float]) -> dict:
    def tests(fish: float) -> dict:
        return {"room/kb-160": {"abs_rel": fish}, "room/perspective": {"abs_rel": persp}}
    return {"base": {"tests": tests(base)}, **{row: {"tests": tests(value)} for row, value in rows.items()}}


@pytest.fixture
def runs(tmp_path):
    out = []
    for width, closed in ((32, 0.0), (64, 0.5)):
        weights = save_sandbox_model(SandboxDepthModel(SandboxConfig(embed_dim=width, depth=2, num_heads=2, taps=(0, 0, 1, 1),
                                                                     features=8)), tmp_path / f"w{width}.safetensors")
        # base 0.2 against 0.1 on perspective: a row at 0.2 - closed * 0.1 closes `closed` of the gap.
        seeds = {"0": _ladder(0.2, 0.1, {"oracle: tokens m=8": 0.2 - closed * 0.1}),
                 "1": _ladder(0.2, 0.1, {"oracle: tokens m=8": 0.2 - (closed + 0.1) * 0.1})}
        path = tmp_path / f"ladder_w{width}.json"
        path.write_text(json.dumps(seeds))
        out.append((str(path), str(weights)))
    return out


def test_table_orders_by_size_and_gives_mean_and_std_of_the_share(runs, tmp_path):
    records = token_scale.summarize(runs[::-1], ["oracle: tokens m=8"], ["room"], ["kb-160"])
    assert [r["parameters"] for r in records] == sorted(r["parameters"] for r in records)
    assert records[1]["rows"]["oracle: tokens m=8"]["room/kb-160"] == pytest.approx([0.5, 0.6])
    text = token_scale.table(records, ["oracle: tokens m=8"], ["room"], ["kb-160"])
    assert "55% ± 7" in text and "5% ± 7" in text and "0.200 (0.100)" in text


def test_main_writes_the_plot_and_refuses_a_missing_file(runs, tmp_path, capsys):
    argv = [a for run in runs for a in ("--run", *run)] + ["--rows", "oracle: tokens m=8", "--families", "room",
                                                            "--lenses", "kb-160", "--plot", str(tmp_path / "p.png")]
    assert token_scale.main(argv) == 0
    assert (tmp_path / "p.png").stat().st_size > 1000
    assert token_scale.main(["--run", str(tmp_path / "nope.json"), runs[0][1]]) == 2
    assert "nope.json" in capsys.readouterr().err


def test_sizes_recorded_by_an_earlier_session_join_the_table(runs, tmp_path, capsys):
    recorded = {"9.5M": {"weights": "runs/gone.safetensors", "ladder": json.loads(Path(runs[1][0]).read_text())}}
    (tmp_path / "scale.json").write_text(json.dumps(recorded))
    records = token_scale.summarize(runs, ["oracle: tokens m=8"], ["room"], ["kb-160"], [(str(tmp_path / "scale.json"), "9.5M")])
    assert [r["parameters"] for r in records][-1] == 9_500_000 and records[-1]["seeds"] == ["0", "1"]
    argv = ["--recorded", str(tmp_path / "scale.json"), "22.7M", "--rows", "oracle: tokens m=8"]
    assert token_scale.main(argv) == 2
    assert "records the sizes ['9.5M'], not '22.7M'" in capsys.readouterr().err
    assert token_scale.main([]) == 2
