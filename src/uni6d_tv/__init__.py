"""uni6d_tv: Uni6D RGB-D 6D object pose estimation as a torchvision detection extension.

The names below load their submodule when first used, so ``import uni6d_tv`` (and ``uni6d
--help``) loads neither torch nor the engine, datasets, metrics or synth. As soon as
torchvision is loaded, the package registers the ``uni6d_*`` builders with
``torchvision.models.get_model`` and the v2 transform kernels of :class:`RGBDFrame` and
:class:`ObjectCoordinates` (see :mod:`uni6d_tv._lazy`).
"""

from typing import TYPE_CHECKING

from . import _lazy

if TYPE_CHECKING:
    from . import datasets, metrics, transforms
    from .engine import TrainConfig, evaluate, fit, load_model
    from .frame import FRAME_LAYOUT, ChannelConfig, FrameLayout, encode_rgbd, frame_points, network_input
    from .models import (
        Uni6D,
        Uni6D_ResNet18_FPN_Weights,
        Uni6D_ResNet50_FPN_Weights,
        Uni6DRoIHeads,
        Uni6DTransform,
        uni6d_resnet18_fpn,
        uni6d_resnet50_fpn,
    )
    from .tv_tensors import ObjectCoordinates, RGBDFrame

__version__ = "0.6.0"

__all__ = [
    "FRAME_LAYOUT",
    "FrameLayout",
    "ChannelConfig",
    "encode_rgbd",
    "frame_points",
    "network_input",
    "RGBDFrame",
    "ObjectCoordinates",
    "Uni6D",
    "Uni6DRoIHeads",
    "Uni6DTransform",
    "Uni6D_ResNet50_FPN_Weights",
    "Uni6D_ResNet18_FPN_Weights",
    "uni6d_resnet50_fpn",
    "uni6d_resnet18_fpn",
    "TrainConfig",
    "fit",
    "evaluate",
    "load_model",
    "datasets",
    "metrics",
    "transforms",
]

_lazy.install(__name__)
_lazy.import_with_torchvision(__name__, (f"{__name__}.models", f"{__name__}.transforms"))
