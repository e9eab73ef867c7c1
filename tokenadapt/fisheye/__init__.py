"""Fisheye geometry: camera models, the perspective <-> fisheye warps, depth conventions, random cameras.

Pixel convention (OpenCV): pixel ``(u, v)`` has its centre at coordinate ``(u, v)``; an image of width
``W`` spans ``[-0.5, W - 0.5]``. Camera frame: ``x`` right, ``y`` down, ``z`` forward.
"""

from tokenadapt.fisheye.brown_conrady import BrownConrady
from tokenadapt.fisheye.camera import Camera, pixel_grid
from tokenadapt.fisheye.camera_io import read_camera, read_colmap_cameras, write_camera
from tokenadapt.fisheye.depth import depth_to_disparity, disparity_to_depth, raydist_to_zdepth, zdepth_to_raydist
from tokenadapt.fisheye.kannala_brandt import KannalaBrandt, turning_angle
from tokenadapt.fisheye.pinhole import Pinhole
from tokenadapt.fisheye.radial import pixel_rays
from tokenadapt.fisheye.sampling import sample_fisheye_cameras
from tokenadapt.fisheye.unified import UnifiedCamera
from tokenadapt.fisheye.warp import WarpGrid, fisheye_to_perspective, perspective_to_fisheye, warp_grid

__all__ = [
    "BrownConrady",
    "Camera",
    "KannalaBrandt",
    "Pinhole",
    "UnifiedCamera",
    "WarpGrid",
    "depth_to_disparity",
    "disparity_to_depth",
    "fisheye_to_perspective",
    "perspective_to_fisheye",
    "pixel_grid",
    "pixel_rays",
    "raydist_to_zdepth",
    "read_camera",
    "read_colmap_cameras",
    "sample_fisheye_cameras",
    "turning_angle",
    "warp_grid",
    "write_camera",
    "zdepth_to_raydist",
]
