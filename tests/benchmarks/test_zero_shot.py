"""benchmarks/zero_shot.py: the priors, the texture-jittered renders, the command end to end."""

import json
import sys
from pathlib import Path

import pytest
import torch
import zero_shot
from bench_helpers import images_worse_than_mean_map, prior_ratios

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
    assert row["pooled truth"]["block"] == 16 and row["pooled truth"]["abs_rel"] < row["ramp"]["abs_rel"]
    assert "texture jitter 0.5" in capsys.readouterr().out
    from PIL import Image
    assert Image.open(tmp_path / "f.png").size == (8 * 32 * 3, 3 * 32 * 3)  # 8 renders; image, truth, prediction
    monkeypatch.setattr(sys, "argv", [*argv[:-4], "--texture-jitter", "-1"])
    with pytest.raises(SystemExit, match="texture-jitter -1"):
        zero_shot.main()


def test_pooled_truth_is_exact_on_blockwise_constant_depth_and_coarsens_detail():
    mask = torch.ones(1, 8, 8, dtype=torch.bool)
    blocks = torch.tensor([[1.0, 2.0], [4.0, 8.0]]).repeat_interleave(4, 0).repeat_interleave(4, 1)[None]
    pooled = zero_shot.pooled_truth(blocks, mask, 4)
    assert torch.allclose(pooled[:, :2, :2], torch.full((1, 2, 2), 1.0))  # the corners keep their block's 1 / depth
    assert torch.allclose(pooled[:, 6:, 6:], torch.full((1, 2, 2), 1 / 8))
    checker = 1 + (torch.arange(8)[:, None] + torch.arange(8)[None]).remainder(2).float()[None]  # depths 1 and 2
    mask[0, 0, 0] = False  # an invalid pixel does not count towards its block's mean
    coarse = zero_shot.pooled_truth(checker, mask, 8)
    assert torch.allclose(coarse, torch.full_like(coarse, (31 * 1.0 + 32 * 0.5) / 63))


def test_main_refuses_a_bad_block(tmp_path, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["zero_shot.py", "--size", "32", "--block", "40"])
    with pytest.raises(SystemExit, match="--block 40"):
        zero_shot.main()


def test_main_refuses_a_missing_weights_file_in_one_line(tmp_path, monkeypatch):
    missing = tmp_path / "nope.safetensors"
    monkeypatch.setattr(sys, "argv", ["zero_shot.py", "--weights", str(missing), "--training-set"])
    with pytest.raises(SystemExit, match="is not a file"):
        zero_shot.main()
    assert not missing.exists()


def test_training_set_scores_the_renders_the_model_trained_on(tmp_path, monkeypatch, load_script):
    from tokenadapt_lab.sandbox_train import training_set

    weights = tmp_path / "w.safetensors"
    assert load_script("train_sandbox").main(["--recipe", "first", "--steps", "1", "--train-images", "8", "--embed-dim", "32", "--depth", "2",
                                              "--heads", "2", "--features", "8", "--families", "room", "street",
                                              "--out", str(weights)]) == 0
    data = zero_shot.recorded_training_set(str(weights))
    renders = zero_shot.training_renders(data, "street", 3)
    street = [training_set(_recipe_of(weights))[i] for i in (1, 3, 5)]  # odd items are streets
    assert torch.equal(renders["raydist"], torch.stack([item["raydist"] for item in street]))
    out = tmp_path / "fit.json"
    argv = ["zero_shot.py", "--weights", str(weights), "--training-set", "--n", "3", "--json", str(out)]
    monkeypatch.setattr(sys, "argv", argv)
    zero_shot.main()
    rows = json.loads(out.read_text())["results"]["training set"]
    assert set(rows) == {"room", "street"} and rows["street"]["model"]["images"] == 3
    for bad, message in [(["--families", "terrain"], "not trained on"), (["--fisheye", "160"], "no --fisheye")]:
        monkeypatch.setattr(sys, "argv", [*argv, *bad])
        with pytest.raises(SystemExit, match=message):
            zero_shot.main()
    save_sandbox_model(SandboxDepthModel(SandboxConfig(embed_dim=32, depth=2, num_heads=2, taps=(0, 0, 1, 1),
                                                       features=8)), tmp_path / "bare.safetensors")
    monkeypatch.setattr(sys, "argv", ["zero_shot.py", "--weights", str(tmp_path / "bare.safetensors"), "--training-set"])
    with pytest.raises(SystemExit, match="records no training recipe"):
        zero_shot.main()


def _recipe_of(weights):
    from safetensors import safe_open

    with safe_open(str(weights), "pt") as fh:
        return json.loads(fh.metadata()["extra"])["recipe"]


