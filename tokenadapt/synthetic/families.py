"""The scene families added for zero-shot tests: varied shapes, scales, textures, light and sky.

Each sampler is a pure function of a ``torch.Generator`` (registered in ``scenes.FAMILIES``).
Compared with ``room`` and ``street`` they also vary what a model could otherwise learn as a
constant of its world: texture source and world scale (patterns, photos, noise at 0.5-2x),
light colour and direction, exposure, haze, sky colour and clouds, and the camera's height,
pitch and roll. Geometry stays physical (metres, standard object sizes), so depth cues remain.
"""

from __future__ import annotations

import math

import torch

from tokenadapt.synthetic.primitives import Material, Scene, SceneBuilder, camera_pose
from tokenadapt.synthetic.textures import NOISE, PHOTOS, PROCEDURAL

__all__ = ["SAMPLERS", "sample_avenue", "sample_clutter", "sample_corridor", "sample_shaped_room", "sample_tabletop",
           "sample_terrain", "sample_town"]

_ANY = list(PROCEDURAL + PHOTOS + NOISE)
_SCALES = (0.5, 1.0, 2.0)
_EX, _EY, _EZ = [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]
_SKIES = [  # (zenith, horizon): clear, pale, overcast, dusk, hazy
    ((0.3, 0.5, 0.9), (0.8, 0.88, 0.95)),
    ((0.55, 0.7, 0.95), (0.9, 0.92, 0.95)),
    ((0.6, 0.62, 0.65), (0.78, 0.78, 0.8)),
    ((0.25, 0.3, 0.6), (0.95, 0.65, 0.45)),
    ((0.7, 0.75, 0.8), (0.92, 0.9, 0.85)),
]


def _any(b: SceneBuilder, saturation: float = 0.6) -> Material:
    """A material from every texture source at a random world scale."""
    return b.material(_ANY, saturation, _SCALES)


def _look(b: SceneBuilder, outdoor: bool) -> dict:
    """Light colour, exposure and (outdoors) haze and sky: the ``build`` keywords."""
    warm = b.uniform(-1, 1)  # < 0 cool, > 0 warm light
    look = {
        "light_color": (1.0 + 0.15 * warm, 1.0, 1.0 - 0.2 * warm),
        "exposure": math.exp(b.uniform(math.log(0.7), math.log(2.0))),  # log-uniform; > 1 brightens dim rooms
    }
    if outdoor:
        zenith, horizon = b.choice(_SKIES)
        look.update(sky_zenith=zenith, sky_horizon=horizon, haze=b.uniform(0.0, 0.02) ** 1.5 * 8,
                    clouds=b.choice([0.0, b.uniform(0.2, 0.9)]))
    return look


def _finish(b: SceneBuilder, cam, yaw: float, pitch: float, roll: float, family: str, outdoor: bool,
            clear: float = 0.3) -> Scene:
    """Clear the camera's surroundings, draw light and look, build."""
    b.clear_around(cam, clear)
    origin, rot = camera_pose(cam, yaw, pitch, roll)
    light = [b.uniform(-1, 1), b.uniform(0.3, 1.5), b.uniform(-1, 1)]
    ambient = b.uniform(0.2, 0.6)
    return b.build(origin, rot, light, ambient, family, sky=outdoor, **_look(b, outdoor))


def _box_room(b: SceneBuilder, width: float, depth: float, height: float) -> None:
    """Floor, ceiling and four walls of ``[0, width] x [0, height] x [0, depth]``."""
    b.plane(_EY, 0.0, _EX, _EZ, _any(b, 0.3))
    b.plane([0.0, -1.0, 0.0], -height, _EX, _EZ, _any(b, 0.2))
    for normal, offset, u in (([1.0, 0, 0], 0.0, _EZ), ([-1.0, 0, 0], -width, _EZ), ([0, 0, 1.0], 0.0, _EX),
                              ([0, 0, -1.0], -depth, _EX)):
        b.plane(normal, offset, u, _EY, _any(b, 0.5))


