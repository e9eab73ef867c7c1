"""benchmarks/zero_shot.py: the priors, the texture-jittered renders, the command end to end."""

import json
import sys

import pytest
import torch
import zero_shot

from tokenadapt.fisheye import Pinhole
from tokenadapt.synthetic import SyntheticDepthDataset
from tokenadapt.synthetic.sandbox import SandboxConfig, SandboxDepthModel, save_sandbox_model


def test_prior_a_reproduces_a_map_in_its_own_span_exactly():
    basis = zero_shot.ramp_bowl_basis(2, 8, 8)
    inverse = 0.5 + 0.2 * basis[:, 1] + 0.1 * basis[:, 2]  # inverse ray distance of the form the prior fits
    fitted = zero_shot.fit_least_squares(basis, 1 / inverse, torch.ones(2, 8, 8, dtype=torch.bool))
    torch.testing.assert_close(fitted, inverse, rtol=1e-5, atol=1e-5)


def test_texture_jitter_changes_the_images_not_the_geometry():
    camera = Pinhole.from_fov(70, 16, 16)
    plain = SyntheticDepthDataset("room", camera, 3, seed=4).stack()
    jittered = zero_shot.jittered_renders("room", camera, 3, 4, jitter=0.7)
    assert torch.equal(jittered["raydist"], plain["raydist"])  # the same scenes and rays
    assert not torch.equal(jittered["image"], plain["image"])
    same = zero_shot.jittered_renders("room", camera, 3, 4, jitter=0.7)
    assert torch.equal(same["image"], jittered["image"])  # deterministic


def test_main_scores_model_and_priors_and_refuses_a_bad_jitter(tmp_path, monkeypatch, capsys):
    weights = save_sandbox_model(SandboxDepthModel(SandboxConfig(embed_dim=32, depth=2, num_heads=2, taps=(0, 0, 1, 1),
                                                                 features=8)), tmp_path / "w.safetensors")
    out = tmp_path / "zs.json"
    argv = ["zero_shot.py", "--weights", str(weights), "--families", "room", "--n", "3", "--size", "32",
            "--figure", str(tmp_path / "f.png"), "--texture-jitter", "0.5", "--json", str(out)]
    monkeypatch.setattr(sys, "argv", argv)
    zero_shot.main()
    row = json.loads(out.read_text())["results"]["pinhole 70°"]["room"]
    assert row["model"]["images"] == 3 and {"ramp", "mean map"} <= set(row)
    assert "texture jitter 0.5" in capsys.readouterr().out
    from PIL import Image
    assert Image.open(tmp_path / "f.png").size == (8 * 32 * 3, 3 * 32 * 3)  # 8 renders; image, truth, prediction
    monkeypatch.setattr(sys, "argv", [*argv[:-4], "--texture-jitter", "-1"])
    with pytest.raises(SystemExit, match="texture-jitter -1"):
        zero_shot.main()
