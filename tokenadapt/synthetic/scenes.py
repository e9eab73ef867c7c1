"""Procedural scenes: rooms and streets, as a few tensors of primitives, deterministic by seed.

World frame: metres, ``+y`` up, the ground / floor at ``y = 0``. Four primitive kinds, each a
batch of tensors so the renderer can intersect all of them at once:

- planes ``n . x = offset`` (room walls, floor, ceiling; the street's ground),
- axis-aligned boxes ``[lo, hi]`` (furniture, crates, buildings, kerbs, cars),
- spheres (balls, tree crowns),
- vertical cylinders standing on ``base`` with ``radius`` and ``height`` (poles, pillars, bins).

Every primitive has a material: a texture of fixed world size (see ``textures.TEXTURES``), a
colour tint and a uv offset. Objects come in a few standard sizes (crates, tables, cars, street
poles, storeys of 3 m) so that known sizes, fixed texture scales and straight edges are monocular
depth cues a model can learn, and that a fisheye lens distorts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch

from tokenadapt.synthetic.textures import texture_bank

__all__ = ["Scene", "SceneFamily", "camera_pose", "sample_room", "sample_scene", "sample_street"]

SceneFamily = Literal["room", "street"]


@dataclass
class Scene:
    """A scene and the pose of the camera that views it. All tensors are float32 unless noted.

    Attributes:
        origin: ``(3,)`` camera centre in world coordinates.
        rotation: ``(3, 3)`` camera-to-world rotation; its columns are the camera's x (right),
            y (down) and z (optical axis) directions in the world (OpenCV camera convention).
        plane_normal: ``(P, 3)`` unit normals; plane_offset ``(P,)``; plane_u / plane_v ``(P, 3)``
            unit tangents that map a hit point to texture coordinates.
        box_lo, box_hi: ``(B, 3)`` corners of axis-aligned boxes.
        sphere_center: ``(S, 3)``; sphere_radius ``(S,)``.
        cyl_base: ``(C, 3)`` centre of the bottom cap; cyl_radius, cyl_height ``(C,)``.
        material_texture: ``(P + B + S + C,)`` long texture ids, primitives in the order planes,
            boxes, spheres, cylinders; material_tint ``(K, 3)``; material_offset ``(K, 2)`` metres.
        light_dir: ``(3,)`` unit direction towards the (directional) light.
        ambient: fraction of light that reaches surfaces facing away from the light.
        family: which sampler made the scene.
        sky: whether rays can escape (streets); escaped rays show the sky and are invalid.
    """

    origin: torch.Tensor
    rotation: torch.Tensor
    plane_normal: torch.Tensor
    plane_offset: torch.Tensor
    plane_u: torch.Tensor
    plane_v: torch.Tensor
    box_lo: torch.Tensor
    box_hi: torch.Tensor
    sphere_center: torch.Tensor
    sphere_radius: torch.Tensor
    cyl_base: torch.Tensor
    cyl_radius: torch.Tensor
    cyl_height: torch.Tensor
    material_texture: torch.Tensor
    material_tint: torch.Tensor
    material_offset: torch.Tensor
    light_dir: torch.Tensor
    ambient: float
    family: str = "custom"
    sky: bool = False


def camera_pose(
    position: tuple[float, float, float], yaw_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Camera origin ``(3,)`` and camera-to-world rotation ``(3, 3)`` from a position and angles.

    Yaw turns about the world's up axis (0 looks along ``+z``), pitch tilts the optical axis up,
    roll turns the image clockwise about the optical axis.

    >>> origin, rot = camera_pose((0.0, 1.5, 0.0), yaw_deg=0.0)
    >>> rot[:, 2].tolist(), rot[:, 1].tolist()
    ([0.0, 0.0, 1.0], [0.0, -1.0, 0.0])
    """
    yaw, pitch, roll = (math.radians(a) for a in (yaw_deg, pitch_deg, roll_deg))
    forward = torch.tensor([math.cos(pitch) * math.sin(yaw), math.sin(pitch), math.cos(pitch) * math.cos(yaw)])
    up = torch.tensor([-math.sin(pitch) * math.sin(yaw), math.cos(pitch), -math.sin(pitch) * math.cos(yaw)])
    down = -up
    right = torch.linalg.cross(down, forward)  # x = y cross z for a right-handed camera frame
    c, s = math.cos(roll), math.sin(roll)
    x_axis, y_axis = c * right + s * down, -s * right + c * down
    rot = torch.stack([x_axis, y_axis, forward], dim=1)
    return torch.tensor(position, dtype=torch.float32), rot.float().where(rot.abs() > 1e-7, torch.zeros(()))


