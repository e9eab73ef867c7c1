"""scripts/train_sandbox.py: the architecture and recipe flags reach the weights file; bad sizes are refused."""

import json

import pytest
from safetensors import safe_open


def test_flags_are_recorded_in_the_weights(tmp_path, load_script):
    out = tmp_path / "s.safetensors"
    assert load_script("train_sandbox").main(["--recipe", "first", "--steps", "1", "--train-images", "16", "--embed-dim", "32", "--depth", "2", "--heads", "2",
                           "--patch-size", "4", "--features", "8", "--augment", "--hold-out", "street", "--stem", "conv",
                           "--out", str(out)]) == 0
    with safe_open(str(out), "pt") as fh:
        meta = fh.metadata()
    config, recipe = json.loads(meta["config"]), json.loads(meta["extra"])["recipe"]
    assert (config["patch_size"], config["features"], config["depth"], config["taps"]) == (4, 8, 2, [0, 0, 0, 1])
    assert config["stem"] == "conv"
    assert recipe["augment"] is not None and recipe["families"] == ["room"]  # the first recipe's rooms and streets
    assert json.loads(meta["extra"])["device"] == "cpu"


@pytest.mark.parametrize(("argv", "message"), [
    (["--patch-size", "5"], "--patch-size 5; expected a divisor"),
    (["--steps", "0"], "--steps 0; expected a positive integer"),
    (["--train-images", "-3"], "--train-images -3"),
    (["--device", "nonsense"], "--device nonsense"),
    (["--stem", "hybrid", "--patch-size", "4"], "--stem hybrid with --patch-size 4"),
    (["--snapshot-every", "-1"], "--snapshot-every -1"),
    (["--stem-widths", "16", "32", "64"], "add --stem hybrid"),
    (["--stem", "hybrid", "--stem-widths", "16", "0", "64"], "--stem-widths 16 0 64: stem='hybrid'"),
    (["--precision", "fp16"], "invalid choice: 'fp16'"),
    (["--decoder", "unet"], "--decoder unet with --stem patch"),
    (["--no-pos-embed"], "pos_embed=False with stem='patch'"),
    (["--stem", "hybrid", "--patch-size", "16"], "or 16 with --decoder unet"),
    (["--stem", "hybrid", "--decoder", "unet", "--patch-size", "16"], "16 with four"),
    (["--lr", "0"], "--lr 0.0; expected a learning rate"),
    (["--warmup", "-5"], "--warmup -5; expected 0 or more"),
    (["--stem-stride", "2"], "stem_stride=2 with stem='patch'"),
    (["--stem", "hybrid", "--decoder", "unet", "--patch-size", "16", "--stem-stride", "2", "--stem-widths", "8", "16"],
     "16 with three"),
    (["--hold-out", "terrain"], "--hold-out terrain: not among the families this run trains on (room street)"),
    (["--recipe", "zero-shot", "--hold-out", "avenue"], "--hold-out avenue: not among the families"),
    (["--hold-out", "room", "street"], "--hold-out room street leaves no family to train on"),
    (["--hold-out", "bogus"], "held_out=['bogus'] are not scene families"),
    (["--families", "room", "bogus"], "--families bogus: not scene families"),
])
def test_bad_sizes_are_refused_before_rendering(tmp_path, argv, message, capsys, load_script):
    with pytest.raises(SystemExit) as info:
        load_script("train_sandbox").main(["--recipe", "first", *argv, "--out", str(tmp_path / "s.safetensors")])
    assert info.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "s.safetensors").exists()


