"""Datasets: BOP, YCB-Video, object models and depth hole filling.

Every loader returns ``(frame, target)`` samples: ``frame`` an ``encode_rgbd``
:class:`~uni6d_tv.RGBDFrame`, ``target`` torchvision's detection target plus ``rotations``,
``translations`` (metres) and an ``obj_coords`` map (see :mod:`uni6d_tv.datasets.targets`).
"""

from .bop import BOPDataset, read_bop_test_targets
from .classes import DatasetClasses
from .depth_fill import DepthHoleFilling, fill_depth_holes
from .object_coords import ObjectCoordinateRenderer
from .object_models import (
    BOP_YCBV_SYMMETRIC_IDS,
    YCBV_CLASSES,
    YCBV_SYMMETRIC_IDS,
    ObjectModel,
    ObjectModelSet,
    load_bop_models,
    load_mesh,
    load_ycbv_models,
    point_set_diameter,
    read_models_info,
    sample_surface_points,
)
from .targets import build_target, check_depth_units
from .ycbv import YCBVideoDataset

__all__ = [
    "BOPDataset",
    "read_bop_test_targets",
    "YCBVideoDataset",
    "DatasetClasses",
    "ObjectModel",
    "ObjectModelSet",
    "load_bop_models",
    "load_ycbv_models",
    "read_models_info",
    "load_mesh",
    "point_set_diameter",
    "sample_surface_points",
    "YCBV_CLASSES",
    "YCBV_SYMMETRIC_IDS",
    "BOP_YCBV_SYMMETRIC_IDS",
    "ObjectCoordinateRenderer",
    "build_target",
    "check_depth_units",
    "fill_depth_holes",
    "DepthHoleFilling",
]