def sample_shaped_room(gen: torch.Generator) -> Scene:
    """A convex room of 4-8 walls at any angles, flat or sloped ceiling, pillars and alcoves."""
    b = SceneBuilder(gen)
    sides, radius, height = int(torch.randint(4, 9, (), generator=gen)), b.uniform(2.5, 8.0), b.uniform(2.3, 5.0)
    b.plane(_EY, 0.0, _EX, _EZ, _any(b, 0.3))
    slope, azim = 0.0, 0.0
    if b.uniform(0, 1) < 0.4:  # attic: a sloped ceiling that drops at most half the height at the walls
        slope = min(math.radians(b.uniform(10, 30)), math.atan(0.5 * height / radius))
        azim = b.uniform(0, 2 * math.pi)
    n = [-math.sin(slope) * math.cos(azim), -math.cos(slope), -math.sin(slope) * math.sin(azim)]
    u = [math.sin(azim), 0.0, -math.cos(azim)]
    v = [n[1] * u[2] - n[2] * u[1], n[2] * u[0] - n[0] * u[2], n[0] * u[1] - n[1] * u[0]]  # n x u
    b.plane(n, -height * math.cos(slope), u, v, _any(b, 0.2))

    def ceiling(x: float, z: float) -> float:
        return height - math.tan(slope) * (x * math.cos(azim) + z * math.sin(azim))

    start = b.uniform(0, 2 * math.pi)
    angles = sorted(start + 2 * math.pi * (k + b.uniform(-0.25, 0.25)) / sides for k in range(sides))
    corners = [(radius * math.cos(a), radius * math.sin(a)) for a in angles]
    for k in range(sides):
        (x0, z0), (x1, z1) = corners[k], corners[(k + 1) % sides]
        length = math.hypot(x1 - x0, z1 - z0)
        tx, tz = (x1 - x0) / length, (z1 - z0) / length
        nx, nz = -tz, tx  # corners run anticlockwise in (x, z): the inward normal is the left turn
        if nx * -x0 + nz * -z0 < 0:
            nx, nz = -nx, -nz
        b.plane([nx, 0.0, nz], nx * x0 + nz * z0, [tx, 0.0, tz], _EY, _any(b, 0.5))
        if b.uniform(0, 1) < 0.4:  # a pillar or a chunk of wall standing in front of it
            f = b.uniform(0.2, 0.8)
            cx, cz = x0 + f * (x1 - x0), z0 + f * (z1 - z0)
            s = b.uniform(0.3, 1.2)
            b.box([cx - s / 2, 0.0, cz - s / 2], [cx + s / 2, height + 1, cz + s / 2], _any(b, 0.4))
    inner = radius * math.cos(math.pi / sides) * 0.55
    for _ in range(int(torch.randint(2, 7, (), generator=gen))):
        r, a = inner * math.sqrt(b.uniform(0, 1)), b.uniform(0, 2 * math.pi)
        sx, sy, sz = b.uniform(0.3, 1.5), b.choice([0.45, 0.75, 1.0, 1.8]), b.uniform(0.3, 1.5)
        x, z = r * math.cos(a), r * math.sin(a)
        b.box([x - sx / 2, 0.0, z - sz / 2], [x + sx / 2, sy, z + sz / 2], _any(b, 0.7))
    if b.uniform(0, 1) < 0.5:
        b.cylinder([b.uniform(-inner, inner) * 0.7, 0.0, b.uniform(-inner, inner) * 0.7], b.uniform(0.15, 0.4), height + 1,
                   _any(b, 0.4))
    r, a = inner * math.sqrt(b.uniform(0, 1)), b.uniform(0, 2 * math.pi)
    x, z = r * math.cos(a), r * math.sin(a)
    cam = (x, b.uniform(0.8, max(0.9, min(2.2, ceiling(x, z) - 0.4))), z)
    return _finish(b, cam, b.uniform(-180, 180), b.uniform(-30, 20), b.uniform(-10, 10), "shaped_room", False, 0.4)


