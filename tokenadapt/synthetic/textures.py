"""The texture bank: tileable RGB textures of fixed world size, with a mip pyramid.

Every texture covers a fixed square of world space (``TEXTURES[name]`` metres per tile), the
same in every scene. That is deliberate: a brick or a floor tile then has one physical size, so
how many of them fit in a pixel tells a monocular model how far away the surface is, and a
fisheye lens bends and compresses that cue in a way a model trained on pinhole images has not
seen. Random per-surface texture scale would erase the cue (the issue measured a model that then
learned only the image-independent prior).

Textures come from three sources (``PROCEDURAL``, ``PHOTOS``, ``NOISE``): procedural patterns
(tiles, bricks, planks, facades with windows, road markings, cobbles, dots, ...), the photos
bundled in scikit-image's wheel (no download), and tileable fractal noise. The scene families
added for zero-shot tests (``tokenadapt.synthetic.families``) draw from all three and may also
scale a surface's texture by a factor from a small fixed set (``Scene.material_scale``), so one
pattern appears at several world sizes there; ``room`` and ``street`` keep scale 1. The bank is
built once per process and cached.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import torch
import torch.nn.functional as F

__all__ = ["NOISE", "PHOTOS", "PROCEDURAL", "TEXTURES", "TextureBank", "sample_textures", "texture_bank"]

TEXTURE_SIZE = 128
"""Texels per tile side; every texture in the bank has this resolution."""

MIP_LEVELS = 6
"""Pyramid levels: level ``l`` is the tile box-filtered over ``2**l`` texels."""

# name -> world size of one tile in metres. Sizes are physical: 0.25 m floor tiles, 0.25 x 0.0625 m
# bricks, 0.2 m planks, 3 m facade storeys with 1.2 x 1.6 m windows, 10 m dashed road lines.
TEXTURES: dict[str, float] = {
    "tiles": 1.0,
    "planks": 1.6,
    "bricks": 1.0,
    "brick_photo": 1.2,
    "wallpaper": 0.8,
    "checker": 0.4,
    "facade": 6.0,
    "facade_glass": 4.0,
    "road": 10.0,
    "gravel": 1.0,
    "grass": 1.5,
    "coffee": 1.0,
    "chelsea": 1.0,
    "astronaut": 1.0,
    "stripes": 0.4,
    # Added for the zero-shot families; appended so the ids above (and old renders) do not move.
    "cobbles": 1.0,
    "dots": 0.5,
    "zigzag": 1.0,
    "veins": 1.5,
    "grid": 2.0,
    "leaves": 1.0,
    "rock": 3.0,
    "noise_fine": 0.5,
    "noise_coarse": 4.0,
    "noise_color": 2.0,
    "camera_photo": 2.0,
    "coins_photo": 0.5,
    "moon_photo": 4.0,
    "rocket_photo": 3.0,
    "hubble_photo": 5.0,
    "ihc_photo": 1.0,
    "retina_photo": 1.0,
    "page_photo": 0.6,
    "text_photo": 0.8,
    "cell_photo": 1.0,
    "clock_photo": 1.0,
}

# Photos bundled in scikit-image's wheel (texture name -> skimage.data function); none downloads.
_PHOTOS = {"brick_photo": "brick", "gravel": "gravel", "grass": "grass", "coffee": "coffee",
           "chelsea": "chelsea", "astronaut": "astronaut", "camera_photo": "camera", "coins_photo": "coins",
           "moon_photo": "moon", "rocket_photo": "rocket", "hubble_photo": "hubble_deep_field",
           "ihc_photo": "immunohistochemistry", "retina_photo": "retina", "page_photo": "page",
           "text_photo": "text", "cell_photo": "cell", "clock_photo": "clock"}

NOISE: tuple[str, ...] = ("noise_fine", "noise_coarse", "noise_color")
"""Textures that are fractal noise only (no pattern, no photo)."""

PHOTOS: tuple[str, ...] = tuple(_PHOTOS)
"""Textures cut from scikit-image's bundled photos."""

PROCEDURAL: tuple[str, ...] = tuple(n for n in TEXTURES if n not in _PHOTOS and n not in NOISE)
"""Textures drawn by a recipe in this module (patterns with a physical size)."""


