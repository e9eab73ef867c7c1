"""The ScanNet++ reader on a miniature tree in the toolkit's layout: depth units, image lists, masks, sizes."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from dataset_trees import DSLR_SIZE, FISHEYE_LINE, SCENES, write_scannetpp

from tokenadapt.fisheye import KannalaBrandt, read_camera
from tokenadapt.recipe import evaluate
from tokenadapt.recipe.datasets import load_dataset


@pytest.fixture
def tree(tmp_path):
    root = tmp_path / "scannetpp"
    return root, write_scannetpp(root)


def test_split_file_lists_the_scenes(tree):
    root, depths = tree
    data = load_dataset("scannetpp", root, split="nvs_sem_val")
    assert data.stems == [f"{s}/DSC{i:05d}" for s in SCENES for i in (1, 2, 3)]
    item = data[4]
    assert item["stem"] == f"{SCENES[1]}/DSC00002" and item["image"].shape == (3,) + DSLR_SIZE
    np.testing.assert_array_equal(item["depth"].numpy(), depths[item["stem"]])  # millimetres to metres
    assert not item["depth"][:3].any()  # 0 = no render
    assert not item["mask"][-4:, :5].any() and item["mask"][:-4].all()  # the anonymization mask
    assert data.meta.depth_kind == "zdepth" and data.meta.depth_cap == 20.0
    assert isinstance(data.camera, KannalaBrandt) and float(data.camera.cx) == pytest.approx(33.1 - 0.5)


def test_scene_folder_test_images_and_nerfstudio_camera(tree):
    root, _ = tree
    scene = root / "data" / SCENES[0]
    data = load_dataset("scannetpp", scene, images="test", camera_source="nerfstudio", masks=False)
    assert data.stems == [f"{SCENES[0]}/DSC00003"] and data[0]["mask"].all()
    ref = read_camera(FISHEYE_LINE)
    for name, value in ref.params().items():
        assert float(data.camera.params()[name]) == pytest.approx(float(value), abs=1e-12)
    assert len(load_dataset("scannetpp", root, scenes=SCENES[1], images="train")) == 2


def test_size_resizes_depth_by_nearest_and_moves_the_camera(tree):
    root, depths = tree
    data = load_dataset("scannetpp", root, scenes=SCENES[0], resize="22x22")  # 44x66 -> 22x33 -> crop 22x22
    item = data[0]
    assert item["image"].shape == (3, 22, 22) and item["depth"].shape == (22, 22)
    full = depths[item["stem"]]
    # 33 resized columns cropped to 22 drop round(5.5) = 6 on the left (as resize_crop does). Output pixel
    # (i, j) reads the source pixel nearest its centre, (2 i + 0.5, 2 (j + 6) + 0.5), ties to even.
    rows, cols = np.rint(2 * np.arange(22) + 0.5).astype(int), np.rint(2 * (np.arange(22) + 6) + 0.5).astype(int)
    np.testing.assert_array_equal(item["depth"].numpy(), full[np.ix_(rows, cols)])
    # The same ray hits corresponding pixels of the full-size and output cameras.
    ray = torch.tensor([0.2, -0.1, 1.0], dtype=torch.float64)
    big, small = read_camera(FISHEYE_LINE).project(ray)[0], data.camera.project(ray)[0]
    torch.testing.assert_close(small, torch.stack([(big[0] + 0.5) / 2 - 0.5 - 6, (big[1] + 0.5) / 2 - 0.5]),
                               atol=1e-9, rtol=0)


def test_depth_root_and_raydist(tree, tmp_path):
    root, _ = tree
    out = tmp_path / "renders"
    (out / SCENES[0] / "dslr").mkdir(parents=True)
    (root / "data" / SCENES[0] / "dslr" / "render_depth").rename(out / SCENES[0] / "dslr" / "render_depth")
    with pytest.raises(FileNotFoundError, match="rendered depth of .*render_depth/DSC00001.png.*common.render"):
        load_dataset("scannetpp", root, scenes=SCENES[0])
    data = load_dataset("scannetpp", root, scenes=SCENES[0], depth_root=out, depth_kind="raydist")
    assert len(data) == 3 and data.meta.depth_kind == "raydist"


def test_evaluates_end_to_end(tree, adapter):
    root, _ = tree
    data = load_dataset("scannetpp", root, scenes=SCENES[0], resize="28x28")
    report = evaluate(adapter, data, size=(28, 28))
    mean = report.variants["base"]["mean"]
    assert mean["images"] == 3 and np.isfinite(mean["abs_rel"])


def test_layout_errors(tree, tmp_path):
    root, _ = tree
    with pytest.raises(ValueError, match="many scenes; pass scenes="):
        load_dataset("scannetpp", root)
    with pytest.raises(FileNotFoundError, match="split file 'nvs_test'.*splits/nvs_test.txt"):
        load_dataset("scannetpp", root, split="nvs_test")
    with pytest.raises(FileNotFoundError, match="DSLR folder of scene nope"):
        load_dataset("scannetpp", root, scenes="nope")
    with pytest.raises(FileNotFoundError, match="ScanNet\\+\\+ data/ folder"):
        load_dataset("scannetpp", tmp_path, scenes="x")
    with pytest.raises(ValueError, match="no option.*'scene'"):
        load_dataset("scannetpp", root, scene="x")
    with pytest.raises(ValueError, match="images='val'"):
        load_dataset("scannetpp", root, scenes=SCENES[0], images="val")
