"""UV-safe augmentations for Uni6D samples on ``torchvision.transforms.v2``.

Importing this package registers the v2 kernels of :class:`~uni6d_tv.tv_tensors.RGBDFrame` and
:class:`~uni6d_tv.tv_tensors.ObjectCoordinates` (:mod:`.kernels`), so stock v2 transforms move
a ``(frame, target)`` sample consistently: geometry channels and object coordinates nearest,
RGB with the requested interpolation, colour operations on RGB only. It also provides Uni6D's
own transforms (:mod:`.transforms`), the guard against silent pass-through (:mod:`.compose`)
and the train / eval presets (:mod:`.presets`).
"""

from . import kernels
from .compose import (
    SUPPORTED_TRANSFORMS,
    Uni6DCompose,
    apply_transforms,
    check_instance_counts,
    check_sample,
    check_transform_supported,
    register_supported_transform,
)
from .presets import Uni6DPresetEval, Uni6DPresetTrain
from .transforms import (
    INSTANCE_KEYS,
    RandomBackground,
    RandomCropAroundObjects,
    RandomErasingRGBD,
    SanitizeInstances,
    instance_fields,
    procedural_background,
)

__all__ = [
    "kernels",
    "SUPPORTED_TRANSFORMS",
    "Uni6DCompose",
    "apply_transforms",
    "check_sample",
    "check_instance_counts",
    "check_transform_supported",
    "register_supported_transform",
    "Uni6DPresetTrain",
    "Uni6DPresetEval",
    "INSTANCE_KEYS",
    "RandomBackground",
    "RandomCropAroundObjects",
    "RandomErasingRGBD",
    "SanitizeInstances",
    "instance_fields",
    "procedural_background",
]
