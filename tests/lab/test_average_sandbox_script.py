"""scripts/average_sandbox.py: the mean of a run's snapshots, written like a sandbox model; bad inputs refused."""

import json

import pytest
import torch
from safetensors import safe_open

from tokenadapt.synthetic.sandbox import SandboxConfig, SandboxDepthModel, load_sandbox_model, save_sandbox_model

TINY = SandboxConfig(embed_dim=32, depth=2, num_heads=2, taps=(0, 0, 1, 1), features=8)


def _saved(tmp_path, name: str, seed: int, cfg: SandboxConfig = TINY, step: int | None = None):
    torch.manual_seed(seed)
    extra = {"recipe": {"families": ["room"]}, **({"snapshot_step": step} if step is not None else {})}
    return save_sandbox_model(SandboxDepthModel(cfg), tmp_path / name, extra=extra)


def test_the_average_is_the_mean_of_the_weights_and_names_its_files(tmp_path, load_script, capsys):
    a, b, c = (_saved(tmp_path, f"m.step{s}.safetensors", seed=s, step=s) for s in (1, 2, 3))
    script = load_script("average_sandbox")
    out = tmp_path / "avg.safetensors"
    assert script.main([str(a), str(b), str(c), "--out", str(out)]) == 0
    assert "the mean of 3 files" in capsys.readouterr().out
    models = [load_sandbox_model(p) for p in (a, b, c)]
    avg = load_sandbox_model(out)
    for name, value in avg.state_dict().items():
        mean = sum(m.state_dict()[name] for m in models) / 3
        assert torch.allclose(value, mean, atol=2e-3, rtol=1e-3), name  # stored in float16
    assert not torch.equal(avg.state_dict()["pos_embed"], models[-1].state_dict()["pos_embed"])
    with safe_open(str(out), framework="pt") as fh:
        extra = json.loads(fh.metadata()["extra"])
    assert extra["averaged"] == [str(a), str(b), str(c)] and extra["snapshot_steps"] == [1, 2, 3]
    assert extra["recipe"] == {"families": ["room"]}  # zero_shot.py reads the held-out families from it
    x = torch.rand(1, 3, 64, 64)
    assert torch.isfinite(avg(x)).all()


@pytest.mark.parametrize("case", ["one file", "another architecture", "out is an input", "missing", "not a model"])
def test_bad_inputs_are_refused_without_a_traceback_and_nothing_is_written(tmp_path, load_script, capsys, case):
    a = _saved(tmp_path, "a.safetensors", seed=1)
    b = _saved(tmp_path, "b.safetensors", seed=2)
    out = tmp_path / "avg.safetensors"
    if case == "another architecture":
        b = _saved(tmp_path, "b.safetensors", seed=2, cfg=SandboxConfig(embed_dim=32, depth=2, num_heads=2,
                                                                       taps=(0, 0, 1, 1), features=16))
    if case == "missing":
        b = tmp_path / "nowhere.safetensors"
    if case == "not a model":
        b.write_bytes(b"not safetensors")
    argv = {"one file": [str(a)], "out is an input": [str(a), str(b)]}.get(case, [str(a), str(b)])
    argv += ["--out", str(a if case == "out is an input" else out)]
    before = a.read_bytes()
    with pytest.raises(SystemExit) as info:
        load_script("average_sandbox").main(argv)
    assert info.value.code == 2
    err = capsys.readouterr().err
    expected = {"one file": "1 file(s) given", "another architecture": "another architecture",
                "out is an input": "is one of the files averaged", "missing": "no sandbox weights at",
                "not a model": "not a readable safetensors file"}[case]
    assert expected in err and "Traceback" not in err
    assert not out.exists() and a.read_bytes() == before
