"""Run fingerprints: the same data and model match, and every kind of change is named."""

import json
import os

import pytest
import torch
from recipe_helpers import tiny_depth_anything, write_dataset
from torch.utils.data import Subset

import tokenadapt as ta
from tokenadapt.recipe import ImageFolder
from tokenadapt.recipe.data import DepthDataset
from tokenadapt.recipe.fingerprint import (
    data_fingerprint,
    describe_difference,
    model_fingerprint,
    run_fingerprint,
)


class Items(torch.utils.data.Dataset):
    def __init__(self, values):
        self.values = values

    def __len__(self):
        return len(self.values)

    def __getitem__(self, index):
        return {"image": self.values[index], "stem": str(index)}


def _folder(tmp_path, n=3):
    write_dataset(tmp_path / "set", n=n, size=(28, 28))
    return tmp_path / "set" / "images"


def test_the_same_folder_matches_and_survives_json(tmp_path):
    images = _folder(tmp_path)
    saved = json.loads(json.dumps(data_fingerprint(ImageFolder(images, 28))))
    assert saved["kind"] == "files" and saved["count"] == 3
    assert describe_difference(saved, data_fingerprint(ImageFolder(images, 28))) == []
    assert describe_difference(saved, data_fingerprint(images)) == []  # a path lists the same files


@pytest.mark.parametrize("change, expected", [
    ("add", "1 file(s) more: 003.png"),
    ("remove", "1 file(s) fewer: 000.png"),
    ("resize", "1 file(s) of another size: 001.png"),
    ("touch", "1 file(s) modified since (same size, another modification time): 002.png"),
])
def test_each_change_of_a_folder_is_named(tmp_path, change, expected):
    images = _folder(tmp_path)
    saved = data_fingerprint(ImageFolder(images, 28))
    if change == "add":
        (images / "003.png").write_bytes((images / "000.png").read_bytes())
    elif change == "remove":
        (images / "000.png").unlink()
    elif change == "resize":
        with open(images / "001.png", "ab") as f:
            f.write(b"\0")
    else:
        stat = (images / "002.png").stat()
        os.utime(images / "002.png", ns=(stat.st_atime_ns, stat.st_mtime_ns + 10**9))
    assert describe_difference(saved, data_fingerprint(ImageFolder(images, 28))) == [f"the data has {expected}"]


def test_an_evaluation_folder_counts_its_depth_files(tmp_path):
    write_dataset(tmp_path / "set", n=2, size=(28, 28))
    saved = data_fingerprint(DepthDataset(tmp_path / "set"))
    assert saved["count"] == 4  # images and depth
    with open(tmp_path / "set" / "depth" / "001.npy", "ab") as f:
        f.write(b"\0")
    assert describe_difference(saved, data_fingerprint(DepthDataset(tmp_path / "set"))) == [
        "the data has 1 file(s) of another size: depth/001.npy"]


def test_an_in_memory_dataset_by_length_and_first_items():
    values = [torch.full((3, 4, 4), float(i)) for i in range(6)]
    saved = data_fingerprint(Items(values))
    assert saved["kind"] == "items" and saved["count"] == 6 and saved["sampled"] == 4
    assert describe_difference(saved, data_fingerprint(Items(list(values)))) == []
    changed = list(values)
    changed[1] = changed[1].clone()
    changed[1][0, 0, 0] = 0.5
    assert describe_difference(saved, data_fingerprint(Items(changed))) == ["the data's first 4 item(s) differ"]
    assert describe_difference(saved, data_fingerprint(Items(values[:5]))) == ["the data had 6 items and has 5"]

    class Wrapped(Items):  # another class around the same items: the same data
        pass

    assert describe_difference(saved, data_fingerprint(Wrapped(values))) == []


def test_a_subset_is_its_own_data(tmp_path):
    folder = ImageFolder(_folder(tmp_path), 28)
    saved = data_fingerprint(Subset(folder, [0, 1]))
    assert saved["kind"] == "items"  # not the whole folder's file list
    assert describe_difference(saved, data_fingerprint(Subset(folder, [1, 2]))) == [
        "the data's first 2 item(s) differ"]


def test_a_dataset_may_say_it_itself():
    class Own(Items):
        def fingerprint(self):
            return {"seed": self.values}

    assert data_fingerprint(Own(3)) == {"kind": "own", "type": "Own", "value": {"seed": 3}}
    assert describe_difference(data_fingerprint(Own(3)), data_fingerprint(Own(4))) == [
        "the data's own fingerprint (Own) changed"]


def test_the_model_weights_config_and_class_are_compared():
    torch.manual_seed(0)
    model = tiny_depth_anything().model
    saved = json.loads(json.dumps(model_fingerprint(model)))
    ta.add_calibration_tokens(model, m=2)  # tokens are not the base model
    assert describe_difference(saved, model_fingerprint(model)) == []
    with torch.no_grad():
        next(p for n, p in model.named_parameters() if "_tokenadapt" not in n).add_(1e-3)
    assert describe_difference(saved, model_fingerprint(model)) == [
        f"the model's weights differ (SHA-256 {saved['sha256'][:12]}... -> "
        f"{model_fingerprint(model)['sha256'][:12]}...)"]

    other = tiny_depth_anything().model
    other.config.head_hidden_size = 9
    found = describe_difference(saved, model_fingerprint(other))
    assert found[0] == "the model's config differs in 1 entry (head_hidden_size: 8 -> 9)"
    assert describe_difference(saved, model_fingerprint(torch.nn.Linear(2, 2))) == [
        "the model was a transformers.models.depth_anything.modeling_depth_anything.DepthAnythingForDepthEstimation "
        "and is now a torch.nn.modules.linear.Linear"]


def test_a_run_fingerprint_names_data_and_model_together(tmp_path):
    adapter = tiny_depth_anything()
    images = _folder(tmp_path)
    saved = run_fingerprint(adapter, ImageFolder(images, 28))
    (images / "000.png").unlink()
    with torch.no_grad():
        next(adapter.model.parameters()).mul_(2)
    found = describe_difference(saved, run_fingerprint(adapter, ImageFolder(images, 28)))
    assert len(found) == 2 and found[0].startswith("the data has 1 file(s) fewer") and "weights differ" in found[1]
