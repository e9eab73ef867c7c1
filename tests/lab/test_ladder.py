"""The capacity ladder at toy size: every kind of row trains, scores and leaves the base model alone."""

import torch

from tokenadapt.synthetic import SandboxConfig, SandboxDepthModel
from tokenadapt_lab.ladder import LadderConfig, gap_closed, make_sets, run_row


def test_rows_of_every_kind_run_and_switch_off_where_they_can():
    torch.manual_seed(0)
    model = SandboxDepthModel(SandboxConfig(depth=2, taps=(0, 1, 1, 1), embed_dim=48, num_heads=2)).eval()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    cfg = LadderConfig(families=("room",), lenses=(160.0,), train_images=8, test_images=2, steps=2, batch_size=4)
    sets = make_sets(cfg)
    assert sorted(sets.tests) == ["room/kb-160", "room/perspective"]
    rows = ["base", "oracle: tokens m=8", "oracle: LoRA r=1 (attn)", "oracle: decoder+head (encoder frozen)",
            "oracle: decoder affine (switchable)", "recipe + raydist + axis tilt 30-80",
            "recipe + raydist + tilt + decoder affine", "rectify f -5%"]
    results = {row: run_row(row, model, sets, cfg) for row in rows}
    persp = results["base"]["tests"]["room/perspective"]["abs_rel"]
    # switchable rows give the base model's perspective numbers exactly (the adapter is off there)
    for row in ("oracle: tokens m=8", "oracle: LoRA r=1 (attn)", "recipe + raydist + axis tilt 30-80",
                "oracle: decoder affine (switchable)", "recipe + raydist + tilt + decoder affine"):
        assert results[row]["switchable"] and results[row]["tests"]["room/perspective"]["abs_rel"] == persp, row
    assert not results["oracle: decoder+head (encoder frozen)"]["switchable"]
    assert results["oracle: tokens m=8"]["trained_parameters"] == 2 * 8 * 48
    assert results["oracle: LoRA r=1 (attn)"]["trained_parameters"] == 2 * (48 + 144 + 48 + 48)  # qkv and proj, r=1
    assert "bins" in results["base"]["tests"]["room/kb-160"]
    assert results["rectify f -5%"]["tests"]["room/kb-160"]["covered"] <= 1.0
    assert isinstance(gap_closed(results, "oracle: tokens m=8", "room", "kb-160"), float)
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())  # rows work on copies


def test_ground_truth_rows_train_through_the_library_and_match_the_oracle_loss():
    from tokenadapt.recipe.loss import fisheye_depth_loss
    from tokenadapt_lab.ladder import OracleRenders

    torch.manual_seed(0)
    model = SandboxDepthModel(SandboxConfig(depth=2, taps=(0, 1, 1, 1), embed_dim=48, num_heads=2)).eval()
    cfg = LadderConfig(families=("room",), lenses=(160.0,), train_images=8, test_images=2, steps=2, batch_size=4)
    sets = make_sets(cfg)
    base = run_row("base", model, sets, cfg)
    row = run_row("fisheye GT (library): tokens m=8 + decoder LoRA r=4", model, sets, cfg)
    assert row["switchable"] and row["trained_parameters"] > 2 * 8 * 48  # tokens and the decoder's LoRA
    assert row["tests"]["room/perspective"]["abs_rel"] == base["tests"]["room/perspective"]["abs_rel"]
    assert row["tests"]["room/kb-160"]["abs_rel"] != base["tests"]["room/kb-160"]["abs_rel"]
    # the renders as the library reads them give the oracle loop's target: ray distance where valid
    item = OracleRenders(sets.oracle)[0]
    valid = sets.oracle["valid"][0]
    assert torch.equal(item["depth"] > 0, valid) and torch.equal(item["depth"][valid], sets.oracle["raydist"][0][valid])
    pred = torch.rand(1, *valid.shape)
    assert torch.isfinite(fisheye_depth_loss(pred, 1 / item["depth"].clamp_min(1e-6)[None], valid[None], "disparity"))


def test_the_vit_only_and_stem_only_rows_train_just_those_parts():
    from tokenadapt_lab.ladder import ADAPTERS

    config = SandboxConfig(img_size=32, embed_dim=32, depth=2, num_heads=2, taps=(0, 0, 1, 1), features=8,
                           stem="hybrid", decoder="unet", patch_size=16, stem_widths=(4, 8, 8, 8))
    for row, parts in (("ViT blocks only (stem, decoder frozen)", {"blocks", "pos_embed"}),
                       ("patch embedding / conv stem only", {"patch_embed"})):
        model = SandboxDepthModel(config)
        trainable = ADAPTERS[row][1](model)
        trained = {n.split(".")[0] for n, p in model.named_parameters() if p.requires_grad}
        assert trained == parts and not trainable.switchable, row
        assert sum(p.numel() for p in trainable.params) == sum(
            p.numel() for n, p in model.named_parameters() if n.split(".")[0] in parts)