def test_true_zdepth_is_the_floor_of_a_perfect_z_model_and_is_left_out_past_90_degrees():
    from tokenadapt.fisheye import KannalaBrandt

    class PerfectZ(torch.nn.Module):  # predicts the exact inverse z-depth of the renders it is given, in order
        def __init__(self, zdepth):
            super().__init__()
            self.inv, self.at = 1 / zdepth.clamp_min(1e-6), 0

        def forward(self, images):
            out = self.inv[self.at : self.at + images.shape[0]]
            self.at += images.shape[0]
            return out

    pinhole = Pinhole.from_fov(90, 32, 32)
    data = SyntheticDepthDataset("room", pinhole, 3, seed=5).stack()
    row = zero_shot.score_family(PerfectZ(data["depth"]), "room", pinhole, 3, 5, 80.0)
    assert row["true zdepth"] == row["model"]  # the model is exactly the reference
    assert 0.02 < row["true zdepth"]["abs_rel"] < row["ramp"]["abs_rel"]  # not 0: z-disparity is not inverse ray distance
    wide = KannalaBrandt.equidistant(200, 32, 32)
    assert zero_shot.score_family(PerfectZ(data["depth"]), "room", wide, 3, 5, 80.0)["true zdepth"] is None


def test_split_by_height_averages_each_bucket_and_drops_unscored_images():
    def scores(values):
        return {"abs_rel": 0.0, "per_image": values}

    row = {"model": scores([0.1, 0.2, None, 0.3, 0.5]), "ramp": scores([0.2, 0.4, 0.3, 0.6, 0.5]),
           "mean map": scores([0.4, 0.4, 0.4, 0.4, 1.0])}
    low, high = zero_shot.split_by_height(row, [1.5, 2.0, 1.8, 6.0, 9.0], [2.5])
    assert low["heights"] == [0.0, 2.5] and high["heights"] == [2.5, float("inf")]
    assert low["images"] == 2 and low["model"] == pytest.approx(0.15) and low["ramp"] == pytest.approx(0.3)
    assert low["intervals"]["ramp"] == pytest.approx([0.5, 0.5])  # every image at half the prior: no spread
    assert high["images"] == 2 and high["mean map"] == pytest.approx(0.7)
    empty = zero_shot.split_by_height(row, [1.5, 2.0, 1.8, 6.0, 9.0], [1.0, 20.0])[0]
    assert empty == {"heights": [0.0, 1.0], "images": 0}


def test_camera_heights_are_those_of_the_scored_scenes():
    from tokenadapt.synthetic.scenes import sample_scene

    camera = Pinhole.from_fov(70, 16, 16)
    data = SyntheticDepthDataset("avenue", camera, 6, seed=5)
    heights = zero_shot.camera_heights("avenue", camera, 6, 5)
    assert heights == [float(sample_scene("avenue", data.scene_seed(i)).origin[1]) for i in range(6)]
    assert all(1.0 <= h <= 12.0 for h in heights)


def test_main_splits_by_height_and_refuses_bad_edges(tmp_path, monkeypatch, capsys):
    weights = save_sandbox_model(SandboxDepthModel(SandboxConfig(embed_dim=32, depth=2, num_heads=2, taps=(0, 0, 1, 1),
                                                                 features=8)), tmp_path / "w.safetensors")
    out = tmp_path / "zs.json"
    base = ["zero_shot.py", "--weights", str(weights), "--families", "town", "--n", "6", "--size", "32"]
    monkeypatch.setattr(sys, "argv", [*base, "--by-height", "2.5", "--json", str(out)])
    zero_shot.main()
    buckets = json.loads(out.read_text())["results"]["pinhole 70°"]["town"]["by height"]
    assert [b["heights"][0] for b in buckets] == [0.0, 2.5] and sum(b["images"] for b in buckets) == 6
    assert "| town | 0-2.5 m |" in capsys.readouterr().out
    for edges in (["3", "2"], ["0"], ["2", "2"]):
        monkeypatch.setattr(sys, "argv", [*base, "--by-height", *edges])
        with pytest.raises(SystemExit, match="expected increasing heights in metres above 0"):
            zero_shot.main()


BENCHMARKS = Path(__file__).resolve().parents[2] / "benchmarks"


def committed_rows(name: str) -> dict:
    """The pinhole rows of a committed ``zero_shot.py --json`` file in benchmarks/."""
    return json.loads((BENCHMARKS / name).read_text())["results"]["pinhole 70°"]


def test_the_committed_session_19_runs_say_what_results_md_says():
    # towns held out under zero-shot-9, step 4,000
    town = committed_rows("RESULTS_zero_shot_s19_town9_step4000.json")["town"]
    assert prior_ratios(town) == [0.54, 0.71] and zero_shot.credible(town)
    assert [b["images"] for b in town["by height"]] == [88, 40]
    avenue = committed_rows("RESULTS_zero_shot_s19_shipped.json")["avenue"]  # the shipped model never saw avenues
    assert zero_shot.credible(avenue) and prior_ratios(avenue)[1] == 0.60


