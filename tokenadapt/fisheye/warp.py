"""Warps between camera frames: ``T`` (perspective -> fisheye) and ``T^-1`` (fisheye -> perspective).

Both cameras share the optical centre and axes, so a warp is a pure resampling: for every pixel of
the destination frame, ``dst.unproject`` gives its ray and ``src.project`` the source pixel to read.
Depth values need no change under such a warp (z-depth, ray distance and disparity of a 3-D point
are the same in both frames; see ``depth`` for converting between them).

Resampling uses ``torch.nn.functional.grid_sample`` with ``align_corners=False``, which matches the
OpenCV pixel-centre convention used by the cameras: pixel ``i`` has centre ``i`` and the image spans
``[-0.5, W - 0.5]``. Values between the outer pixel centres and the image edge replicate the border
(OpenCV's ``BORDER_REPLICATE``). Modes:

- ``"bilinear"``: for images. With a ``valid`` mask, an output is valid only if all four taps are.
- ``"nearest"``: for depth; never mixes values.
- ``"masked_bilinear"``: for depth; bilinear weights renormalized over the valid taps, so valid and
  invalid values never blend across the mask's edge (values across a depth discontinuity inside the
  valid region still blend; use ``"nearest"`` where that matters).

Grids are computed once per camera pair: ``WarpGrid`` holds one explicitly, and the two functions
keep the last few in a small cache keyed by camera identity (cameras are immutable). For the package's
cameras (all radially symmetric) a grid comes from a 1-D table per camera, ~1e-8 px from the
per-pixel maps (see ``radial``); other cameras, and cameras whose parameters need gradients, take the
per-pixel ``dst.unproject`` / ``src.project`` path.
"""

from __future__ import annotations

import weakref
from collections import OrderedDict
from typing import Literal

import torch
import torch.nn.functional as F

from tokenadapt.fisheye._checks import check_choice
from tokenadapt.fisheye.camera import Camera
from tokenadapt.fisheye.radial import pixel_rays, radial_grid

Mode = Literal["nearest", "bilinear", "masked_bilinear"]
_MODES = ("nearest", "bilinear", "masked_bilinear")
_CACHE_SIZE = 8
_OUTSIDE = -4.0  # a grid coordinate whose bilinear and nearest taps all miss the image
_cache: OrderedDict[tuple[int, int], tuple[weakref.ref, weakref.ref, WarpGrid]] = OrderedDict()


