"""The sandbox's training augmentation: deterministic, shape- and range-preserving, geometry exact."""

import pytest
import torch

from tokenadapt_lab.augment import AugmentConfig, augment_batch


def _batch(b: int = 4, h: int = 16, w: int = 20):
    gen = torch.Generator().manual_seed(1)
    images = torch.rand(b, 3, h, w, generator=gen)
    depth = 1 + 9 * torch.rand(b, h, w, generator=gen)
    mask = torch.rand(b, h, w, generator=gen) > 0.2
    return images, depth, mask


def test_same_seed_same_batch_and_ranges_kept():
    images, depth, mask = _batch()
    cfg = AugmentConfig(p_zoom=1.0)
    a = augment_batch(images, depth, mask, cfg, torch.Generator().manual_seed(7))
    b = augment_batch(images, depth, mask, cfg, torch.Generator().manual_seed(7))
    c = augment_batch(images, depth, mask, cfg, torch.Generator().manual_seed(8))
    assert all(torch.equal(x, y) for x, y in zip(a, b))
    assert not torch.equal(a[0], c[0])
    out, d, m = a
    assert out.shape == images.shape and d.shape == depth.shape and m.shape == mask.shape and m.dtype == torch.bool
    assert float(out.min()) >= 0 and float(out.max()) <= 1
    assert not torch.equal(out, images)


def test_zoom_only_repeats_depth_values_and_keeps_mask_aligned():
    images, depth, mask = _batch()
    depth = torch.where(mask, depth, torch.zeros_like(depth))
    _, d, m = augment_batch(images, depth, mask, AugmentConfig(p_zoom=1.0, zoom=(1.6, 1.6)), torch.Generator().manual_seed(3))
    for i in range(depth.shape[0]):  # nearest neighbour: every value existed in the input image, none invented
        assert set(d[i].unique().tolist()) <= set(depth[i].unique().tolist())
    assert torch.equal(m, d > 0)  # the mask moved with the depth it marks
    assert not torch.equal(d, depth)


def test_no_zoom_leaves_geometry_untouched():
    images, depth, mask = _batch()
    _, d, m = augment_batch(images, depth, mask, AugmentConfig(p_zoom=0.0), torch.Generator().manual_seed(0))
    assert torch.equal(d, depth) and torch.equal(m, mask)


def test_identity_settings_are_identity():
    images, depth, mask = _batch()
    cfg = AugmentConfig(exposure=(1, 1), contrast=(1, 1), gamma=(1, 1), channel_gain=0.0, p_channel_shuffle=0.0,
                        p_gray=0.0, p_blur=0.0, noise=0.0, p_zoom=0.0)
    out, _, _ = augment_batch(images, depth, mask, cfg, torch.Generator().manual_seed(0))
    torch.testing.assert_close(out, images, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"exposure": (2.0, 1.0)}, "exposure"),
    ({"p_gray": 1.5}, "p_gray"),
    ({"zoom": (0.5, 1.0)}, "magnifications >= 1"),
])
def test_bad_ranges_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        AugmentConfig(**kwargs)


def test_bad_shapes_refused():
    images, depth, mask = _batch()
    with pytest.raises(ValueError, match=r"expected \(B, 3, H, W\)"):
        augment_batch(images[:, :2], depth, mask, AugmentConfig(), torch.Generator())
    with pytest.raises(ValueError, match="mask"):
        augment_batch(images, depth, mask[:, :-1], AugmentConfig(), torch.Generator())
