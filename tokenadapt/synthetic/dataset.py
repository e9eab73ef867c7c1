"""A torch ``Dataset`` of renders: image, z-depth, ray distance and validity, deterministic by seed."""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path

import torch
from torch.utils.data import Dataset

from tokenadapt.synthetic.raycast import camera_rays, render
from tokenadapt.synthetic.scenes import FAMILIES, sample_scene

__all__ = [
    "DEFAULT_FAMILIES", "RENDERS_FORMAT", "CameraSpec", "SyntheticDepthDataset", "families_except", "random_pinhole",
]

DEFAULT_FAMILIES = ("room", "street")
"""The families ``"mixed"`` cycles through when none are given: the world the first sandbox was trained on."""

RENDERS_FORMAT = "tokenadapt.renders"
"""The ``format`` metadata of a file ``SyntheticDepthDataset.stack_cached`` writes."""
_CHECKED = 8  # items re-rendered to confirm that a renders file holds this dataset

CameraSpec = object | Callable[[torch.Generator], object]
"""A ``tokenadapt.fisheye`` camera, or a function that draws one from a generator."""


def random_pinhole(
    width: int, height: int, fov_deg: tuple[float, float] = (50.0, 80.0)
) -> Callable[[torch.Generator], object]:
    """A camera spec drawing centred pinholes with a horizontal FOV uniform in ``fov_deg``.

    Training on a range of focal lengths is what real perspective datasets look like; it does not
    blur the depth cues, because a global scale of disparity is invisible to the affine-invariant
    loss.
    """
    from tokenadapt.fisheye import Pinhole

    lo, hi = fov_deg

    def draw(gen: torch.Generator) -> object:
        fov = lo + (hi - lo) * float(torch.rand((), generator=gen, dtype=torch.float64))
        return Pinhole.from_fov(fov, width, height)

    return draw


def families_except(held_out: str | Sequence[str]) -> tuple[str, ...]:
    """Every registered scene family but ``held_out`` (a name or several), in registry order.

    The training side of a leave-one-family-out split; the test side is the held-out family.

    >>> "terrain" in families_except("terrain"), "room" in families_except("terrain")
    (False, True)
    """
    names = (held_out,) if isinstance(held_out, str) else tuple(held_out)
    unknown = [n for n in names if n not in FAMILIES]
    if unknown:
        raise ValueError(f"held_out={unknown} are not scene families; use names from {sorted(FAMILIES)}")
    return tuple(n for n in FAMILIES if n not in names)