def sample_corridor(gen: torch.Generator) -> Scene:
    """A corridor along ``z`` with doors, pillars and often a staircase rising ahead."""
    b = SceneBuilder(gen)
    width, length = b.uniform(1.4, 3.5), b.uniform(15.0, 60.0)
    stairs = b.uniform(0, 1) < 0.6
    steps, rise, tread = int(torch.randint(6, 17, (), generator=gen)), b.uniform(0.14, 0.2), b.uniform(0.25, 0.35)
    height = b.uniform(2.4, 4.0) + (steps * rise if stairs else 0.0)
    _box_room(b, width, length, height)
    wall, door = _any(b, 0.4), _any(b, 0.7)
    z = b.uniform(1.0, 4.0)
    while z < length - 2:  # doors (frames standing 5 cm proud) and pilasters, both sides
        for wall_x, inward in ((0.0, 1.0), (width, -1.0)):
            if b.uniform(0, 1) < 0.5:
                b.box([min(wall_x, wall_x + inward * 0.05), 0.0, z], [max(wall_x, wall_x + inward * 0.05), 2.05, z + 0.9], door)
            elif b.uniform(0, 1) < 0.5:
                b.box([min(wall_x, wall_x + inward * 0.25), 0.0, z], [max(wall_x, wall_x + inward * 0.25), height, z + 0.4], wall)
        z += b.uniform(2.0, 6.0)
    z_cam = b.uniform(0.8, 3.0)
    if stairs:
        z0 = b.uniform(z_cam + 2.0, max(z_cam + 2.5, length - steps * tread - 2.0))
        stair = _any(b, 0.5)
        for k in range(steps):
            b.box([0.0, 0.0, z0 + k * tread], [width, (k + 1) * rise, length], stair)
        for k in range(0, steps, 2):  # a railing of posts along one side
            b.cylinder([0.1, (k + 1) * rise, z0 + (k + 0.5) * tread], 0.03, 0.9, _any(b, 0.2))
    cam = (b.uniform(0.4, width - 0.4), b.uniform(1.0, 2.0), z_cam)
    yaw = b.uniform(-30, 30) if b.uniform(0, 1) < 0.8 else b.uniform(-180, 180)
    return _finish(b, cam, yaw, b.uniform(-25, 25), b.uniform(-10, 10), "corridor", False)


def _table(b: SceneBuilder, x: float, z: float, sx: float, sz: float, top: float, mat: Material) -> None:
    """A table of ``sx x sz`` metres, top at ``top``, on four 5 cm legs."""
    b.box([x - sx / 2, top - 0.04, z - sz / 2], [x + sx / 2, top, z + sz / 2], mat)
    for dx in (-1, 1):
        for dz in (-1, 1):
            lx, lz = x + dx * (sx / 2 - 0.05), z + dz * (sz / 2 - 0.05)
            b.box([lx - 0.025, 0.0, lz - 0.025], [lx + 0.025, top - 0.04, lz + 0.025], mat)


def sample_clutter(gen: torch.Generator) -> Scene:
    """A rectangular room crowded with tables, chairs, shelves, crates and bins."""
    b = SceneBuilder(gen)
    width, depth, height = b.uniform(3.0, 7.0), b.uniform(3.0, 8.0), b.uniform(2.4, 3.5)
    _box_room(b, width, depth, height)
    cam = (b.uniform(0.6, width - 0.6), b.uniform(0.5, 1.8), b.uniform(0.6, depth - 0.6))
    for _ in range(int(torch.randint(8, 20, (), generator=gen))):
        x, z, kind = b.uniform(0.4, width - 0.4), b.uniform(0.4, depth - 0.4), b.uniform(0, 1)
        if math.hypot(x - cam[0], z - cam[2]) < 0.8:
            continue
        mat = _any(b, 0.7)
        if kind < 0.25:
            _table(b, x, z, b.choice([0.6, 0.8, 1.2, 1.6]), b.choice([0.6, 0.8]), b.choice([0.45, 0.72, 0.9]), mat)
        elif kind < 0.4:  # a chair: seat 0.45 m, back 0.9 m
            _table(b, x, z, 0.45, 0.45, 0.45, mat)
            b.box([x - 0.225, 0.45, z + 0.19], [x + 0.225, 0.9, z + 0.225], mat)
        elif kind < 0.55:  # a shelf against nothing in particular: frame and boards
            sx, sy = b.choice([0.8, 1.2]), b.choice([1.2, 1.8, 2.0])
            for y in [0.0, sy / 3, 2 * sy / 3, sy - 0.03]:
                b.box([x - sx / 2, y, z - 0.18], [x + sx / 2, y + 0.03, z + 0.18], mat)
            for dx in (-1, 1):
                b.box([x + dx * sx / 2 - 0.02, 0.0, z - 0.18], [x + dx * sx / 2 + 0.02, sy, z + 0.18], mat)
        elif kind < 0.8:  # a stack of 1-3 crates
            s, y = b.choice([0.3, 0.4, 0.5]), 0.0
            for _ in range(int(torch.randint(1, 4, (), generator=gen))):
                b.box([x - s / 2, y, z - s / 2], [x + s / 2, y + s, z + s / 2], mat)
                y, x = y + s, x + b.uniform(-0.05, 0.05)
        elif kind < 0.9:
            b.cylinder([x, 0.0, z], b.choice([0.15, 0.25]), b.choice([0.4, 0.7, 1.0]), mat)
        else:
            r = b.choice([0.1, 0.2, 0.3])
            b.sphere([x, r, z], r, mat)
    return _finish(b, cam, b.uniform(-180, 180), b.uniform(-40, 15), b.uniform(-12, 12), "clutter", False, 0.35)


