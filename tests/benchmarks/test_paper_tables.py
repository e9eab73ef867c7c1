"""benchmarks/paper_tables.py end to end at toy size: the report, and a resumed run that redoes nothing."""

import json
import sys

import paper_tables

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