def test_hybrid_stem_is_recorded_and_its_training_set_re_renders_item_by_item(tmp_path, load_script):
    import torch

    from tokenadapt_lab.sandbox_train import training_set

    out = tmp_path / "h.safetensors"
    assert load_script("train_sandbox").main(["--recipe", "first", "--steps", "1", "--train-images", "6", "--embed-dim", "32", "--depth", "2",
                                              "--heads", "2", "--features", "8", "--stem", "hybrid",
                                              "--stem-widths", "8", "16", "24", "--decoder", "unet", "--lr", "1e-3", "--no-pos-embed",
                                              "--warmup", "0", "--families",
                                              "room", "clutter", "--out", str(out)]) == 0
    with safe_open(str(out), "pt") as fh:
        meta = fh.metadata()
    config = json.loads(meta["config"])
    assert config["stem"] == "hybrid" and config["stem_widths"] == [8, 16, 24] and config["decoder"] == "unet"
    assert config["pos_embed"] is False
    recipe = json.loads(meta["extra"])["recipe"]
    assert (recipe["lr"], recipe["warmup"]) == (1e-3, 0)
    train, val = training_set(recipe), training_set(recipe, "val")
    assert len(train) == 6 and len(val) == recipe["val_images"] and train.families == ("room", "clutter")
    again = training_set(recipe)[3]
    assert train.family_of(3) == "clutter" and torch.equal(train[3]["image"], again["image"])  # deterministic by item
    assert not torch.equal(train[0]["image"], val[0]["image"])  # validation renders are other scenes
    with pytest.raises(ValueError, match="split='test'"):
        training_set(recipe, "test")


