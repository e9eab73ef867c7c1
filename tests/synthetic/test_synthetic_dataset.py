"""Dataset of renders and the scene samplers: keys, shapes, determinism, texture bank."""

import pytest
import torch

from tokenadapt.synthetic.dataset import SyntheticDepthDataset, families_except, random_pinhole
from tokenadapt.synthetic.raycast import camera_rays, render
from tokenadapt.synthetic.scenes import family_names, sample_scene
from tokenadapt.synthetic.textures import TEXTURES, texture_bank


def test_items_have_documented_keys_shapes_and_types(cameras):
    ds = SyntheticDepthDataset("mixed", cameras["kb200"], n=2, seed=3)
    item = ds[0]
    assert item["image"].shape == (3, 48, 48) and item["image"].dtype == torch.float32
    assert item["depth"].shape == item["raydist"].shape == item["valid"].shape == (48, 48)
    assert item["valid"].dtype == torch.bool
    with pytest.raises(IndexError):
        ds[2]


def test_dataset_is_deterministic_and_seeds_differ():
    pytest.importorskip("tokenadapt.fisheye")
    a = SyntheticDepthDataset("street", random_pinhole(24, 24), n=2, seed=1)
    b = SyntheticDepthDataset("street", random_pinhole(24, 24), n=2, seed=1)
    c = SyntheticDepthDataset("street", random_pinhole(24, 24), n=2, seed=2)
    assert torch.equal(a[1]["image"], b[1]["image"]) and not torch.equal(a[1]["image"], c[1]["image"])
    stacked = a.stack()
    assert stacked["image"].dtype == torch.uint8 and stacked["image"].shape == (2, 3, 24, 24)


def test_scenes_are_deterministic_by_seed_and_vary():
    a, b, c = sample_scene("room", 9), sample_scene("room", 9), sample_scene("room", 10)
    assert torch.equal(a.box_lo, b.box_lo) and torch.equal(a.origin, b.origin)
    assert not torch.equal(a.origin, c.origin)
    street = sample_scene("street", 0)
    n = street.plane_offset.numel() + street.box_lo.shape[0] + street.sphere_radius.numel() + street.cyl_radius.numel()
    assert street.material_texture.shape == (n,) and street.sky


def test_texture_bank_covers_every_texture_in_range():
    bank = texture_bank()
    assert bank.names == tuple(TEXTURES) and bank.world_size.shape == (len(TEXTURES),)
    assert float(bank.atlas.min()) >= 0 and float(bank.atlas.max()) <= 1
    with pytest.raises(ValueError, match="unknown texture"):
        bank.index("marble")


@pytest.mark.parametrize("held_out", family_names())
def test_leave_one_family_out_split_never_leaks(held_out):
    pytest.importorskip("tokenadapt.fisheye")
    others = families_except(held_out)
    assert held_out not in others and set(others) | {held_out} == set(family_names())
    n = 2 * len(others)
    train = SyntheticDepthDataset("mixed", random_pinhole(16, 16), n=n, seed=0, families=others)
    test = SyntheticDepthDataset(held_out, random_pinhole(16, 16), n=4, seed=1)
    seen = [train.family_of(i) for i in range(n)]
    assert held_out not in seen and set(seen) == set(others)
    assert {test.family_of(i) for i in range(4)} == {held_out}
    train_scenes = {(train.family_of(i), train.scene_seed(i)) for i in range(n)}
    assert not train_scenes & {(test.family_of(i), test.scene_seed(i)) for i in range(4)}
    # An item is the render of the family it claims: image equal to a direct render of that scene.
    i = n - 1
    direct = render(sample_scene(train.family_of(i), train.scene_seed(i)), *camera_rays(train.camera_for(i)))
    assert torch.equal(train[i]["image"], direct.rgb)


def test_mixed_default_is_rooms_then_streets_and_bad_families_raise():
    ds = SyntheticDepthDataset("mixed", random_pinhole(16, 16), n=4)
    assert [ds.family_of(i) for i in range(4)] == ["room", "street", "room", "street"]
    with pytest.raises(ValueError, match="only applies to family='mixed'"):
        SyntheticDepthDataset("room", random_pinhole(16, 16), n=4, families=["street"])
    with pytest.raises(ValueError, match="forest"):
        SyntheticDepthDataset("mixed", random_pinhole(16, 16), n=4, families=["room", "forest"])
    with pytest.raises(ValueError, match="'forest'"):
        SyntheticDepthDataset("forest", random_pinhole(16, 16), n=4)
    with pytest.raises(ValueError, match="not scene families"):
        families_except("forest")


def test_stack_of_chosen_indices_equals_those_rows_of_the_whole_stack():
    from tokenadapt.fisheye import Pinhole

    data = SyntheticDepthDataset("mixed", Pinhole.from_fov(70, 16, 16), 5, seed=3, families=("room", "clutter"))
    whole, some = data.stack(), data.stack(indices=[4, 1])
    for key in ("image", "depth", "raydist", "valid"):
        assert torch.equal(some[key], whole[key][[4, 1]]), key


def _small(seed: int = 3, n: int = 10) -> SyntheticDepthDataset:
    from tokenadapt.fisheye import Pinhole

    return SyntheticDepthDataset("mixed", Pinhole.from_fov(70, 16, 16), n, seed=seed, families=("room", "clutter"))


def test_stack_cached_renders_once_then_loads_rendering_only_its_spot_checks(tmp_path, monkeypatch):
    path = tmp_path / "sub" / "r.safetensors"
    first, loaded = _small().stack_cached(path)
    assert not loaded and path.is_file()
    data = _small()
    rendered = []
    real = data._stack
    monkeypatch.setattr(data, "_stack", lambda progress, items: rendered.append(list(items)) or real(progress, items))
    again, loaded = data.stack_cached(path)
    assert loaded and all(torch.equal(again[k], first[k]) for k in first)
    assert len(rendered) == 1 and len(rendered[0]) == 8 and rendered[0][0] == 0 and rendered[0][-1] == 9


@pytest.mark.parametrize("other", ["another seed", "another size", "same metadata, other bytes"])
def test_stack_cached_replaces_renders_of_another_set(tmp_path, other):
    from safetensors.torch import load_file, save_file

    path = tmp_path / "r.safetensors"
    if other == "same metadata, other bytes":  # e.g. another camera, or another renderer version
        _small().stack_cached(path)
        from safetensors import safe_open
        with safe_open(str(path), framework="pt") as fh:
            meta = fh.metadata()
        tensors = load_file(str(path))
        tensors["image"][-1] = 255 - tensors["image"][-1]
        save_file(tensors, str(path), metadata=meta)
    else:
        (_small(seed=4) if other == "another seed" else _small(n=6)).stack_cached(path)
    stacked, loaded = _small().stack_cached(path)
    assert not loaded and torch.equal(load_file(str(path))["image"], stacked["image"])
    assert torch.equal(stacked["image"], _small().stack()["image"])


@pytest.mark.parametrize("content", ["not safetensors", "safetensors of another kind"])
def test_stack_cached_leaves_a_file_that_is_not_renders_alone(tmp_path, content):
    from safetensors.torch import save_file

    path = tmp_path / "r.safetensors"
    if content == "not safetensors":
        path.write_bytes(b"someone's notes")
    else:
        save_file({"w": torch.zeros(2)}, str(path), metadata={"format": "pt"})
    before = path.read_bytes()
    with pytest.raises(FileExistsError, match="r.safetensors.*remove it"):
        _small().stack_cached(path)
    assert path.read_bytes() == before
