"""Scene families: procedural worlds as a few tensors of primitives, deterministic by seed.

A family is a sampler ``torch.Generator -> Scene`` registered under a name (``FAMILIES``).
``room`` and ``street`` are the world the first sandbox was trained on; the others
(``tokenadapt.synthetic.families``) widen it so that a model trained on all families but one
can be tested on the one it never saw (the shipped sandbox trains on all nine):

- ``room``: a closed rectangular room with furniture-like boxes, balls and cylinders;
- ``street``: a straight street of building blocks, lamps, trees and cars, open to the sky;
- ``shaped_room``: convex rooms of 4-8 walls at any angle, sloped ceilings, pillars, alcoves;
- ``corridor``: long corridors with doors, pillars and staircases;
- ``clutter``: rooms crowded with tables, chairs, shelves and stacked crates, seen from low;
- ``terrain``: open ground, tilted, with hills, rocks, trees, haze and clouds;
- ``town``: crossings of streets with parked and moving cars, trees, varied skies;
- ``tabletop``: small objects on a surface in a small box, seen from 0.2-0.8 m.

Objects come in standard sizes (crates, tables, cars, storeys of 3 m) and textures have physical
sizes, so that known sizes, texture scales and straight edges are monocular depth cues a model
can learn, and that a fisheye lens distorts. Scene primitives are described in
``tokenadapt.synthetic.primitives``.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from tokenadapt.synthetic import families as _families
from tokenadapt.synthetic.primitives import Scene, SceneBuilder, camera_pose

__all__ = [
    "FAMILIES",
    "Scene",
    "SceneFamily",
    "camera_pose",
    "family_names",
    "register_family",
    "sample_room",
    "sample_scene",
    "sample_street",
]

SceneFamily = str
"""A name in ``FAMILIES`` (``"room"``, ``"street"``, ``"terrain"``, ...)."""

# Standard object sizes (width x, height y, depth z) in metres: known sizes are a depth cue.
_ROOM_BOXES = [(0.5, 0.5, 0.5), (0.4, 0.4, 0.4), (1.2, 0.75, 0.7), (0.6, 1.8, 0.45), (0.8, 0.45, 0.8)]
_BOX_TEXTURES = ["checker", "planks", "stripes", "coffee", "chelsea", "astronaut", "tiles"]
_WALL_TEXTURES = ["bricks", "brick_photo", "wallpaper", "tiles", "planks"]


def sample_room(gen: torch.Generator) -> Scene:
    """A closed room with furniture-like boxes, balls and cylinders, seen from inside.

    Args:
        gen: source of randomness; the scene is a pure function of its state.
    """
    b = SceneBuilder(gen)
    width, depth, height = b.uniform(3.0, 8.0), b.uniform(3.0, 10.0), b.uniform(2.4, 3.2)
    ex, ey, ez = [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]
    b.plane(ey, 0.0, ex, ez, b.material(["tiles", "planks", "checker"], 0.3))  # floor
    b.plane([0.0, -1.0, 0.0], -height, ex, ez, b.material(["tiles", "wallpaper"], 0.1))  # ceiling
    for normal, offset, u in (([1.0, 0, 0], 0.0, ez), ([-1.0, 0, 0], -width, ez), ([0, 0, 1.0], 0.0, ex), ([0, 0, -1.0], -depth, ex)):
        b.plane(normal, offset, u, ey, b.material(_WALL_TEXTURES, 0.5))

    cam = (b.uniform(0.5, width - 0.5), b.uniform(1.0, 1.7), b.uniform(0.5, depth - 0.5))
    clear = 0.7  # no object centre closer than this (horizontally) to the camera

    def free_spot(margin: float) -> tuple[float, float] | None:
        for _ in range(20):
            x, z = b.uniform(margin, width - margin), b.uniform(margin, depth - margin)
            if math.hypot(x - cam[0], z - cam[2]) > clear + margin:
                return x, z
        return None

    for _ in range(int(torch.randint(3, 9, (), generator=gen))):
        sx, sy, sz = b.choice(_ROOM_BOXES)
        if b.uniform(0, 1) < 0.5:
            sx, sz = sz, sx
        spot = free_spot(max(sx, sz) / 2 + 0.05)
        if spot is not None:
            x, z = spot
            b.box([x - sx / 2, 0.0, z - sz / 2], [x + sx / 2, sy, z + sz / 2], b.material(_BOX_TEXTURES, 0.7))
    for _ in range(int(torch.randint(1, 4, (), generator=gen))):
        r = b.choice([0.12, 0.25, 0.4])
        spot = free_spot(r + 0.05)
        if spot is not None:
            b.sphere([spot[0], r, spot[1]], r, b.material(["checker", "stripes", "coffee", "tiles"], 0.8))
    for _ in range(int(torch.randint(0, 4, (), generator=gen))):
        r, h = b.choice([(0.2, 0.9), (0.1, height), (0.3, 0.5)])
        spot = free_spot(r + 0.05)
        if spot is not None:
            b.cylinder([spot[0], 0.0, spot[1]], r, h, b.material(["stripes", "planks", "checker", "brick_photo"], 0.6))

    origin, rot = camera_pose(cam, b.uniform(-180, 180), b.uniform(-25, 15), b.uniform(-6, 6))
    light = [b.uniform(-0.5, 0.5), 1.0, b.uniform(-0.5, 0.5)]
    return b.build(origin, rot, light, b.uniform(0.35, 0.55), "room", sky=False)


def sample_street(gen: torch.Generator) -> Scene:
    """A straight street along ``z``: ground, kerbs, building blocks, poles, trees and cars.

    Rays that escape to the sky hit nothing: the renderer marks them invalid.

    Args:
        gen: source of randomness; the scene is a pure function of its state.
    """
    b = SceneBuilder(gen)
    road = b.uniform(3.5, 7.0)  # half width of the carriageway
    walk = b.uniform(2.0, 4.0)  # pavement width
    ex, ey, ez = [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]
    b.plane(ey, 0.0, ex, ez, b.material(["road", "gravel"], 0.1))
    length = 90.0  # beyond the evaluation depth cap of 80 m the street is only ground and sky
    for side in (-1.0, 1.0):
        x0, x1 = sorted((side * road, side * (road + walk)))
        b.box([x0, 0.0, -length], [x1, 0.15, length], b.material(["tiles", "gravel", "bricks"], 0.2))
        z = -length
        while z < length:  # a row of building blocks with gaps for side streets
            block = b.uniform(8.0, 30.0)
            storeys = int(torch.randint(2, 9, (), generator=gen))
            setback = b.uniform(0.0, 3.0)
            bx0, bx1 = sorted((side * (road + walk + setback), side * (road + walk + setback + b.uniform(8, 20))))
            b.box([bx0, 0.0, z], [bx1, 3.0 * storeys, z + block], b.material(["facade", "facade_glass", "brick_photo"], 0.4))
            z += block + (b.uniform(6.0, 14.0) if b.uniform(0, 1) < 0.25 else b.uniform(0.0, 0.5))
        z = b.uniform(-20, 0)
        spacing = b.uniform(12.0, 25.0)
        while z < 60.0:  # street lamps (0.1 m, 5 m) and trees (trunk + crown), alternating
            xp = side * (road + 0.6)
            if b.uniform(0, 1) < 0.6:
                b.cylinder([xp, 0.15, z], 0.1, 5.0, b.material(["stripes"], 0.2))
            else:
                b.cylinder([xp, 0.15, z], 0.15, 2.5, b.material(["planks"], 0.2))
                b.sphere([xp, 3.5, z], 1.5, b.material(["grass"], 0.5))
            z += spacing
    for _ in range(int(torch.randint(0, 7, (), generator=gen))):  # cars 1.8 x 1.5 x 4.2 m
        lane = b.choice([-1.0, 1.0]) * road / 2
        zc = b.uniform(-40, 60)
        if abs(zc) < 6:
            continue
        b.box([lane - 0.9, 0.0, zc - 2.1], [lane + 0.9, 1.5, zc + 2.1], b.material(["checker", "stripes", "coffee"], 0.9))

    cam = (b.uniform(-road + 1, road - 1), b.uniform(1.3, 2.2), b.uniform(-3, 3))
    yaw = b.uniform(-35, 35) + (180.0 if b.uniform(0, 1) < 0.5 else 0.0)
    if b.uniform(0, 1) < 0.25:  # sometimes look across the street at the buildings
        yaw = b.uniform(-180, 180)
    origin, rot = camera_pose(cam, yaw, b.uniform(-12, 12), b.uniform(-5, 5))
    light = [b.uniform(-1, 1), b.uniform(0.6, 1.5), b.uniform(-1, 1)]
    return b.build(origin, rot, light, b.uniform(0.3, 0.5), "street", sky=True)


FAMILIES: dict[str, Callable[[torch.Generator], Scene]] = {
    "room": sample_room,
    "street": sample_street,
    **_families.SAMPLERS,
}
"""Scene family name -> sampler; ``register_family`` adds one."""


def register_family(name: str, sampler: Callable[[torch.Generator], Scene]) -> None:
    """Add a scene family, so ``sample_scene`` and ``SyntheticDepthDataset`` can use it.

    Args:
        name: the family's name; must not be registered already.
        sampler: a pure function of a ``torch.Generator`` that returns a ``Scene``.
    """
    if not isinstance(name, str) or not name or name == "mixed":
        raise ValueError(f"family name {name!r} must be a non-empty string other than 'mixed'")
    if name in FAMILIES:
        raise ValueError(f"scene family {name!r} is already registered; pick another name")
    if not callable(sampler):
        raise TypeError(f"sampler for {name!r} must be callable (torch.Generator -> Scene), got {type(sampler).__name__}")
    FAMILIES[name] = sampler


def family_names() -> tuple[str, ...]:
    """Registered family names in registration order.

    >>> family_names()[:2]
    ('room', 'street')
    """
    return tuple(FAMILIES)


def sample_scene(family: SceneFamily, seed: int) -> Scene:
    """The scene of ``family`` for ``seed``; same seed, same scene, on every machine.

    >>> a, b = sample_scene("room", 3), sample_scene("room", 3)
    >>> bool((a.box_lo == b.box_lo).all()), a.family
    (True, 'room')
    """
    if family not in FAMILIES:
        raise ValueError(f"family={family!r} is not a scene family; use one of {sorted(FAMILIES)}")
    scene = FAMILIES[family](torch.Generator().manual_seed(int(seed)))
    if scene.family != family:  # registered samplers may be shared; the name is what the caller asked for
        scene.family = family
    return scene
