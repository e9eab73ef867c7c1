"""The synthetic world and the sandbox depth model.

No machine of this project can download a depth model or a fisheye dataset, so claims that
calibration tokens help are measured here: procedural scene families (rooms, streets, corridors, terrain, ...), ray-cast through any
camera of ``tokenadapt.fisheye`` (true fisheye renders, never warps of perspective images), and a
small DPT trained on pinhole renders only. Importing it registers nothing: the sandbox model
tells the core where its blocks are (``calibration_token_blocks``). The experiment harness and
the sandbox trainer are the lab's (``tokenadapt_lab``), not the library's.

>>> from tokenadapt.fisheye import KannalaBrandt
>>> out = render_camera(sample_scene("street", seed=0), KannalaBrandt.equidistant(190.0, 32, 32))
>>> out.rgb.shape, out.valid.dtype
(torch.Size([3, 32, 32]), torch.bool)
"""

from tokenadapt.synthetic.dataset import DEFAULT_FAMILIES, SyntheticDepthDataset, families_except, random_pinhole
from tokenadapt.synthetic.primitives import SceneBuilder
from tokenadapt.synthetic.raycast import RenderOutput, camera_rays, render, render_camera
from tokenadapt.synthetic.sandbox import (
    SandboxConfig,
    SandboxDepthModel,
    default_weights_path,
    load_sandbox_model,
    sandbox_metadata,
    save_sandbox_model,
)
from tokenadapt.synthetic.scenes import (
    FAMILIES,
    Scene,
    camera_pose,
    family_names,
    register_family,
    sample_room,
    sample_scene,
    sample_street,
)
from tokenadapt.synthetic.textures import NOISE, PHOTOS, PROCEDURAL, TEXTURES, texture_bank

__all__ = [
    "DEFAULT_FAMILIES",
    "FAMILIES",
    "NOISE",
    "PHOTOS",
    "PROCEDURAL",
    "TEXTURES",
    "RenderOutput",
    "SandboxConfig",
    "SandboxDepthModel",
    "Scene",
    "SceneBuilder",
    "SyntheticDepthDataset",
    "camera_pose",
    "camera_rays",
    "default_weights_path",
    "families_except",
    "family_names",
    "load_sandbox_model",
    "random_pinhole",
    "register_family",
    "render",
    "render_camera",
    "sample_room",
    "sample_scene",
    "sample_street",
    "sandbox_metadata",
    "save_sandbox_model",
    "texture_bank",
]