def test_the_committed_session_20_runs_say_what_results_md_says():
    # towns held out under zero-shot-9: the snapshots, then the recipe's final weights on all nine families
    assert prior_ratios(committed_rows("RESULTS_zero_shot_s20_town9_step8000.json")["town"]) == [0.43, 0.57]
    assert prior_ratios(committed_rows("RESULTS_zero_shot_s20_town9_step12000.json")["town"]) == [0.39, 0.51]
    final = committed_rows("RESULTS_zero_shot_s20_town9_final_all.json")
    assert prior_ratios(final["town"]) == [0.39, 0.52]
    assert [b["images"] for b in final["town"]["by height"]] == [88, 40]
    assert len(final) == 9 and all(zero_shot.credible(row) for row in final.values())
    assert images_worse_than_mean_map(final["town"]) == 8


def test_the_committed_session_21_blind_test_says_what_results_md_says():
    # town and avenue held out under zero-shot-9, step 4,000: towns where session 18's zero-shot hold-out stood then
    rows = committed_rows("RESULTS_zero_shot_s21_town_avenue_step4000.json")
    assert prior_ratios(rows["town"]) == [0.84, 1.11] and not zero_shot.credible(rows["town"])
    assert prior_ratios(rows["avenue"]) == [0.85, 0.92] and not zero_shot.credible(rows["avenue"])
    assert [b["images"] for b in rows["avenue"]["by height"]] == [76, 52]
    assert images_worse_than_mean_map(rows["avenue"]) == 51


SNAPSHOTS = {  # zero-shot-9 hold-outs at steps 4,000, 8,000 and 12,000 (their final weights: test_lofo): the ratios to
    # the priors, and the images worse than (b) where RESULTS.md counts them (session 22 on)
    ("RESULTS_zero_shot_s21_tabletop9_step{}.json", "tabletop"): ([[0.69, 0.70], [0.66, 0.67], [0.57, 0.58]], None),
    ("RESULTS_zero_shot_s22_clutter9_step{}.json", "clutter"): ([[0.93, 0.88], [0.86, 0.81], [0.81, 0.76]], [30, 32, 27]),
    ("RESULTS_zero_shot_s23_terrain9_step{}.json", "terrain"): ([[0.84, 0.86], [0.76, 0.78], [0.72, 0.73]], [35, 25, 18]),
    ("RESULTS_zero_shot_s24_shaped_room9_step{}.json", "shaped_room"): (
        [[0.88, 0.82], [0.84, 0.78], [0.75, 0.70]], [32, 25, 16]),
    ("RESULTS_zero_shot_s25_room9_step{}.json", "room"): ([[0.72, 0.71], [0.60, 0.59], [0.55, 0.54]], [39, 24, 18]),
    ("RESULTS_zero_shot_s26_street9_step{}.json", "street"): ([[0.50, 0.83], [0.36, 0.60], [0.39, 0.64]], [30, 7, 1]),
    ("RESULTS_zero_shot_s28_corridor9_step{}.json", "corridor"): (  # sessions 26-28, one thread
        [[0.76, 0.76], [0.70, 0.70], [0.61, 0.62]], [36, 25, 19]),
    ("RESULTS_zero_shot_s30_corridor9_step{}.json", "corridor"): (  # the same command on two threads
        [[0.74, 0.75], [0.70, 0.71], [0.57, 0.57]], [38, 31, 15]),
}


@pytest.mark.parametrize(("pattern", "family"), SNAPSHOTS)
def test_the_committed_zero_shot_9_snapshots_say_what_results_md_says(pattern, family):
    rows = [committed_rows(pattern.format(n))[family] for n in (4000, 8000, 12000)]
    ratios, worse = SNAPSHOTS[pattern, family]
    assert [prior_ratios(row) for row in rows] == ratios
    assert worse is None or [images_worse_than_mean_map(row) for row in rows] == worse


SHIP = {  # session 28, on unseen scenes of all nine families: model / (a), model / (b), and the families failing the bar
    "zero_shot": (  # shipped in sessions 14-28
        {"room": [0.52, 0.51], "street": [0.32, 0.52], "shaped_room": [0.66, 0.61],
         "corridor": [0.38, 0.38], "clutter": [0.76, 0.71], "terrain": [0.56, 0.57],
         "town": [0.38, 0.5], "tabletop": [0.55, 0.56], "avenue": [0.55, 0.6]}, []),
    "zero_shot_9": (  # shipped since
        {"room": [0.51, 0.5], "street": [0.31, 0.52], "shaped_room": [0.67, 0.62],
         "corridor": [0.39, 0.39], "clutter": [0.77, 0.73], "terrain": [0.55, 0.56],
         "town": [0.35, 0.47], "tabletop": [0.55, 0.55], "avenue": [0.49, 0.53]}, []),
}


@pytest.mark.parametrize("name", SHIP)
def test_the_committed_session_28_ship_says_what_results_md_says(name):
    rows = committed_rows(f"RESULTS_zero_shot_s28_{name}_all.json")
    ratios, failing = SHIP[name]
    assert len(rows) == 9 and {f: prior_ratios(row) for f, row in rows.items()} == ratios
    assert [f for f, row in rows.items() if not zero_shot.credible(row)] == failing
