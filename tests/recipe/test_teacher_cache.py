"""Teacher predictions cached by image content: same targets, one teacher run per image, bounded memory."""

import pytest
import torch
from recipe_helpers import tiny_depth_anything

from tokenadapt.recipe import TrainConfig, TrainingRun
from tokenadapt.recipe.teacher_cache import TeacherCache


class Counting:
    def __init__(self):
        self.seen = 0

    def __call__(self, x):  # (B, 3, H, W) -> (B, H, W)
        self.seen += len(x)
        return x.sum(1) * 2


def test_runs_the_teacher_only_on_images_it_has_not_seen():
    cache, teacher = TeacherCache(2**20), Counting()
    a, b = torch.rand(2, 3, 5, 6), torch.rand(1, 3, 5, 6)
    first = cache.predict(a, teacher)
    mixed = cache.predict(torch.cat([b, a[1:]]), teacher)  # one new image, one seen
    assert teacher.seen == 3 and (cache.hits, cache.misses) == (1, 3)
    torch.testing.assert_close(mixed, torch.cat([b, a[1:]]).sum(1) * 2, rtol=0, atol=0)
    torch.testing.assert_close(first, a.sum(1) * 2, rtol=0, atol=0)


def test_a_changed_image_is_a_miss():
    cache, teacher = TeacherCache(2**20), Counting()
    x = torch.rand(1, 3, 4, 4)
    cache.predict(x, teacher)
    y = x.clone()
    y[0, 1, 2, 3] += 1e-7  # one value nudged (augmentation, another crop...): a different image
    cache.predict(y, teacher)
    cache.predict(x.double(), teacher)  # same values, other dtype: another key too
    assert teacher.seen == 3


def test_evicts_least_recently_used_within_the_byte_budget():
    one = 4 * 4 * 4  # an (4, 4) float32 prediction
    cache, teacher = TeacherCache(2 * one), Counting()
    x = torch.rand(3, 3, 4, 4)
    cache.predict(x[:2], teacher)
    cache.predict(x[:1], teacher)  # touch image 0: image 1 is now the oldest
    cache.predict(x[2:], teacher)  # evicts image 1
    assert cache.bytes == 2 * one and teacher.seen == 3
    cache.predict(x[:1], teacher)
    assert teacher.seen == 3  # 0 still cached
    cache.predict(x[1:2], teacher)
    assert teacher.seen == 4  # 1 was evicted


def test_bad_budget():
    with pytest.raises(ValueError, match="max_bytes=-1"):
        TeacherCache(-1)
    with pytest.raises(ValueError, match="teacher_cache_gb=-0.5"):
        TrainConfig(teacher_cache_gb=-0.5)


@pytest.mark.parametrize("method", ["tokens", "finetune"])
def test_trainer_loss_is_the_same_with_a_warm_cache(tmp_path, method):
    x = torch.rand(2, 3, 28, 28, generator=torch.Generator().manual_seed(0))
    losses = {}
    for gb in (0.0, 0.01):
        run = TrainingRun(tiny_depth_anything(), [None] * 2, TrainConfig(batch_size=2, size=(28, 28), m=2, method=method,
                                                                  teacher_cache_gb=gb), tmp_path)
        losses[gb] = [float(run.loss(x).detach()) for _ in range(2)]  # the second call reads the cache
        if gb:
            assert (run.teacher_cache.hits, run.teacher_cache.misses) == (2, 2)
    assert losses[0.01] == losses[0.0]
