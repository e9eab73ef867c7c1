"""Red team, Python API: a failed `train_tokens` or `predict` leaves the model and the disk as they were.

Each case asserts the message, that the model's state_dict, ``requires_grad`` flags and outputs are
unchanged, that no tokens are left attached, and that no new folder is left behind.
"""

from __future__ import annotations

import pytest
import torch
from recipe_helpers import tiny_depth_anything, write_dataset
from reliability_helpers import snapshot

from tokenadapt.recipe import ImageFolder, TrainConfig, predict, train_tokens
from tokenadapt.tokens import get_calibration_tokens

CFG = TrainConfig(steps=2, batch_size=2, size=(28, 28), m=2, checkpoint_every=1, log_every=1)

CASES = [  # (id, config overrides, where: "new" / "file" / "run" / "run+resume", message)
    ("size", {"size": (30, 30)}, "new", "both sides must be multiples of the patch size 14"),
    ("layers", {"layers": (5,)}, "new", "layers=[5] has 5, out of range for a 2-block model"),
    ("batch", {"batch_size": 9}, "new", "4 training images for 1 process(es) at batch_size=9"),
    ("fp16 on cpu", {"amp": "fp16"}, "new", "amp='fp16' needs a CUDA device"),  # fails in the first step
    ("finetune size", {"method": "finetune", "size": (30, 30)}, "new", "multiples of the patch size"),
    ("resume without checkpoint", {}, "new+resume", "--resume: no checkpoint at"),
    ("out is a file", {}, "file", "is a file; give a folder"),
    ("checkpoint without resume", {}, "run", "checkpoint.pt exists; pass resume=True"),
    ("resume with fewer steps", {"steps": 1}, "run+resume", "already did 2 steps"),
]


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("api")
    write_dataset(root / "data", n=4, size=(28, 28))
    train_tokens(tiny_depth_anything(), ImageFolder(root / "data" / "images", 28), root / "run", CFG, progress=False)
    (root / "afile").write_text("x")
    return root


def _state(adapter):
    model = adapter.model
    torch.manual_seed(1)
    with torch.no_grad():
        out = adapter(torch.rand(1, 3, 28, 28))
    return ({k: v.clone() for k, v in model.state_dict().items()}, [p.requires_grad for p in model.parameters()],
            out, model.training)


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_a_failed_run_changes_nothing(setup, case):
    _, overrides, where, message = case
    root = setup
    adapter = tiny_depth_anything()
    before, disk = _state(adapter), snapshot(root)
    out = {"new": root / "new" / "deeper", "new+resume": root / "new", "file": root / "afile"}.get(where, root / "run")
    data = ImageFolder(root / "data" / "images", 28)
    with pytest.raises((ValueError, FileNotFoundError, FileExistsError), match=None) as info:
        train_tokens(adapter, data, out, CFG, resume=where.endswith("resume"), progress=False, **overrides)
    assert message in str(info.value)
    state, flags, output, training = _state(adapter)
    assert get_calibration_tokens(adapter.model) is None
    assert state.keys() == before[0].keys() and all(torch.equal(state[k], before[0][k]) for k in state)
    assert flags == before[1] and training == before[3]
    assert torch.equal(output, before[2])
    assert snapshot(root) == disk


def test_a_run_on_a_model_that_has_tokens_keeps_them(setup):
    root = setup
    adapter = tiny_depth_anything()
    first = train_tokens(adapter, ImageFolder(root / "data" / "images", 28), root / "first", CFG, progress=False)
    tokens = get_calibration_tokens(adapter.model)
    values = [p.detach().clone() for p in tokens.parameters()]
    with pytest.raises(ValueError, match="patch size"):
        train_tokens(adapter, ImageFolder(root / "data" / "images", 28), root / "second", CFG, set_name="other",
                     size=(30, 30), progress=False)
    assert get_calibration_tokens(adapter.model).names == ["default"] and first.steps == 2
    assert all(torch.equal(a, b) for a, b in zip(values, get_calibration_tokens(adapter.model).parameters()))
    assert not (root / "second").exists()


def test_predict_refuses_before_it_writes(setup, tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    images = sorted((setup / "data" / "images").glob("*.png"))
    for folder in ("a", "b"):
        (tmp_path / folder / "x.png").write_bytes(images[0].read_bytes())
    (tmp_path / "a" / "x.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    with pytest.raises(ValueError, match=r"inputs .*a/x.jpg' and .*a/x.png' would both write x.npy/.png"):
        predict(tiny_depth_anything(), [tmp_path / "a"], tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_predict_mirrors_the_input_tree(setup, tmp_path):
    images = sorted((setup / "data" / "images").glob("*.png"))
    for folder, image in (("a", images[0]), ("b", images[1])):
        (tmp_path / "in" / folder).mkdir(parents=True)
        (tmp_path / "in" / folder / "x.png").write_bytes(image.read_bytes())
    inputs = [tmp_path / "in" / "a" / "x.png", tmp_path / "in" / "b" / "x.png"]
    records = predict(tiny_depth_anything(), inputs, tmp_path / "out")
    assert [r["npy"].relative_to(tmp_path / "out").as_posix() for r in records] == ["a/x.npy", "b/x.npy"]
    first, second = (torch.from_numpy(__import__("numpy").load(r["npy"])) for r in records)
    assert not torch.equal(first, second)  # two images, two different depth maps
    # a folder given twice, or a folder and a file in it: each image once
    again = predict(tiny_depth_anything(), [tmp_path / "in", tmp_path / "in" / "a" / "x.png"], tmp_path / "out2")
    assert sorted(r["npy"].relative_to(tmp_path / "out2").as_posix() for r in again) == ["a/x.npy", "b/x.npy"]