class SyntheticDepthDataset(Dataset):
    """``n`` renders of scene family ``family`` through ``camera``; item ``i`` depends only on ``(seed, i)``.

    Each item is a dict: ``image (3, H, W)`` float in [0, 1], ``depth (H, W)`` z-depth (0 where
    not hit), ``raydist (H, W)``, ``valid (H, W)`` bool (see ``tokenadapt.synthetic.raycast``).

    Args:
        family: a registered family (``tokenadapt.synthetic.scenes.FAMILIES``), or ``"mixed"``:
            item ``i`` is of ``families[i % len(families)]``.
        camera: a camera, or a function of a ``torch.Generator`` that returns one per item.
        n: number of items.
        seed: selects the scenes; use different seeds for training and evaluation sets.
        families: the families ``"mixed"`` cycles through; ``None`` means ``DEFAULT_FAMILIES``,
            ``("room", "street")`` (even items rooms, odd items streets, the world the first sandbox was trained
            on). Leave-one-family-out: ``families=families_except(name)`` for training and
            ``family=name`` for the test.

    >>> from tokenadapt.fisheye import KannalaBrandt
    >>> ds = SyntheticDepthDataset("street", KannalaBrandt.equidistant(180.0, 32, 32), n=2, seed=0)
    >>> item = ds[1]
    >>> item["image"].shape, item["valid"].dtype
    (torch.Size([3, 32, 32]), torch.bool)
    """

    def __init__(
        self, family: str, camera: CameraSpec, n: int, seed: int = 0, families: Sequence[str] | None = None
    ) -> None:
        if family != "mixed" and family not in FAMILIES:
            raise ValueError(f"family={family!r}; expected 'mixed' or one of {sorted(FAMILIES)}")
        if families is not None:
            families = (families,) if isinstance(families, str) else tuple(families)
            if family != "mixed":
                raise ValueError(f"families={families} only applies to family='mixed', got family={family!r}")
            unknown = [f for f in families if f not in FAMILIES]
            if unknown or not families:
                raise ValueError(f"families={families}: {unknown or 'empty'}; expected names from {sorted(FAMILIES)}")
        if n < 0:
            raise ValueError(f"n={n} must be >= 0")
        self.family, self.camera, self.n, self.seed = family, camera, int(n), int(seed)
        self.families: tuple[str, ...] = (family,) if family != "mixed" else (families or DEFAULT_FAMILIES)
        self._fixed_rays = None if callable(camera) and not hasattr(camera, "unproject") else camera_rays(camera)

    def __len__(self) -> int:
        return self.n

    def scene_seed(self, index: int) -> int:
        """The seed of item ``index``'s scene (also drives its camera draw)."""
        return self.seed * 1_000_003 + index

    def family_of(self, index: int) -> str:
        """The scene family of item ``index``."""
        return self.families[index % len(self.families)]

    def camera_for(self, index: int) -> object:
        """The camera that renders item ``index`` (drawn from ``scene_seed(index) + 7919`` when drawn)."""
        if self._fixed_rays is not None:
            return self.camera
        return self.camera(torch.Generator().manual_seed(self.scene_seed(index) + 7919))

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        if not 0 <= index < self.n:
            raise IndexError(f"index {index} out of range for a dataset of {self.n} renders")
        scene = sample_scene(self.family_of(index), self.scene_seed(index))
        if self._fixed_rays is not None:
            rays, ray_valid = self._fixed_rays
        else:
            rays, ray_valid = camera_rays(self.camera_for(index))
        out = render(scene, rays, ray_valid)
        return {"image": out.rgb, "depth": out.zdepth, "raydist": out.raydist, "valid": out.valid}

    def stack(self, progress: bool = False, indices: Sequence[int] | None = None) -> dict[str, torch.Tensor]:
        """Render every item (or the items ``indices``, in that order) once: ``image (n, 3, H, W)`` uint8 (to
        save memory), the rest ``(n, H, W)``.

        Renders run on one thread: the renderer's tensors are small, and a second OpenMP thread
        slows it down many times over when another process holds the other core.
        """
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            return self._stack(progress, range(self.n) if indices is None else indices)
        finally:
            torch.set_num_threads(threads)

    def _stack(self, progress: bool, items: Sequence[int]) -> dict[str, torch.Tensor]:
        if progress:
            from tqdm import tqdm

            items = tqdm(items, desc=f"render {self.family}", mininterval=5)
        out: dict[str, list[torch.Tensor]] = {"image": [], "depth": [], "raydist": [], "valid": []}
        for i in items:
            item = self[i]
            out["image"].append((item["image"] * 255).round().to(torch.uint8))
            for key in ("depth", "raydist", "valid"):
                out[key].append(item[key])
        return {k: torch.stack(v) if v else torch.empty(0) for k, v in out.items()}

    def stack_cached(self, path: str | Path, progress: bool = False) -> tuple[dict[str, torch.Tensor], bool]:
        """``stack()`` of the whole set, kept in safetensors file ``path``: ``(stacked, loaded)``.

        The file is loaded (``loaded`` True) when it holds this set: the same family, families, size and seed, and
        8 items spread over it re-render to the same bytes (which also catches another camera or another
        renderer version). Otherwise the set is rendered and written to ``path`` atomically, replacing what was
        there. At 64 x 64 an item takes about 50 kB (48,000 items: 2.4 GB). Loading never executes code.

        Raises:
            FileExistsError: ``path`` is something other than a renders file (unreadable, or safetensors of another
                kind); it is left as it is.
        """
        from safetensors import SafetensorError, safe_open
        from safetensors.torch import load_file, save

        from tokenadapt._atomic import atomic_write

        path = Path(path)
        meta = {"format": RENDERS_FORMAT, "family": self.family, "families": json.dumps(list(self.families)),
                "n": str(self.n), "seed": str(self.seed)}
        if path.exists():
            try:
                with safe_open(str(path), framework="pt") as fh:
                    saved = fh.metadata() or {}
            except (SafetensorError, OSError) as err:
                raise FileExistsError(f"{path} exists and is not a readable renders file ({err}); it is not replaced "
                                      "in case it is yours: remove it, or keep the renders elsewhere") from None
            if saved.get("format") != RENDERS_FORMAT:
                raise FileExistsError(f"{path} is a safetensors file of another kind (format "
                                      f"{saved.get('format')!r}, not {RENDERS_FORMAT!r}); it is not replaced: remove "
                                      "it, or keep the renders elsewhere")
            stacked = load_file(str(path)) if saved == meta else None  # renders of another set are replaced
            if stacked is not None and self._holds(stacked):
                return stacked, True
        stacked = self.stack(progress)
        blob = save(stacked, metadata=meta)
        atomic_write(path, lambda f: f.write(blob), mkdir=True)
        return stacked, False

    def _holds(self, stacked: dict[str, torch.Tensor]) -> bool:
        """Whether ``stacked`` has this set's shapes and ``_CHECKED`` items spread over it re-render identically."""
        if set(stacked) != {"image", "depth", "raydist", "valid"} or any(len(v) != self.n for v in stacked.values()):
            return False
        if self.n == 0:
            return True
        items = sorted({round(k * (self.n - 1) / max(_CHECKED - 1, 1)) for k in range(_CHECKED)})
        fresh = self.stack(indices=items)
        return all(torch.equal(fresh[k], stacked[k][items]) for k in fresh)
