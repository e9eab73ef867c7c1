"""Depth semantics: z-depth, ray distance and disparity, and the conversions between them.

- **z-depth**: the point's coordinate along the optical axis, ``z``. Negative behind the camera,
  which a fisheye beyond 180 degrees images.
- **ray distance**: the point's Euclidean distance from the optical centre, ``|X|``; what a
  ray-caster returns and what stays meaningful at any angle. ``z = d * cos(theta)``.
- **disparity**: ``scale / depth`` of either kind (``scale = f * baseline`` for stereo; ``1`` for
  inverse depth, what relative-depth models such as Depth Anything predict up to an affine map).

A warp between cameras with a shared centre and axes (``warp``) leaves all three unchanged: it moves
the value, not the point. Maps are ``(H, W)`` or ``(B, H, W)`` in the camera's frame; every function
returns ``(values, valid)``, with invalid values set to 0.
"""

from __future__ import annotations

import torch

from tokenadapt.fisheye.camera import Camera
from tokenadapt.fisheye.radial import pixel_rays

_COS_EPS = 1e-6


def _cosines(depth: torch.Tensor, camera: Camera) -> tuple[torch.Tensor, torch.Tensor]:
    if not isinstance(depth, torch.Tensor) or depth.ndim not in (2, 3) \
            or tuple(depth.shape[-2:]) != (camera.height, camera.width):
        shape = tuple(depth.shape) if isinstance(depth, torch.Tensor) else type(depth).__name__
        raise ValueError(f"depth has shape {shape}; expected (H, W) or (B, H, W) with H, W = "
                         f"{camera.height}, {camera.width}, the camera's image size")
    if camera.batch_shape and (depth.ndim != 3 or depth.shape[0] != camera.batch_shape[0]):
        raise ValueError(f"depth has shape {tuple(depth.shape)} but the camera holds a batch of "
                         f"{camera.batch_shape[0]}; pass ({camera.batch_shape[0]}, H, W)")
    rays, valid = pixel_rays(camera.to(device=depth.device, dtype=depth.dtype))
    return rays[..., 2], valid


def zdepth_to_raydist(depth: torch.Tensor, camera: Camera) -> tuple[torch.Tensor, torch.Tensor]:
    """z-depth ``(B?, H, W)`` to ray distance; ``valid`` where the pixel has a ray off the image plane
    (``|cos theta| > 1e-6``) and the result is positive.

    >>> from tokenadapt.fisheye import Pinhole
    >>> cam = Pinhole(1.0, 1.0, 0.0, 0.0, 2, 1)  # pixel u = 1 looks 45 degrees off-axis
    >>> dist, valid = zdepth_to_raydist(torch.ones(1, 2), cam)
    >>> dist
    tensor([[1.0000, 1.4142]])
    """
    cos, valid = _cosines(depth, camera)
    valid = valid & (cos.abs() > _COS_EPS)
    dist = depth / torch.where(valid, cos, torch.ones_like(cos))
    valid = valid & (dist > 0) & torch.isfinite(dist)
    return torch.where(valid, dist, torch.zeros_like(dist)), valid


def raydist_to_zdepth(dist: torch.Tensor, camera: Camera) -> tuple[torch.Tensor, torch.Tensor]:
    """Ray distance ``(B?, H, W)`` to z-depth (negative behind the camera); ``valid`` where the pixel has a
    ray and the distance is positive."""
    cos, valid = _cosines(dist, camera)
    valid = valid & (dist > 0) & torch.isfinite(dist)
    z = dist * cos
    return torch.where(valid, z, torch.zeros_like(z)), valid


def depth_to_disparity(depth: torch.Tensor, scale: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """``scale / depth``; ``valid`` where ``depth > 0`` and finite. Any shape.

    >>> depth_to_disparity(torch.tensor([2.0, 0.0]))
    (tensor([0.5000, 0.0000]), tensor([ True, False]))
    """
    valid = (depth > 0) & torch.isfinite(depth)
    disp = scale / torch.where(valid, depth, torch.ones_like(depth))
    return torch.where(valid, disp, torch.zeros_like(disp)), valid


def disparity_to_depth(disparity: torch.Tensor, scale: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """``scale / disparity``; ``valid`` where ``disparity > 0`` and finite. Any shape."""
    return depth_to_disparity(disparity, scale)