def _tree(b: SceneBuilder, x: float, y: float, z: float, size: float) -> None:
    """A trunk and one to three crowns, ``size`` a scale factor around 1 (a 5 m tree)."""
    trunk, crown = _any(b, 0.3), b.material(["leaves", "grass", "noise_color", "noise_fine"], 0.6, _SCALES)
    b.cylinder([x, y, z], 0.15 * size, 2.5 * size, trunk)
    for k in range(int(torch.randint(1, 4, (), generator=b.gen))):
        r = (1.5 - 0.35 * k) * size
        b.sphere([x + b.uniform(-0.3, 0.3) * size, y + (3.0 + 1.2 * k) * size, z + b.uniform(-0.3, 0.3) * size], r, crown)


def sample_terrain(gen: torch.Generator) -> Scene:
    """Open, slightly tilted ground with hills, rocks and trees under a varied sky."""
    b = SceneBuilder(gen)
    tilt, azim = math.radians(b.uniform(0, 6)), b.uniform(0, 2 * math.pi)
    n = [math.sin(tilt) * math.cos(azim), math.cos(tilt), math.sin(tilt) * math.sin(azim)]
    b.plane(n, 0.0, _EX, _EZ,
            b.material(["grass", "gravel", "rock", "noise_fine", "noise_color", "cobbles", "moon_photo"], 0.4, _SCALES))

    def ground(x: float, z: float) -> float:
        return -(n[0] * x + n[2] * z) / n[1]

    for _ in range(int(torch.randint(2, 8, (), generator=gen))):  # hills: big spheres sunk into the ground
        r, a = b.uniform(10, 60), b.uniform(0, 2 * math.pi)
        d = r + b.uniform(10, 150)
        x, z = d * math.cos(a), d * math.sin(a)
        hill = b.material(["grass", "rock", "noise_coarse", "leaves"], 0.5, _SCALES)
        b.sphere([x, ground(x, z) - r * b.uniform(0.5, 0.9), z], r, hill)
    for _ in range(int(torch.randint(3, 25, (), generator=gen))):
        d, a = 3 + 40 * b.uniform(0, 1) ** 2, b.uniform(0, 2 * math.pi)
        x, z = d * math.cos(a), d * math.sin(a)
        if b.uniform(0, 1) < 0.5:
            _tree(b, x, ground(x, z), z, b.uniform(0.5, 2.0))
        elif b.uniform(0, 1) < 0.7:
            r = b.uniform(0.2, 1.5)
            b.sphere([x, ground(x, z) + r * b.uniform(-0.5, 0.3), z], r, b.material(["rock", "gravel", "noise_fine"], 0.3, _SCALES))
        else:
            s = b.uniform(0.5, 2.0)
            b.box([x - s, ground(x, z) - 0.5, z - s], [x + s, ground(x, z) + s, z + s], _any(b, 0.3))
    h = b.uniform(1.0, 3.0) if b.uniform(0, 1) < 0.8 else b.uniform(5.0, 15.0)
    cam = (0.0, h / n[1], 0.0)  # h above the ground along the vertical
    pitch = b.uniform(-30, 10) if h < 4 else b.uniform(-45, 0)
    return _finish(b, cam, b.uniform(-180, 180), pitch, b.uniform(-10, 10), "terrain", True, 0.5)


def _car(b: SceneBuilder, x: float, z: float, along_z: bool) -> None:
    """A car, van or lorry: a body box and a cabin box, standard sizes."""
    w, h, length, cab_h = b.choice([(1.8, 0.9, 4.2, 0.6), (1.7, 0.8, 3.6, 0.6), (2.0, 1.4, 5.0, 0.9), (2.5, 2.6, 8.0, 0.0)])
    mat = _any(b, 0.9)
    sx, sz = (w, length) if along_z else (length, w)
    b.box([x - sx / 2, 0.2, z - sz / 2], [x + sx / 2, 0.2 + h, z + sz / 2], mat)
    if cab_h > 0:
        cx, cz = (sx * 0.9, sz * 0.5) if along_z else (sx * 0.5, sz * 0.9)
        glass = b.material(["facade_glass", "noise_fine"], 0.2)
        b.box([x - cx / 2, 0.2 + h, z - cz / 2], [x + cx / 2, 0.2 + h + cab_h, z + cz / 2], glass)


