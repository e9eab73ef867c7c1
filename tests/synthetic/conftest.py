"""Shared helpers for the synthetic-world tests: an independent pinhole ray generator, scenes."""

import math

import pytest
import torch

from tokenadapt.synthetic.scenes import Scene, camera_pose


def pinhole_rays(fov_deg: float, width: int, height: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit rays ``(H, W, 3)`` of a centred pinhole, written here independently of tokenadapt.fisheye."""
    f = (width / 2) / math.tan(math.radians(fov_deg) / 2)
    v, u = torch.meshgrid(torch.arange(height).double(), torch.arange(width).double(), indexing="ij")
    rays = torch.stack([(u - (width - 1) / 2) / f, (v - (height - 1) / 2) / f, torch.ones_like(u)], -1)
    return (rays / rays.norm(dim=-1, keepdim=True)).float(), torch.ones(height, width, dtype=torch.bool)


def empty_scene(origin=(0.0, 0.0, 0.0), yaw_deg: float = 0.0) -> dict:
    """Keyword arguments of a ``Scene`` with no primitives; tests add the ones they need."""
    o, rot = camera_pose(origin, yaw_deg)
    z3, z1 = torch.zeros(0, 3), torch.zeros(0)
    return dict(origin=o, rotation=rot, plane_normal=z3, plane_offset=z1, plane_u=z3, plane_v=z3,
                box_lo=z3, box_hi=z3, sphere_center=z3, sphere_radius=z1, cyl_base=z3, cyl_radius=z1,
                cyl_height=z1, material_texture=torch.zeros(0, dtype=torch.long),
                material_tint=torch.zeros(0, 3), material_offset=torch.zeros(0, 2),
                light_dir=torch.tensor([0.0, 1.0, 0.0]), ambient=0.5)


def with_materials(kw: dict, count: int) -> Scene:
    """``Scene(**kw)`` with ``count`` plain materials (texture 0, white)."""
    kw = dict(kw, material_texture=torch.zeros(count, dtype=torch.long), material_tint=torch.ones(count, 3),
              material_offset=torch.zeros(count, 2))
    return Scene(**kw)


@pytest.fixture
def cameras():
    """The three camera models of tokenadapt.fisheye at 48 x 48, fisheyes beyond 180 degrees."""
    fisheye = pytest.importorskip("tokenadapt.fisheye")
    return {
        "pinhole": fisheye.Pinhole.from_fov(65.0, 48, 48),
        "kb200": fisheye.KannalaBrandt.equidistant(200.0, 48, 48),
        "unified": fisheye.UnifiedCamera.from_fov(190.0, 48, 48, xi=1.2),
    }
