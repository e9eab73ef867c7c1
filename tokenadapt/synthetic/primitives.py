"""Scene primitives: the ``Scene`` tensors, camera poses and the builder that samplers fill.

World frame: metres, ``+y`` up. Four primitive kinds, each a batch of tensors so the renderer
can intersect all of them at once:

- planes ``n . x = offset`` (walls, floors, ceilings, ground), the side ``n . x > offset`` open,
- axis-aligned boxes ``[lo, hi]`` (furniture, crates, buildings, kerbs, cars),
- spheres (balls, tree crowns, hills),
- vertical cylinders standing on ``base`` with ``radius`` and ``height`` (poles, pillars, trunks).

Every primitive has a material: a texture of the bank (see ``textures.TEXTURES``), a colour
tint, a uv offset and a factor on the texture's world size. The scene also carries its light,
exposure, haze and sky, so that one seed fixes the whole image.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from tokenadapt.synthetic.textures import texture_bank

__all__ = ["Scene", "SceneBuilder", "camera_pose"]

Material = tuple[int, list[float], list[float], float]
"""(texture id, tint RGB, uv offset in metres, texture scale)."""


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
        material_scale: ``(K,)`` factor on each material's texture world size; ``None`` is 1.
        light_color: RGB of the directional light (the ambient term stays white).
        exposure: gain on the whole image before clipping to [0, 1] (camera exposure).
        haze: extinction per metre; a surface at distance ``t`` is blended towards the sky's
            horizon colour by ``1 - exp(-haze * t)`` (aerial perspective, a real depth cue).
        sky_zenith, sky_horizon: RGB of the sky gradient.
        clouds: cloud cover in [0, 1] drawn over the sky (0: none).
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
    material_scale: torch.Tensor | None = None
    light_color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    exposure: float = 1.0
    haze: float = 0.0
    sky_zenith: tuple[float, float, float] = (0.35, 0.55, 0.9)
    sky_horizon: tuple[float, float, float] = (0.85, 0.9, 0.95)
    clouds: float = 0.0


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


class SceneBuilder:
    """Collects primitives and materials while a sampler runs; ``build`` makes the ``Scene``.

    Every random draw goes through ``gen``, so a sampler written with it is a pure function of
    the generator's state.
    """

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

    def material(self, textures: list[str], saturation: float = 0.5, scales: tuple[float, ...] = (1.0,)) -> Material:
        """A random texture from ``textures``, a random tint, uv offset and texture scale.

        With one scale nothing is drawn for it, so samplers written before scales existed
        draw the same numbers as before.
        """
        tex = self.bank.index(self.choice(textures))
        hue = torch.rand(3, generator=self.gen, dtype=torch.float64)
        tint = (1 - saturation) + saturation * hue / hue.max()
        brightness = self.uniform(0.6, 1.0)
        offset = [self.uniform(0, 10), self.uniform(0, 10)]
        scale = scales[0] if len(scales) == 1 else self.choice(list(scales))
        return tex, (tint * brightness).tolist(), offset, float(scale)

    def plane(self, normal, offset: float, u, v, mat) -> None:
        self.planes.append((normal, offset, u, v, mat))

    def box(self, lo, hi, mat) -> None:
        self.boxes.append((lo, hi, mat))

    def sphere(self, center, radius: float, mat) -> None:
        self.spheres.append((center, radius, mat))

    def cylinder(self, base, radius: float, height: float, mat) -> None:
        self.cylinders.append((base, radius, height, mat))

    def clear_around(self, point, radius: float) -> None:
        """Drop the boxes, spheres and cylinders that come closer than ``radius`` to ``point``.

        Samplers call it with the camera centre: a camera inside or against an object sees
        nothing else, and would render a degenerate image.
        """
        px, py, pz = (float(c) for c in point)

        def box_ok(lo, hi) -> bool:  # distance from the point to the box, 0 inside
            gap = [max(lo[k] - c, 0.0, c - hi[k]) for k, c in enumerate((px, py, pz))]
            return math.hypot(*gap) >= radius

        def sphere_ok(center, r) -> bool:
            return math.dist((px, py, pz), center) - r >= radius

        def cyl_ok(base, r, h) -> bool:
            radial = math.hypot(px - base[0], pz - base[2]) - r
            vertical = max(base[1] - py, py - base[1] - h, 0.0)
            return math.hypot(max(radial, 0.0), vertical) >= radius

        self.boxes = [b for b in self.boxes if box_ok(b[0], b[1])]
        self.spheres = [s for s in self.spheres if sphere_ok(s[0], s[1])]
        self.cylinders = [c for c in self.cylinders if cyl_ok(c[0], c[1], c[2])]

    def build(self, origin, rotation, light_dir, ambient: float, family: str, sky: bool, **look) -> Scene:
        """The ``Scene``; ``look`` sets the optional fields (``light_color``, ``exposure``, ``haze``, sky)."""

        def t(rows, width):
            return torch.tensor(rows, dtype=torch.float32).reshape(-1, width)

        mats = [p[-1] for p in self.planes + self.boxes + self.spheres + self.cylinders]
        light = torch.tensor(light_dir, dtype=torch.float32)
        scale = torch.tensor([m[3] for m in mats], dtype=torch.float32)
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
            material_scale=None if bool((scale == 1).all()) else scale,
            **look,
        )