def sample_town(gen: torch.Generator) -> Scene:
    """A crossing of two streets: four blocks of buildings, cars, trees, lamps, a varied sky."""
    b = SceneBuilder(gen)
    road = b.uniform(3.0, 8.0)  # half width of both carriageways
    b.plane(_EY, 0.0, _EX, _EZ, b.material(["road", "gravel", "cobbles", "noise_fine"], 0.2, _SCALES))
    walk = b.uniform(1.5, 4.0)
    for qx in (-1, 1):
        for qz in (-1, 1):  # a pavement slab and buildings in each quadrant
            x0, z0 = qx * road, qz * road
            b.box([min(x0, qx * 120), 0.0, min(z0, qz * 120)], [max(x0, qx * 120), 0.15, max(z0, qz * 120)],
                  b.material(["tiles", "cobbles", "gravel", "grid"], 0.2, _SCALES))
            along = road + walk
            while along < 110:  # buildings along the z street
                size, storeys = b.uniform(8, 25), int(torch.randint(1, 12, (), generator=gen))
                bx, bz = qx * (road + walk + b.uniform(0, 3)), qz * along
                facade = b.material(["facade", "facade_glass", "brick_photo", "bricks", "grid", "noise_coarse"], 0.5, _SCALES)
                b.box([min(bx, bx + qx * 15), 0.0, min(bz, bz + qz * size)],
                      [max(bx, bx + qx * 15), 3.0 * storeys, max(bz, bz + qz * size)], facade)
                along += size + b.uniform(0, 3)
            for _k in range(int(torch.randint(0, 4, (), generator=gen))):  # trees and lamps on the pavement
                zt = qz * b.uniform(road + 2, 60)
                if b.uniform(0, 1) < 0.5:
                    _tree(b, qx * (road + 0.8), 0.15, zt, b.uniform(0.6, 1.4))
                else:
                    b.cylinder([qx * (road + 0.5), 0.15, zt], 0.1, b.uniform(4, 8), _any(b, 0.2))
    for _ in range(int(torch.randint(2, 12, (), generator=gen))):
        along_z = b.uniform(0, 1) < 0.6
        lane, pos = b.uniform(-road + 1.2, road - 1.2), b.choice([-1, 1]) * b.uniform(road + 4, 70)
        x, z = (lane, pos) if along_z else (pos, lane)
        _car(b, x, z, along_z)
    h = b.uniform(1.0, 2.2) if b.uniform(0, 1) < 0.7 else b.uniform(3.0, 8.0)
    cam = (b.uniform(-road + 0.5, road - 0.5), h, b.uniform(-road - 10, road + 10) if b.uniform(0, 1) < 0.5 else 0.0)
    yaw = b.choice([0.0, 90.0, 180.0, -90.0]) + b.uniform(-40, 40)
    return _finish(b, cam, yaw, b.uniform(-25, 15), b.uniform(-10, 10), "town", True, 1.0)


def sample_tabletop(gen: torch.Generator) -> Scene:
    """Small objects (books, cups, fruit, boxes) on a surface inside a small box, seen up close."""
    b = SceneBuilder(gen)
    width, depth, height = b.uniform(1.0, 3.0), b.uniform(1.0, 3.0), b.uniform(1.0, 2.5)
    _box_room(b, width, depth, height)
    cam = (b.uniform(0.3, width - 0.3), b.uniform(0.12, 0.8), b.uniform(0.3, depth - 0.3))
    for _ in range(int(torch.randint(4, 16, (), generator=gen))):
        x, z, kind = b.uniform(0.1, width - 0.1), b.uniform(0.1, depth - 0.1), b.uniform(0, 1)
        mat = _any(b, 0.8)
        if kind < 0.35:  # books and boxes, sometimes stacked
            sx, sy, sz = b.choice([(0.15, 0.03, 0.22), (0.2, 0.05, 0.28), (0.1, 0.1, 0.1), (0.3, 0.2, 0.2)])
            y = 0.0
            for _ in range(int(torch.randint(1, 4, (), generator=gen))):
                b.box([x - sx / 2, y, z - sz / 2], [x + sx / 2, y + sy, z + sz / 2], mat)
                y += sy
        elif kind < 0.65:  # cups, cans, bottles
            r, h = b.choice([(0.04, 0.1), (0.033, 0.12), (0.035, 0.3), (0.1, 0.2)])
            b.cylinder([x, 0.0, z], r, h, mat)
        else:  # fruit and balls
            r = b.choice([0.03, 0.04, 0.06, 0.11])
            b.sphere([x, r, z], r, mat)
    # Mostly looking down at the surface and its objects, sometimes across at the walls.
    pitch = b.uniform(-60, -10) if b.uniform(0, 1) < 0.7 else b.uniform(-15, 15)
    return _finish(b, cam, b.uniform(-180, 180), pitch, b.uniform(-12, 12), "tabletop", False, 0.08)