def test_bf16_snapshots_are_written_beside_the_weights_with_their_step(tmp_path, load_script):
    from tokenadapt.synthetic.sandbox import load_sandbox_model
    from tokenadapt_lab.sandbox_train import snapshot_path

    out = tmp_path / "b.safetensors"
    assert load_script("train_sandbox").main(["--recipe", "first", "--steps", "4", "--train-images", "6", "--embed-dim", "32", "--depth", "2",
                                              "--heads", "2", "--features", "8", "--precision", "bf16",
                                              "--snapshot-every", "2", "--out", str(out)]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b.safetensors", "b.step2.safetensors"]
    assert snapshot_path(out, 2) == tmp_path / "b.step2.safetensors"
    metas = []
    for path in (out, snapshot_path(out, 2)):
        with safe_open(str(path), "pt") as fh:
            metas.append(json.loads(fh.metadata()["extra"]))
        load_sandbox_model(path)  # each a complete model file
    final, snap = metas
    assert final["recipe"]["precision"] == "bf16" and snap["recipe"] == final["recipe"]
    assert snap["snapshot_step"] == 2 and "snapshot_step" not in final and snap["final_loss"] is None


def test_a_stride_2_stem_is_recorded(tmp_path, load_script):
    from tokenadapt.synthetic.sandbox import load_sandbox_model

    out = tmp_path / "s2.safetensors"
    assert load_script("train_sandbox").main(["--recipe", "first", "--steps", "1", "--train-images", "4", "--embed-dim", "32", "--depth", "2",
                                              "--heads", "2", "--stem", "hybrid", "--decoder", "unet", "--patch-size", "16",
                                              "--stem-stride", "2", "--stem-widths", "8", "16", "24",
                                              "--out", str(out)]) == 0
    config = load_sandbox_model(out).config
    assert (config.stem_stride, config.stem_widths, config.patch_size) == (2, (8, 16, 24), 16)


def test_a_named_recipe_sets_the_defaults_and_flags_replace_its_options(tmp_path, load_script):
    import dataclasses

    from tokenadapt.synthetic import family_names
    from tokenadapt_lab.sandbox_train import RECIPES

    zero_shot = RECIPES["zero-shot"]
    assert zero_shot.families == family_names()[:8] and zero_shot.model.stem == "hybrid"
    assert RECIPES["zero-shot-9"] == dataclasses.replace(zero_shot, families=family_names())  # and avenue
    out = tmp_path / "z.safetensors"
    assert load_script("train_sandbox").main(["--recipe", "zero-shot", "--stem", "hybrid", "--steps", "1", "--train-images", "4",
                                              "--hold-out", "terrain", "--out", str(out)]) == 0
    with safe_open(str(out), "pt") as fh:
        recipe = json.loads(fh.metadata()["extra"])["recipe"]
    expected = dataclasses.replace(zero_shot, steps=1, train_images=4,
                                   families=tuple(f for f in family_names()[:8] if f != "terrain"))
    assert recipe == json.loads(json.dumps(expected.to_dict()))  # every other option is the recipe's


def test_hold_out_leaves_families_out_of_those_named(tmp_path, load_script):
    out = tmp_path / "f.safetensors"
    assert load_script("train_sandbox").main(["--recipe", "first", "--steps", "1", "--train-images", "4", "--embed-dim", "32",
                                              "--depth", "2", "--heads", "2", "--families", "room", "clutter", "town",
                                              "--hold-out", "clutter", "--out", str(out)]) == 0
    with safe_open(str(out), "pt") as fh:
        assert json.loads(fh.metadata()["extra"])["recipe"]["families"] == ["room", "town"]


def test_town_and_avenue_held_out_of_zero_shot_9_train_what_town_held_out_of_zero_shot_trains(load_script):
    # why session 21's blind test retrained session 18's model: the two recipes differ by avenue alone
    import argparse
    import dataclasses

    from tokenadapt_lab.sandbox_train import RECIPES

    script, parser = load_script("train_sandbox"), argparse.ArgumentParser()

    def without(recipe: str, held_out: list[str]) -> dict:
        cfg = RECIPES[recipe]
        return dataclasses.replace(cfg, families=script.hold_out(cfg.families, held_out, parser)).to_dict()

    assert without("zero-shot-9", ["town", "avenue"]) == without("zero-shot", ["town"])
    assert without("zero-shot-9", ["town"]) != without("zero-shot", ["town"])


def test_an_unknown_recipe_is_refused(tmp_path, capsys, load_script):
    with pytest.raises(SystemExit) as info:
        load_script("train_sandbox").main(["--recipe", "best", "--out", str(tmp_path / "s.safetensors")])
    assert info.value.code == 2 and "--recipe: invalid choice: 'best'" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_the_shipped_weights_record_the_shipped_recipe():
    """``SHIPPED_RECIPE`` names what trained ``tokenadapt/synthetic/weights/sandbox.safetensors``: the demo's first-use
    training and ``scripts/train_sandbox.py`` without flags reproduce that file, not another recipe."""
    from tokenadapt.synthetic import default_weights_path, sandbox_metadata
    from tokenadapt_lab.sandbox_train import RECIPES, SHIPPED_RECIPE

    recorded = sandbox_metadata(default_weights_path())["recipe"]
    assert recorded == json.loads(json.dumps(RECIPES[SHIPPED_RECIPE].to_dict()))


def test_avenue_held_out_of_zero_shot_9_trains_the_zero_shot_recipe(tmp_path, load_script):
    """Why session 26 scored the weights shipped since b16f5ad (``zero-shot``, sha256 5909b05c...) as the avenue
    hold-out of ``zero-shot-9`` instead of retraining: the command ``lofo.py`` runs for it builds exactly the
    ``zero-shot`` recipe (the same eight families in the same order, the same seed and options), and training is
    deterministic on one CPU kind (session 20 reproduced session 19 bit for bit)."""
    from tokenadapt_lab.sandbox_train import RECIPES

    script, built = load_script("train_sandbox"), []

    def capture(cfg, **_):
        built.append(cfg)
        raise SystemExit(0)  # stop before anything renders

    script.train_sandbox = capture
    with pytest.raises(SystemExit):
        script.main(["--recipe", "zero-shot-9", "--hold-out", "avenue", "--out", str(tmp_path / "a.safetensors"),
                     "--threads", "2", "--snapshot-every", "2000", "--resume"])
    assert len(built) == 1 and not any(tmp_path.iterdir())
    assert built[0].to_dict() == RECIPES["zero-shot"].to_dict()
    assert built[0].families == RECIPES["zero-shot"].families and "avenue" in RECIPES["zero-shot-9"].families