@dataclass(frozen=True)
class TextureBank:
    """All textures and their mip levels packed in one atlas, for one ``grid_sample`` per lookup.

    Attributes:
        atlas: ``(1, 3, T * (S + 2), W_atlas)`` float32 RGB in [0, 1]. Texture ``t`` fills rows
            from ``t * (S + 2)``; its level ``l`` (side ``S >> l``) starts at column
            ``level_x[l]``. Every tile has a one-texel border copied from its opposite edge, so
            bilinear filtering wraps around like a repeating texture.
        level_x: ``(MIP_LEVELS,)`` long column offsets of the levels.
        world_size: ``(T,)`` metres covered by one tile of each texture.
        names: texture names, in bank order (index = texture id).
    """

    atlas: torch.Tensor
    level_x: torch.Tensor
    world_size: torch.Tensor
    names: tuple[str, ...]

    def index(self, name: str) -> int:
        """Texture id of ``name``; raises ``ValueError`` for an unknown name."""
        if name not in self.names:
            raise ValueError(f"unknown texture {name!r}; expected one of {sorted(self.names)}")
        return self.names.index(name)


def _noise(gen: torch.Generator, size: int, cells: int) -> torch.Tensor:
    """Tileable value noise ``(size, size)`` in [0, 1] with ``cells`` lattice cells per side."""
    lattice = torch.rand(1, 1, cells, cells, generator=gen)
    lattice = torch.cat([lattice, lattice[..., :1]], dim=-1)  # wrap so the tile is seamless
    lattice = torch.cat([lattice, lattice[..., :1, :]], dim=-2)
    up = F.interpolate(lattice, size=(size + size // cells,) * 2, mode="bicubic", align_corners=True)
    return up[0, 0, :size, :size].clamp(0, 1)


def _fbm(gen: torch.Generator, size: int) -> torch.Tensor:
    """Tileable fractal noise ``(size, size)`` in [0, 1], four octaves."""
    out = sum(_noise(gen, size, 2**k) * 0.5**k for k in range(2, 6))
    return (out - out.min()) / (out.max() - out.min() + 1e-8)


def _grid_lines(size: int, cells: int, width: float) -> torch.Tensor:
    """``(size, size)`` mask in {0, 1}: 1 on the lines of a ``cells`` x ``cells`` grid."""
    coord = (torch.arange(size) + 0.5) / size * cells
    line = ((coord - coord.floor()) < width).float()
    return torch.maximum(line[:, None], line[None, :])


def _photo(name: str, size: int) -> torch.Tensor:
    """A scikit-image bundled photo, centre-cropped to a square, as ``(3, size, size)``."""
    try:
        import skimage.data
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            "tokenadapt.synthetic needs scikit-image for its photo textures; "
            "install it with `pip install tokenadapt[synthetic]`"
        ) from exc
    image = torch.from_numpy(getattr(skimage.data, name)()).float() / 255.0
    if image.ndim == 2:
        image = image[None].expand(3, -1, -1)
    else:
        image = image[..., :3].permute(2, 0, 1)
    side = min(image.shape[1:])
    top, left = (image.shape[1] - side) // 2, (image.shape[2] - side) // 2
    image = image[:, top : top + side, left : left + side]
    return F.interpolate(image[None], size=(size, size), mode="area")[0]


def _procedural(name: str, gen: torch.Generator, s: int) -> torch.Tensor:
    """One procedural texture ``(3, s, s)``; colour is mostly left to the per-surface tint."""

    def grey(value: float) -> torch.Tensor:
        return torch.full((3, s, s), value)

    rows = torch.arange(s)[:, None].expand(s, s)
    cols = torch.arange(s)[None, :].expand(s, s)
    if name == "tiles":  # 4 x 4 tiles of 0.25 m with dark grout and a little per-tile variation
        base = 0.75 + 0.2 * torch.rand(4, 4, generator=gen).repeat_interleave(s // 4, 0).repeat_interleave(s // 4, 1)
        return grey(1.0) * (base * (1 - 0.7 * _grid_lines(s, 4, 0.06)))[None]
    if name == "planks":  # 8 planks of 0.2 m along v, grain noise, staggered butt joints
        plank = rows // (s // 8)
        grain = _noise(gen, s, 32)[:, :1].expand(s, s) * 0.3 + _fbm(gen, s) * 0.2
        joint = ((cols + plank * 37) % s) < 2
        shade = 0.6 + 0.3 * torch.rand(8, generator=gen)[plank]
        value = shade * (0.8 + grain) * (1 - 0.6 * (((rows % (s // 8)) < 2) | joint).float())
        return torch.stack([value, value * 0.75, value * 0.5]).clamp(0, 1)
    if name == "bricks":  # 4 bricks of 0.25 m per row, 16 rows of 0.0625 m, running bond
        brick_row = rows // (s // 16)
        shifted = (cols + (brick_row % 2) * (s // 8)) % s
        mortar = ((rows % (s // 16)) < 1) | ((shifted % (s // 4)) < 2)
        shade = 0.7 + 0.3 * torch.rand(16, 4, generator=gen)[brick_row, shifted // (s // 4)]
        value = shade * (0.85 + 0.15 * _fbm(gen, s))
        return torch.where(mortar[None], torch.full((3, s, s), 0.85), torch.stack([value, value * 0.45, value * 0.35]))
    if name == "wallpaper":  # diamond lattice, 4 per tile (0.2 m)
        u, v = (cols + 0.5) / s * 4, (rows + 0.5) / s * 4
        d = ((u - u.floor() - 0.5).abs() + (v - v.floor() - 0.5).abs()) < 0.3
        return grey(0.9) * (0.65 + 0.35 * d.float())[None]
    if name == "checker":  # 0.1 m checker for crates and boxes
        return grey(1.0) * (0.35 + 0.6 * ((rows // (s // 4) + cols // (s // 4)) % 2).float())[None]
    if name in ("facade", "facade_glass"):  # storeys of 3 m, windows 1.2 m wide x 1.6 m high
        cells = 2 if name == "facade" else 1
        per = s // cells
        u, v = (cols % per) / per, (rows % per) / per
        frac_w, frac_h = (1.2, 1.6) if name == "facade" else (3.2, 2.4)
        size = TEXTURES[name] / cells
        window = ((u - 0.5).abs() < frac_w / size / 2) & ((v - 0.45).abs() < frac_h / size / 2)
        wall = 0.7 + 0.2 * _fbm(gen, s)
        glass = 0.15 + 0.25 * v
        return torch.where(window[None], torch.stack([glass, glass * 1.1, glass * 1.3]).clamp(0, 1), wall[None].expand(3, s, s))
    if name == "road":  # asphalt with a 0.15 m line, dashed 3 m on / 7 m off along v
        value = 0.25 + 0.1 * _fbm(gen, s)
        line = ((cols - s // 2).abs() < max(1, round(0.075 / TEXTURES[name] * s))) & (rows < 0.3 * s)
        return torch.where(line[None], torch.full((3, s, s), 0.9), value[None].expand(3, s, s))
    if name == "stripes":  # 0.1 m bands, for poles
        return grey(1.0) * (0.3 + 0.65 * ((rows // (s // 4)) % 2).float())[None]
    return _procedural_extra(name, gen, s)


def _procedural_extra(name: str, gen: torch.Generator, s: int) -> torch.Tensor:
    """The patterns and noises added for the zero-shot families, ``(3, s, s)``."""
    rows = torch.arange(s)[:, None].expand(s, s).float()
    cols = torch.arange(s)[None, :].expand(s, s).float()
    if name == "cobbles":  # 8 x 8 rounded stones of 0.125 m in staggered rows, dark joints
        row = (rows // (s // 8)).long()
        u = ((cols + (row % 2) * (s // 16)) % (s // 8)) / (s // 8) - 0.5
        v = (rows % (s // 8)) / (s // 8) - 0.5
        stone = (u.abs() ** 3 + v.abs() ** 3) < 0.09
        value = (0.55 + 0.35 * _fbm(gen, s)) * torch.where(stone, 1.0, 0.3)
        return torch.stack([value, value * 0.95, value * 0.85])
    if name == "dots":  # 5 x 5 dots of 0.06 m on a 0.1 m lattice
        u, v = (cols + 0.5) / s * 5, (rows + 0.5) / s * 5
        dot = ((u - u.floor() - 0.5) ** 2 + (v - v.floor() - 0.5) ** 2) < 0.09
        return torch.full((3, s, s), 0.9) * (0.3 + 0.7 * (~dot).float())[None]
    if name == "zigzag":  # chevrons, 4 per tile (0.25 m)
        u, v = cols / s * 4, rows / s * 4
        band = ((v + (u - u.floor() - 0.5).abs()) * 2).floor() % 2
        return torch.full((3, s, s), 1.0) * (0.3 + 0.6 * band)[None]
    if name == "veins":  # marble-like: a sine of coordinates perturbed by noise
        value = 0.6 + 0.35 * torch.sin((cols / s * 2 + 3 * _fbm(gen, s)) * 2 * torch.pi).abs() ** 0.3
        return torch.stack([value, value, value * 0.95]).clamp(0, 1)
    if name == "grid":  # 0.5 m squares with thin lines, like a floor plan or a panel wall
        return torch.full((3, s, s), 0.85) * (1 - 0.75 * _grid_lines(s, 4, 0.03))[None]
    if name == "leaves":  # green blotches over dark gaps
        value = _fbm(gen, s)
        leaf = (value > 0.45).float() * (0.5 + 0.5 * _noise(gen, s, 16))
        return torch.stack([0.25 * leaf + 0.05, 0.55 * leaf + 0.1, 0.2 * leaf + 0.05])
    if name == "rock":  # ridged noise, grey-brown
        value = 1 - (2 * _fbm(gen, s) - 1).abs()
        value = 0.35 + 0.55 * value**2
        return torch.stack([value, value * 0.92, value * 0.82])
    if name == "noise_fine":
        return _fbm(gen, s)[None].expand(3, s, s).clone()
    if name == "noise_coarse":
        return (0.2 + 0.8 * _noise(gen, s, 4))[None].expand(3, s, s).clone()
    if name == "noise_color":
        return torch.stack([_fbm(gen, s) for _ in range(3)])
    raise ValueError(f"no procedural recipe for texture {name!r}")


def _atlas_rows(tile: torch.Tensor, levels: int) -> torch.Tensor:
    """One texture's atlas rows ``(3, S + 2, W_atlas)``: its levels side by side, wrap-padded."""
    s = tile.shape[-1]
    row = torch.zeros(3, s + 2, sum((s >> lev) + 2 for lev in range(levels)))
    x = 0
    for lev in range(levels):
        small = F.avg_pool2d(tile[None], 2**lev)  # (1, 3, S >> l, S >> l): box-filtered level
        padded = F.pad(small, (1, 1, 1, 1), mode="circular")[0]
        row[:, : padded.shape[1], x : x + padded.shape[2]] = padded
        x += padded.shape[2]
    return row


@functools.lru_cache(maxsize=1)
def texture_bank() -> TextureBank:
    """The process-wide texture bank (built on first call, deterministic, about 6 MB).

    >>> bank = texture_bank()
    >>> bank.atlas.shape[:2], len(bank.names) == len(TEXTURES)
    (torch.Size([1, 3]), True)
    """
    gen = torch.Generator().manual_seed(1234)
    s = TEXTURE_SIZE
    rows = []
    for name in TEXTURES:
        tile = _photo(_PHOTOS[name], s) if name in _PHOTOS else _procedural(name, gen, s)
        rows.append(_atlas_rows(tile.clamp(0, 1).float(), MIP_LEVELS))
    widths = torch.tensor([(s >> lev) + 2 for lev in range(MIP_LEVELS)])
    level_x = torch.cumsum(widths, 0) - widths
    world = torch.tensor(list(TEXTURES.values()), dtype=torch.float32)
    atlas = torch.cat(rows, dim=1)[None].contiguous()
    return TextureBank(atlas=atlas, level_x=level_x, world_size=world, names=tuple(TEXTURES))


def sample_textures(
    bank: TextureBank,
    texture: torch.Tensor,
    uv: torch.Tensor,
    footprint: torch.Tensor,
    scale: torch.Tensor | None = None,
) -> torch.Tensor:
    """Trilinear (bilinear within and linear across mip levels) lookup for many points.

    Args:
        bank: the texture bank.
        texture: ``(M,)`` long texture ids.
        uv: ``(M, 2)`` surface coordinates in metres (u along columns, v along rows).
        footprint: ``(M,)`` world size in metres that one pixel covers on the surface; picks
            the mip level so that distant textures are filtered rather than aliased.
        scale: ``(M,)`` factor on each texture's world size (``None``: 1, the bank's sizes).

    Returns:
        ``(M, 3)`` RGB in [0, 1].
    """
    s, levels = TEXTURE_SIZE, MIP_LEVELS
    _, _, h_atlas, w_atlas = bank.atlas.shape
    world = bank.world_size[texture]  # (M,)
    if scale is not None:
        world = world * scale
    level = torch.log2((footprint * s / world).clamp_min(1.0)).clamp(max=levels - 1)
    lev0 = level.floor().long().clamp(max=levels - 2)
    w_hi = (level - lev0).unsqueeze(-1)  # (M, 1) weight of the coarser level
    frac = torch.remainder(uv / world.unsqueeze(-1), 1.0)  # (M, 2) position within the tile
    top = (texture * (s + 2) + 1).float()
    out = None
    for lev, weight in ((lev0, 1 - w_hi), (lev0 + 1, w_hi)):
        side = (s >> lev).float()
        x = bank.level_x[lev].float() + 1 + frac[:, 0] * side  # atlas pixel-edge coordinates
        y = top + frac[:, 1] * side
        grid = torch.stack([x / w_atlas * 2 - 1, y / h_atlas * 2 - 1], -1).view(1, 1, -1, 2)
        value = F.grid_sample(bank.atlas, grid, mode="bilinear", align_corners=False)[0, :, 0].T  # (M, 3)
        out = value * weight if out is None else out + value * weight
    return out