class WarpGrid:
    """Where every pixel of ``dst``'s frame reads from ``src``'s image; build once, apply to many batches.

    Attributes:
        pixels: source pixel coordinates ``(H, W, 2)`` or ``(B, H, W, 2)`` per destination pixel, in the
            layout of ``cv2.fisheye.initUndistortRectifyMap``'s maps (a property, built on first use).
        valid: ``(H, W)`` or ``(B, H, W)`` bool: the destination pixel has a ray, the source camera
            images it, and it lands on the source image.
        grid: the same coordinates for ``grid_sample`` (``align_corners=False``, zero padding): normalized,
            clamped to the outer pixel centres, and far outside the image where ``valid`` is False.

    >>> from tokenadapt.fisheye import KannalaBrandt, Pinhole
    >>> src, dst = Pinhole.from_fov(90.0, 64, 48), KannalaBrandt.equidistant(120.0, 64, 48)
    >>> warp = WarpGrid(src, dst)
    >>> out, valid = warp.apply(torch.rand(2, 3, 48, 64))
    >>> out.shape, valid.shape
    (torch.Size([2, 3, 48, 64]), torch.Size([2, 48, 64]))
    """

    def __init__(self, src: Camera, dst: Camera, rotation: torch.Tensor | None = None) -> None:
        for name, cam in (("src", src), ("dst", dst)):
            if not isinstance(cam, Camera):
                raise TypeError(f"{name} has type {type(cam).__name__}; expected a tokenadapt.fisheye Camera")
        if src.batch_shape and dst.batch_shape and src.batch_shape != dst.batch_shape:
            raise ValueError(f"src holds a batch of {src.batch_shape[0]} cameras and dst of "
                             f"{dst.batch_shape[0]}; give both the same B, or one unbatched camera")
        rotation = _check_rotation(rotation, src.batch_shape or dst.batch_shape)
        if rotation is not None and not (src.batch_shape or dst.batch_shape) and rotation.ndim == 3:
            self.batch_shape: tuple[int, ...] = (rotation.shape[0],)
        else:
            self.batch_shape = src.batch_shape or dst.batch_shape
        self.src_size, self.dst_size = (src.width, src.height), (dst.width, dst.height)
        self._cameras = (src, dst)  # immutable; kept to rebuild ``pixels`` on request
        self._rotation = rotation
        self._pixels: torch.Tensor | None = None
        # The 1-D table needs both cameras on one optical axis; a rotation takes the per-pixel path.
        fast = radial_grid(src, dst, normalized=True) if rotation is None else None
        if fast is None:
            pixels, in_model = _per_pixel_map(src, dst, rotation)
            self._pixels = pixels
            scale = torch.tensor([2 / src.width, 2 / src.height], dtype=pixels.dtype, device=pixels.device)
            offset = torch.tensor([1 / src.width - 1, 1 / src.height - 1], dtype=pixels.dtype, device=pixels.device)
            grid = torch.addcmul(offset, pixels, scale)  # (2 p + 1) / size - 1
        else:
            grid, in_model = fast  # in_model None: NaN coordinates mark the pixels without a ray
        # On the image <=> |grid| <= 1 (the image spans [-0.5, size - 0.5]); NaN compares False.
        gx, gy = grid.unbind(-1)
        valid = (gx.abs() <= 1).logical_and_(gy.abs() <= 1)
        self.valid = valid if in_model is None else valid.logical_and_(in_model)
        self._all_valid = all_true(self.valid)
        # Clamped to the outer pixel centres, zero padding reads what border padding would; invalid entries
        # point far outside, so they sample exactly 0 and ``apply`` needs no masking pass for ``fill=0``.
        # In place, one coordinate plane at a time (contiguous for the radial path's layout).
        gx.clamp_(1 / src.width - 1, 1 - 1 / src.width)
        gy.clamp_(1 / src.height - 1, 1 - 1 / src.height)
        self.grid = grid if self._all_valid else grid.masked_fill_(~self.valid[..., None], _OUTSIDE)

    @property
    def pixels(self) -> torch.Tensor:
        """Source pixel coordinates ``(B?, H, W, 2)`` per destination pixel, in the layout of
        ``cv2.fisheye.initUndistortRectifyMap``'s maps; computed on first use. Where ``valid`` is False the
        values mean nothing (NaN on the radial path)."""
        if self._pixels is None:
            fast = radial_grid(*self._cameras) if self._rotation is None else None
            self._pixels = (_per_pixel_map(*self._cameras, self._rotation) if fast is None else fast)[0]
        return self._pixels

    def apply(self, x: torch.Tensor, mode: Mode = "bilinear", valid: torch.Tensor | None = None,
              fill: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
        """Resample ``x`` ``(N, C, H_src, W_src)`` to ``(N, C, H_dst, W_dst)``; returns ``(out, valid)``.

        Args:
            x: source images or maps. With a batched grid ``N`` must equal its ``B``.
            mode: ``"bilinear"``, ``"nearest"`` or ``"masked_bilinear"`` (see the module docstring).
            valid: optional ``(N, H_src, W_src)`` bool mask of the source values to trust.
            fill: the value written where the result is invalid.

        Returns:
            ``out`` ``(N, C, H_dst, W_dst)`` and ``valid`` ``(N, H_dst, W_dst)``.
        """
        check_choice(mode, "mode", _MODES)
        if not isinstance(x, torch.Tensor) or x.ndim != 4 or (x.shape[-1], x.shape[-2]) != self.src_size:
            shape = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
            raise ValueError(f"x has shape {shape}; expected (N, C, {self.src_size[1]}, {self.src_size[0]}), "
                             f"the source camera's height and width")
        n, c = x.shape[:2]
        if self.batch_shape and n != self.batch_shape[0]:
            raise ValueError(f"x holds a batch of {n} but the warp has one camera per sample for "
                             f"{self.batch_shape[0]}; pass {self.batch_shape[0]} samples")
        if valid is not None and (valid.shape != (n,) + x.shape[2:] or valid.dtype != torch.bool):
            raise ValueError(f"valid has shape {tuple(valid.shape)} and dtype {valid.dtype}; expected a "
                             f"bool mask of shape {(n,) + tuple(x.shape[2:])}")
        if not x.is_floating_point():
            raise TypeError(f"x has dtype {x.dtype}; expected a floating dtype, e.g. x.float()")
        grid = self.grid.to(device=x.device, dtype=x.dtype)
        geo_valid = self.valid.to(x.device)
        if not self.batch_shape:
            geo_valid = geo_valid.expand((n,) + geo_valid.shape)
        if valid is not None and all_true(valid):
            valid = None  # nothing to mask: the plain kernels, on C channels instead of C + 1
        if mode == "masked_bilinear" and valid is None:
            mode = "bilinear"  # the weights over an all-valid mask sum to 1
        if valid is None:
            out, ok = self._sample(x, grid, mode), geo_valid.clone()
            if self._all_valid or fill == 0:
                return out, ok  # invalid grid entries point outside the image: they sampled exactly 0
        else:
            both = self._sample(self._with_mask(x, valid, weigh=mode == "masked_bilinear"), grid,
                                "bilinear" if mode == "masked_bilinear" else mode)
            num, w = both[:, :c], both[:, c]
            if mode == "masked_bilinear":
                ok = w > 1e-4
                out = num / w[:, None].clamp_min(1e-4)  # where w is smaller the output is masked below
            else:
                out, ok = num, w >= 1 - 1e-4 if mode == "bilinear" else w > 0.5
            ok = ok & geo_valid
        # In place on grid_sample's output (its backward does not need it): no extra full-size tensors.
        return out.masked_fill_(~ok[:, None], fill), ok

    @staticmethod
    def _with_mask(x: torch.Tensor, valid: torch.Tensor, weigh: bool) -> torch.Tensor:
        """``x`` (times the mask if ``weigh``) and the mask as one more channel, ``(N, C + 1, H, W)``."""
        m = valid[:, None].to(x.dtype)
        if x.requires_grad:  # out= has no autograd
            return torch.cat([x * m if weigh else x, m], 1)
        buf = torch.empty(x.shape[0], x.shape[1] + 1, *x.shape[2:], dtype=x.dtype, device=x.device)
        if weigh:
            torch.mul(x, m, out=buf[:, :-1])
        else:
            buf[:, :-1] = x
        buf[:, -1:] = m
        return buf

    def _sample(self, x: torch.Tensor, grid: torch.Tensor, mode: str) -> torch.Tensor:
        n, c, h, w = x.shape
        if self.batch_shape:
            return F.grid_sample(x, grid, mode=mode, padding_mode="zeros", align_corners=False)
        # One grid for the whole batch: fold the batch into channels, so the grid is read once.
        out = F.grid_sample(x.reshape(1, n * c, h, w), grid[None], mode=mode, padding_mode="zeros",
                            align_corners=False)
        return out.reshape(n, c, *out.shape[-2:])


def all_true(mask: torch.Tensor) -> bool:
    """``bool(mask.all())`` for a bool tensor, faster on CPU: ``Tensor.all`` on bool is not vectorized
    there, a byte-wise minimum is."""
    return mask.numel() == 0 or bool(mask.view(torch.uint8).amin())


def _check_rotation(rotation: torch.Tensor | None, batch: tuple[int, ...]) -> torch.Tensor | None:
    if rotation is None:
        return None
    if not isinstance(rotation, torch.Tensor) or rotation.shape[-2:] != (3, 3) or rotation.ndim not in (2, 3):
        shape = tuple(rotation.shape) if isinstance(rotation, torch.Tensor) else type(rotation).__name__
        raise ValueError(f"rotation has shape {shape}; expected (3, 3) or (B, 3, 3) rotation matrices")
    if rotation.ndim == 3 and batch and rotation.shape[0] != batch[0]:
        raise ValueError(f"rotation holds {rotation.shape[0]} matrices for a batch of {batch[0]} cameras")
    eye = torch.eye(3, dtype=rotation.dtype, device=rotation.device)
    if not torch.allclose(rotation @ rotation.transpose(-1, -2), eye.expand_as(rotation), atol=1e-4):
        raise ValueError("rotation is not orthonormal (R @ R.T != I); pass rotation matrices")
    return rotation


def _per_pixel_map(src: Camera, dst: Camera, rotation: torch.Tensor | None = None
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """``src.project(R @ dst.unproject(...))`` at every ``dst`` pixel: ``(B?, H, W, 2)`` pixels and validity."""
    rays, valid = pixel_rays(dst)  # (B?, H, W, 3)
    if rotation is not None:
        r = rotation.to(rays)
        if r.ndim == 3 and rays.ndim == 3:
            rays, valid = rays.expand(r.shape[:1] + rays.shape), valid.expand(r.shape[:1] + valid.shape)
        rays = torch.einsum("...ij,...hwj->...hwi", r, rays)  # dst-frame rays in src's frame
    if src.batch_shape and rays.ndim == 3:
        rays, valid = rays.expand(src.batch_shape + rays.shape), valid.expand(src.batch_shape + valid.shape)
    pixels, in_model = src.project(rays)  # (B?, H, W, 2)
    return pixels, valid & in_model


def warp_grid(src: Camera, dst: Camera, rotation: torch.Tensor | None = None) -> WarpGrid:
    """The ``WarpGrid`` from ``src`` to ``dst``, from a small cache keyed by the two camera objects.

    Args:
        src: the camera of the images to read.
        dst: the camera of the frame to fill.
        rotation: optional ``(3, 3)`` or ``(B, 3, 3)`` rotation taking ``dst``-frame rays into
            ``src``'s frame (the cameras share a centre; their optical axes differ). Not cached.

    Cameras whose parameters require gradients are not cached.
    """
    if rotation is not None or any(p.requires_grad for cam in (src, dst) for p in cam.params().values()):
        return WarpGrid(src, dst, rotation)
    key = (id(src), id(dst))
    hit = _cache.get(key)
    if hit is not None and hit[0]() is src and hit[1]() is dst:
        _cache.move_to_end(key)
        return hit[2]
    grid = WarpGrid(src, dst)
    _cache[key] = (weakref.ref(src), weakref.ref(dst), grid)
    while len(_cache) > _CACHE_SIZE:
        _cache.popitem(last=False)
    return grid


def perspective_to_fisheye(images: torch.Tensor, src: Camera, dst: Camera, *, mode: Mode = "bilinear",
                           valid: torch.Tensor | None = None, fill: float = 0.0,
                           rotation: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """``T``: synthesize fisheye images from perspective ones.

    Args:
        images: ``(B, C, H, W)`` or ``(C, H, W)`` in ``src``'s frame (usually a ``Pinhole``).
        src: the camera the images were taken with.
        dst: the fisheye camera to synthesize (usually a ``KannalaBrandt``), ``()`` or ``(B,)`` batched.
        mode: ``"bilinear"`` (default), ``"nearest"`` or ``"masked_bilinear"``.
        valid: optional ``(B, H, W)`` or ``(H, W)`` mask of trusted source pixels.
        fill: value of the invalid output pixels.
        rotation: optional ``(3, 3)`` / ``(B, 3, 3)``: fisheye-frame rays into the source's frame, so
            the fisheye looks elsewhere than the source (its content lands off the fisheye's axis).

    Returns:
        ``(images, valid)``: ``(B, C, H', W')`` or ``(C, H', W')`` in ``dst``'s frame, and the mask of
        pixels that see the source image, ``(B, H', W')`` or ``(H', W')``.
    """
    unbatched = isinstance(images, torch.Tensor) and images.ndim == 3
    if unbatched:
        images, valid = images[None], None if valid is None else valid[None]
    out, ok = warp_grid(src, dst, rotation).apply(images, mode, valid, fill)
    return (out[0], ok[0]) if unbatched else (out, ok)


def fisheye_to_perspective(maps: torch.Tensor, src: Camera, dst: Camera, *, mode: Mode = "masked_bilinear",
                           valid: torch.Tensor | None = None, fill: float = 0.0,
                           rotation: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """``T^-1``: bring maps predicted on fisheye images (e.g. depth) back to the perspective frame.

    Gradients flow to ``maps`` (not to the cameras through the cached grid).

    Args:
        maps: ``(B, H, W)`` or ``(B, C, H, W)`` in ``src``'s frame.
        src: the fisheye camera of the maps, ``()`` or ``(B,)`` batched.
        dst: the perspective camera to return to (usually the ``Pinhole`` the input came from).
        mode: ``"masked_bilinear"`` (default), ``"nearest"`` or ``"bilinear"``.
        valid: optional ``(B, H, W)`` mask of trusted values, e.g. ``perspective_to_fisheye``'s.
        fill: value of the invalid output pixels.
        rotation: optional ``(3, 3)`` / ``(B, 3, 3)``: perspective-frame rays into the fisheye's frame
            (the transpose of the one given to ``perspective_to_fisheye``).

    Returns:
        ``(maps, valid)`` in ``dst``'s frame, with the layout of the input, and ``(B, H', W')``.

    >>> from tokenadapt.fisheye import KannalaBrandt, Pinhole
    >>> pin, fish = Pinhole.from_fov(90.0, 32, 32), KannalaBrandt.equidistant(90.0, 32, 32)
    >>> depth = torch.full((2, 32, 32), 3.0, requires_grad=True)
    >>> back, valid = fisheye_to_perspective(depth, fish, pin)
    >>> back.shape, torch.allclose(back[valid], torch.tensor(3.0))
    (torch.Size([2, 32, 32]), True)
    """
    squeeze = isinstance(maps, torch.Tensor) and maps.ndim == 3
    if squeeze:
        maps = maps[:, None]
    out, ok = warp_grid(src, dst, rotation).apply(maps, mode, valid, fill)
    return (out[:, 0] if squeeze else out), ok