def sample_avenue(gen: torch.Generator) -> Scene:
    """A straight street with the newer families' variety: any texture, varied light and sky, raised cameras.

    ``street`` keeps the first sandbox's fixed look and eye-level cameras; an avenue has the same
    kind of geometry (a carriageway along ``z``, kerbs, a row of building blocks on each side with
    gaps for side streets, trees, lamps and vehicles) with 1-12 storeys, any texture source at
    0.5-2x world scale, light, exposure, haze and sky drawn as for ``terrain`` and ``town``, and a
    camera at eye or car height (1-2.2 m) or raised (a bus, a balcony, a pole: 3-12 m) looking
    along or across the street. No crossing: that is ``town``'s.
    """
    b = SceneBuilder(gen)
    road, walk = b.uniform(3.0, 9.0), b.uniform(1.5, 5.0)  # carriageway half width, pavement width
    b.plane(_EY, 0.0, _EX, _EZ, b.material(["road", "gravel", "cobbles", "noise_fine", "tiles"], 0.2, _SCALES))
    length = 110.0
    for side in (-1.0, 1.0):
        x0, x1 = sorted((side * road, side * (road + walk)))
        b.box([x0, 0.0, -length], [x1, 0.15, length], b.material(["tiles", "cobbles", "gravel", "grid"], 0.2, _SCALES))
        z = -length
        while z < length:  # building blocks, sometimes with a gap for a side street
            block, storeys = b.uniform(6.0, 30.0), int(torch.randint(1, 13, (), generator=gen))
            x_front = side * (road + walk + b.uniform(0.0, 4.0))
            x_back = x_front + side * b.uniform(8.0, 25.0)
            b.box([min(x_front, x_back), 0.0, z], [max(x_front, x_back), b.uniform(2.8, 3.6) * storeys, z + block],
                  b.material(["facade", "facade_glass", "brick_photo", "bricks", "grid", "noise_coarse", "planks"],
                             0.5, _SCALES))
            z += block + (b.uniform(6.0, 16.0) if b.uniform(0, 1) < 0.25 else b.uniform(0.0, 1.0))
        z, spacing = b.uniform(-30, 0), b.uniform(8.0, 25.0)
        while z < 80.0:  # trees and lamps along the kerb
            if b.uniform(0, 1) < 0.5:
                _tree(b, side * (road + 0.8), 0.15, z, b.uniform(0.6, 1.5))
            else:
                b.cylinder([side * (road + 0.5), 0.15, z], 0.1, b.uniform(4.0, 9.0), _any(b, 0.2))
            z += spacing
    for _ in range(int(torch.randint(0, 14, (), generator=gen))):  # vehicles in the lanes and parked at the kerb
        x = b.choice([-1.0, 1.0]) * b.uniform(1.2, road - 1.2)
        _car(b, x, b.uniform(-60, 80), True)
    raised = b.uniform(0, 1) < 0.4
    h = b.uniform(3.0, 12.0) if raised else b.uniform(1.0, 2.2)
    cam = (b.uniform(-(road + walk) + 0.5, road + walk - 0.5), h, b.uniform(-5.0, 5.0))
    yaw = b.uniform(-40, 40) + (180.0 if b.uniform(0, 1) < 0.5 else 0.0)
    if b.uniform(0, 1) < 0.25:  # sometimes look across at the buildings
        yaw = b.uniform(-180, 180)
    pitch = b.uniform(-40, 5) if raised else b.uniform(-20, 15)
    return _finish(b, cam, yaw, pitch, b.uniform(-10, 10), "avenue", True, 1.0)


SAMPLERS = {
    "shaped_room": sample_shaped_room,
    "corridor": sample_corridor,
    "clutter": sample_clutter,
    "terrain": sample_terrain,
    "town": sample_town,
    "tabletop": sample_tabletop,
    "avenue": sample_avenue,
}
"""The families of this module, in the order ``scenes.FAMILIES`` lists them."""
