"""Teacher predictions kept between epochs, keyed by image content.

The recipe's target is the frozen model's prediction on the *perspective* image: it does not depend
on the fisheye camera drawn for the step, nor on the tokens. So when the same image comes back (the
next epoch), its teacher forward can be skipped. Keys are a hash of the image's bytes, so the cache
is right by construction under any augmentation: an image that changed is a different key (a miss).

A teacher forward is a sizeable share of a token step (``benchmarks/train_cost.py`` measures it); the
cache saves it from the second epoch on, at ``H * W * 4`` bytes per image (1 MiB at 518 x 518), bounded by
``max_bytes`` with least-recently-used eviction. Misses of a batch run through the teacher together.
A prediction computed in a smaller (misses-only) batch can differ from the full batch's in the last
float bits, so runs with the cache are reproducible run to run but not bit-identical to runs without.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from collections.abc import Callable

import torch


class TeacherCache:
    """LRU map from image bytes to the teacher's prediction ``(H, W)`` (float32, CPU).

    >>> cache = TeacherCache(max_bytes=2**20)
    >>> calls = []
    >>> teacher = lambda x: calls.append(len(x)) or x.mean(1)  # (B, 3, H, W) -> (B, H, W)
    >>> x = torch.rand(2, 3, 4, 4)
    >>> a = cache.predict(x, teacher); b = cache.predict(x, teacher)
    >>> calls, torch.equal(a, b), (cache.hits, cache.misses)
    ([2], True, (2, 2))
    """

    def __init__(self, max_bytes: int) -> None:
        if not isinstance(max_bytes, int) or max_bytes < 0:
            raise ValueError(f"max_bytes={max_bytes!r}; expected a byte budget >= 0, e.g. 8 * 2**30")
        self.max_bytes, self.bytes, self.hits, self.misses = max_bytes, 0, 0, 0
        self._store: OrderedDict[bytes, torch.Tensor] = OrderedDict()

    @staticmethod
    def key(image: torch.Tensor) -> bytes:
        """Digest of one image's shape, dtype and bytes (``(3, H, W)``, any device)."""
        data = image.detach().to("cpu").contiguous()
        h = hashlib.blake2b(digest_size=16)
        h.update(repr((tuple(data.shape), data.dtype)).encode())
        h.update(data.view(torch.uint8).numpy().tobytes() if data.numel() else b"")
        return h.digest()

    def predict(self, images: torch.Tensor, teacher: Callable[[torch.Tensor], torch.Tensor],
                key_images: torch.Tensor | None = None) -> torch.Tensor:
        """The teacher's predictions ``(B, H, W)`` for ``images`` ``(B, 3, H, W)``, on ``images``' device.

        ``teacher`` runs once, on the images not in the cache (if any), and its outputs are stored.
        ``key_images``: the same images as they came from the loader (e.g. on the CPU, before a cast),
        hashed instead of ``images``.
        """
        keys = [self.key(im) for im in (images if key_images is None else key_images)]
        found = [self._store.get(k) for k in keys]
        missing = [i for i, f in enumerate(found) if f is None]
        self.hits += len(keys) - len(missing)
        self.misses += len(missing)
        if missing:
            fresh = teacher(images[missing]).float()  # (b, H, W)
            for i, pred in zip(missing, fresh):
                found[i] = pred
                self._put(keys[i], pred.detach().to("cpu", copy=True))
        for k in keys:
            if k in self._store:
                self._store.move_to_end(k)
        return torch.stack([f.to(images.device) for f in found])

    def _put(self, key: bytes, pred: torch.Tensor) -> None:
        size = pred.numel() * pred.element_size()
        if size > self.max_bytes:
            return
        self._store[key] = pred
        self.bytes += size
        while self.bytes > self.max_bytes:
            _, old = self._store.popitem(last=False)
            self.bytes -= old.numel() * old.element_size()
