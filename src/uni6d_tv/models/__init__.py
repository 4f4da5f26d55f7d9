"""Uni6D as torchvision detection models: the model, its builders, heads, losses and transform.

Importing this package registers ``uni6d_resnet50_fpn`` and ``uni6d_resnet18_fpn`` with
``torchvision.models.get_model``.
"""

from .heads import ABCPredictor, RTPredictor
from .options import LOSS_WEIGHT_GROUPS, Uni6DOptions
from .position_conv import PositionCachedConv2d
from .pose_sources import DEFAULT_POSE_SOURCE, pose_output_keys, POSE_SOURCES
from .losses import loss_abc, loss_rt, project_obj_coords_on_boxes
from .roi_heads import Uni6DRoIHeads
from .transform import Uni6DTransform
from .uni6d import Uni6D
from .builders import Uni6D_ResNet18_FPN_Weights, Uni6D_ResNet50_FPN_Weights, uni6d_resnet18_fpn, uni6d_resnet50_fpn

__all__ = [
    "Uni6D",
    "Uni6DOptions",
    "Uni6D_ResNet50_FPN_Weights",
    "Uni6D_ResNet18_FPN_Weights",
    "uni6d_resnet50_fpn",
    "uni6d_resnet18_fpn",
    "Uni6DTransform",
    "Uni6DRoIHeads",
    "RTPredictor",
    "ABCPredictor",
    "PositionCachedConv2d",
    "loss_rt",
    "loss_abc",
    "project_obj_coords_on_boxes",
    "LOSS_WEIGHT_GROUPS",
    "POSE_SOURCES",
    "DEFAULT_POSE_SOURCE",
    "pose_output_keys",
]