class _Builder:
    """Collects primitives and materials while a sampler runs; ``build`` makes the ``Scene``."""

    def __init__(self, gen: torch.Generator) -> None:
        self.gen = gen
        self.bank = texture_bank()
        self.planes: list[tuple] = []
        self.boxes: list[tuple] = []
        self.spheres: list[tuple] = []
        self.cylinders: list[tuple] = []

    def uniform(self, lo: float, hi: float) -> float:
        return lo + (hi - lo) * torch.rand((), generator=self.gen, dtype=torch.float64).item()

    def choice(self, options: list):
        return options[int(torch.randint(len(options), (), generator=self.gen))]

    def material(self, textures: list[str], saturation: float = 0.5) -> tuple[int, list[float], list[float]]:
        """A random texture from ``textures``, a random tint and uv offset."""
        tex = self.bank.index(self.choice(textures))
        hue = torch.rand(3, generator=self.gen, dtype=torch.float64)
        tint = (1 - saturation) + saturation * hue / hue.max()
        brightness = self.uniform(0.6, 1.0)
        offset = [self.uniform(0, 10), self.uniform(0, 10)]
        return tex, (tint * brightness).tolist(), offset

    def plane(self, normal, offset: float, u, v, mat) -> None:
        self.planes.append((normal, offset, u, v, mat))

    def box(self, lo, hi, mat) -> None:
        self.boxes.append((lo, hi, mat))

    def sphere(self, center, radius: float, mat) -> None:
        self.spheres.append((center, radius, mat))

    def cylinder(self, base, radius: float, height: float, mat) -> None:
        self.cylinders.append((base, radius, height, mat))

    def build(self, origin, rotation, light_dir, ambient: float, family: str, sky: bool) -> Scene:
        def t(rows, width):
            return torch.tensor(rows, dtype=torch.float32).reshape(-1, width)

        mats = [p[-1] for p in self.planes + self.boxes + self.spheres + self.cylinders]
        light = torch.tensor(light_dir, dtype=torch.float32)
        return Scene(
            origin=origin,
            rotation=rotation,
            plane_normal=t([p[0] for p in self.planes], 3),
            plane_offset=t([p[1] for p in self.planes], 1)[:, 0],
            plane_u=t([p[2] for p in self.planes], 3),
            plane_v=t([p[3] for p in self.planes], 3),
            box_lo=t([b[0] for b in self.boxes], 3),
            box_hi=t([b[1] for b in self.boxes], 3),
            sphere_center=t([s[0] for s in self.spheres], 3),
            sphere_radius=t([s[1] for s in self.spheres], 1)[:, 0],
            cyl_base=t([c[0] for c in self.cylinders], 3),
            cyl_radius=t([c[1] for c in self.cylinders], 1)[:, 0],
            cyl_height=t([c[2] for c in self.cylinders], 1)[:, 0],
            material_texture=torch.tensor([m[0] for m in mats], dtype=torch.long),
            material_tint=t([m[1] for m in mats], 3),
            material_offset=t([m[2] for m in mats], 2),
            light_dir=light / light.norm(),
            ambient=ambient,
            family=family,
            sky=sky,
        )


# Standard object sizes (width x, height y, depth z) in metres: known sizes are a depth cue.
_ROOM_BOXES = [(0.5, 0.5, 0.5), (0.4, 0.4, 0.4), (1.2, 0.75, 0.7), (0.6, 1.8, 0.45), (0.8, 0.45, 0.8)]
_BOX_TEXTURES = ["checker", "planks", "stripes", "coffee", "chelsea", "astronaut", "tiles"]
_WALL_TEXTURES = ["bricks", "brick_photo", "wallpaper", "tiles", "planks"]


def sample_room(gen: torch.Generator) -> Scene:
    """A closed room with furniture-like boxes, balls and cylinders, seen from inside.

    Args:
        gen: source of randomness; the scene is a pure function of its state.
    """
    b = _Builder(gen)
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
    b = _Builder(gen)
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


def sample_scene(family: SceneFamily, seed: int) -> Scene:
    """The scene of ``family`` for ``seed``; same seed, same scene, on every machine.

    >>> a, b = sample_scene("room", 3), sample_scene("room", 3)
    >>> bool((a.box_lo == b.box_lo).all()), a.family
    (True, 'room')
    """
    samplers = {"room": sample_room, "street": sample_street}
    if family not in samplers:
        raise ValueError(f"family={family!r} is not a scene family; use one of {sorted(samplers)}")
    return samplers[family](torch.Generator().manual_seed(int(seed)))
