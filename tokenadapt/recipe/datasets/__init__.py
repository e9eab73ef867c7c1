"""Readers for datasets as their owners ship them, registered by name: ``load_dataset("kitti360", root, ...)``.

=============  ===================================================================  =========================
name           what                                                                  items
=============  ===================================================================  =========================
``scannetpp``  ScanNet++ DSLR fisheye images, COLMAP camera, rendered depth (mm)     evaluation (as DepthDataset)
``kitti360``   KITTI-360 fisheye ``image_02``/``image_03``, MEI camera, Velodyne GT  evaluation (as DepthDataset)
``perspective`` a folder of perspective images with a COLMAP / JSON camera or a FOV  training images
=============  ===================================================================  =========================

Evaluation readers yield the items of :class:`~tokenadapt.recipe.data.DepthDataset` (``image``,
``depth`` in metres with 0 = none, ``mask``, ``stem``) and carry ``meta``
(:class:`~tokenadapt.recipe.data.DatasetMeta`, with the camera) and ``camera``, so
:func:`tokenadapt.recipe.evaluate` scores them as it scores an evaluation folder.
:func:`dataset_options` lists each reader's options (name, type, default, help) for a command line.
"""

from tokenadapt.recipe.datasets import kitti360, perspective, scannetpp  # noqa: F401  (the readers register on import)
from tokenadapt.recipe.datasets.registry import (
    DatasetOption,
    dataset_names,
    dataset_options,
    load_dataset,
    register_dataset,
)

__all__ = ["DatasetOption", "dataset_names", "dataset_options", "load_dataset", "register_dataset"]
