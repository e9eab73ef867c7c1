"""Dataset folders: evaluation format (images/depth/masks/dataset.json) and training image folders."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
import torch
from PIL import Image
from recipe_helpers import write_dataset
from torch.utils.data import DataLoader, TensorDataset

from tokenadapt.recipe.data import DatasetMeta, DepthDataset, ImageFolder, as_image_dataset, resize_crop


@pytest.mark.parametrize("depth_format", ["npy", "npz", "png"])
def test_depth_dataset_reads_every_depth_format(tmp_path, depth_format: str) -> None:
    depths = write_dataset(tmp_path, depth_format=depth_format, meta={"png_depth_scale": 1000})
    dataset = DepthDataset(tmp_path)
    assert len(dataset) == 2 and dataset.stems == ["000", "001"]
    item = dataset[1]
    assert item["image"].shape == (3, 28, 42) and item["image"].dtype == torch.float32
    assert item["image"].min() >= 0 and item["image"].max() <= 1
    tolerance = 5e-4 if depth_format == "png" else 0  # millimetre quantization
    np.testing.assert_allclose(item["depth"].numpy(), depths[1], atol=tolerance)
    assert item["mask"].all() and item["stem"] == "001"


def test_masks_and_invalid_depth(tmp_path) -> None:
    write_dataset(tmp_path, n=1, transform=lambda z: np.where(np.arange(z.size).reshape(z.shape) < 3, np.nan, z))
    (tmp_path / "masks").mkdir()
    mask = np.zeros((28, 42), np.uint8)
    mask[:, :10] = 255
    Image.fromarray(mask).save(tmp_path / "masks" / "000.png")
    item = DepthDataset(tmp_path)[0]
    assert item["mask"].sum() == 28 * 10
    assert (item["depth"].flatten()[:3] == 0).all()  # NaN ground truth becomes "none" (0)


def test_dataset_json_is_validated(tmp_path) -> None:
    write_dataset(tmp_path, n=1, meta={"depth_kind": "raydist", "depth_cap": 10.0})
    meta = DepthDataset(tmp_path).meta
    assert (meta.depth_kind, meta.depth_cap) == ("raydist", 10.0)
    assert DatasetMeta.from_dict(meta.to_dict()) == meta
    (tmp_path / "dataset.json").write_text(json.dumps({"depth_kind": "range"}))
    with pytest.raises(ValueError, match="depth_kind='range'.*'zdepth' or 'raydist'"):
        DepthDataset(tmp_path)
    (tmp_path / "dataset.json").write_text(json.dumps({"scale": 1}))
    with pytest.raises(ValueError, match=r"unknown keys \['scale'\]"):
        DepthDataset(tmp_path)


def test_dataset_folder_errors(tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match="has no images/ folder"):
        DepthDataset(tmp_path)
    write_dataset(tmp_path / "a", n=2)
    (tmp_path / "a" / "depth" / "001.npy").unlink()
    with pytest.raises(FileNotFoundError, match=r"1 image\(s\).*no ground truth.*'001'"):
        DepthDataset(tmp_path / "a")
    write_dataset(tmp_path / "b", n=1, transform=lambda z: z[:, :-1])
    with pytest.raises(ValueError, match="is 28x41 but its image 000.png is 28x42"):
        DepthDataset(tmp_path / "b")[0]


def _write_images(root, sizes) -> None:
    for i, (h, w) in enumerate(sizes):
        folder = root / ("nested/deeper" if i % 2 else "")
        folder.mkdir(parents=True, exist_ok=True)
        ext = "jpg" if i % 2 else "PNG"
        Image.fromarray(np.random.default_rng(i).integers(0, 256, (h, w, 3), dtype=np.uint8)).save(
            folder / f"img{i}.{ext}", format="JPEG" if ext == "jpg" else "PNG")


def test_image_folder_is_recursive_resized_and_picklable(tmp_path) -> None:
    _write_images(tmp_path, [(40, 60), (90, 30), (28, 28)])
    dataset = ImageFolder(tmp_path, (28, 42))
    assert len(dataset) == 3 and dataset.skipped == []
    assert all(dataset[i].shape == (3, 28, 42) for i in range(3))
    clone = pickle.loads(pickle.dumps(dataset))
    torch.testing.assert_close(clone[0], dataset[0])
    batches = list(DataLoader(dataset, batch_size=3, num_workers=1))
    assert batches[0].shape == (3, 3, 28, 42)


def test_image_folder_skips_and_counts_unreadable_files(tmp_path) -> None:
    _write_images(tmp_path, [(40, 60)])
    (tmp_path / "broken.jpg").write_bytes(b"not an image")
    with pytest.warns(UserWarning, match="skipped 1 unreadable"):
        dataset = ImageFolder(tmp_path, 28)
    assert len(dataset) == 1 and [p.name for p, _ in dataset.skipped] == ["broken.jpg"]
    with pytest.raises(ValueError, match="cannot read image .*broken.jpg"):
        ImageFolder(tmp_path, 28, strict=True)


def test_empty_image_folder_names_folder_and_extensions(tmp_path) -> None:
    (tmp_path / "notes.txt").write_text("hi")
    with pytest.raises(FileNotFoundError, match=rf"\.jpg, \.jpeg, \.png under '{tmp_path}'"):
        ImageFolder(tmp_path, 28)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        ImageFolder(tmp_path / "missing", 28)
    with pytest.raises(ValueError, match=r"size=\(28, 0\)"):
        ImageFolder(tmp_path, (28, 0))


def test_resize_crop_covers_then_centre_crops() -> None:
    image = torch.zeros(3, 20, 40)
    image[:, :, 10:30] = 1.0  # a bright centre band half the width
    out = resize_crop(image, (10, 10))  # resize to 10x20, keep the centre 10 columns
    assert out.shape == (3, 10, 10) and out.mean() > 0.95


def test_any_dataset_becomes_an_image_dataset() -> None:
    tensors = TensorDataset(torch.rand(4, 3, 20, 30), torch.zeros(4))
    dataset = as_image_dataset(tensors, (14, 14))
    assert len(dataset) == 4 and dataset[0].shape == (3, 14, 14)
    assert as_image_dataset(tensors)[1].shape == (3, 20, 30)
    bad = as_image_dataset(TensorDataset(torch.rand(2, 5)))
    with pytest.raises(ValueError, match=r"item 0 of TensorDataset is \(5,\); expected a \(3, H, W\)"):
        bad[0]
    with pytest.raises(TypeError, match="image folder path or a torch Dataset"):
        as_image_dataset(42)
