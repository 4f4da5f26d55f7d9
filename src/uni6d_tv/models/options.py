"""What Uni6D adds to Mask R-CNN's arguments, checked in one place: :class:`Uni6DOptions`.

:class:`~uni6d_tv.models.Uni6D` takes these options as keywords next to ``MaskRCNN``'s and
builds one ``Uni6DOptions`` from them before it allocates a head, so a wrong type or an
out-of-range value is refused with a message that names the option and what was expected.
"""

import math
import numbers
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Dict, Optional, Tuple, Union

import numpy as np
from torch import Tensor

from ..frame import ChannelConfig
from .heads import rotation_size
from .pose_sources import POSE_SOURCES

__all__ = [
    "Uni6DOptions", "LOSS_WEIGHT_GROUPS", "as_channel_config", "check_loss_weights", "check_pose_source",
    "check_abc_rois_per_image",
]

# the loss-weight names of Uni6D.set_loss_weights and the torchvision / Uni6D losses each scales
LOSS_WEIGHT_GROUPS = {
    "rt": ("loss_rt",),
    "abc": ("loss_abc",),
    "mask": ("loss_mask",),
    "box": ("loss_classifier", "loss_box_reg"),
    "rpn": ("loss_objectness", "loss_rpn_box_reg"),
}

# upper bounds that refuse a size before it allocates an absurd head, not tuning limits
MAX_WIDTH = 16_384  # representation_size
MAX_CONV_WIDTH = 4_096  # each of mask_head_layers
MAX_CONV_LAYERS = 16
MAX_COUNT = 100_000  # num_model_points, abc_rois_per_image


def as_channel_config(channels: Union[ChannelConfig, str, None]) -> ChannelConfig:
    """``channels`` as a :class:`~uni6d_tv.ChannelConfig`: None is the default (every channel),
    a string a spec such as ``"rgbd+uv+pe"``."""
    if channels is None:
        return ChannelConfig()
    if isinstance(channels, str):
        return ChannelConfig.parse(channels)
    if isinstance(channels, ChannelConfig):
        return channels
    raise TypeError(
        f"channels must be a ChannelConfig or a spec string like 'rgbd+uv+pe', got {type(channels).__name__}"
    )


def check_loss_weights(weights: Mapping) -> Dict[str, float]:
    """``weights`` as floats, keyed by names of :data:`LOSS_WEIGHT_GROUPS`.

    Raises:
        ValueError: an unknown name, or a weight that is negative or not finite.
    """
    unknown = sorted(set(weights) - set(LOSS_WEIGHT_GROUPS))
    if unknown:
        raise ValueError(f"unknown loss weights {unknown}; expected any of {list(LOSS_WEIGHT_GROUPS)}")
    checked = {}
    for name, value in weights.items():
        value = float(value)
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"loss weight {name}={value} must be finite and non-negative")
        checked[name] = value
    return checked


def check_pose_source(value: Optional[str]) -> Optional[str]:
    """``value`` if it is None (the default source) or one of :data:`POSE_SOURCES`, else a ValueError."""
    if value is not None and value not in POSE_SOURCES:
        raise ValueError(f"pose_source must be one of {list(POSE_SOURCES)}, got {value!r}")
    return value


def check_abc_rois_per_image(value: Optional[int]) -> Optional[int]:
    """``value`` if it is None (every positive RoI) or an int in ``[1, MAX_COUNT]``, else a ValueError."""
    if value is not None and not (_is_int(value) and 1 <= value <= MAX_COUNT):
        raise ValueError(
            f"abc_rois_per_image={value!r} is out of range: expected None (all positive RoIs) or an int in "
            f"[1, {MAX_COUNT}]"
        )
    return value


def _is_int(value: Any) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _count(name: str, value: Any, high: int, meaning: str) -> int:
    if not _is_int(value):
        raise TypeError(f"{name}={value!r} must be an int ({meaning})")
    if not 1 <= value <= high:
        raise ValueError(f"{name}={value!r} is out of range: expected an int in [1, {high}] ({meaning})")
    return int(value)


def _widths(name: str, value: Any) -> Tuple[int, ...]:
    expected = f"a non-empty list of up to {MAX_CONV_LAYERS} ints in [1, {MAX_CONV_WIDTH}] (convolution widths)"
    if not isinstance(value, Sequence) or isinstance(value, str) or not all(_is_int(w) for w in value):
        raise TypeError(f"{name}={value!r} must be {expected}")
    if not 1 <= len(value) <= MAX_CONV_LAYERS or not all(1 <= w <= MAX_CONV_WIDTH for w in value):
        raise ValueError(f"{name}={value!r} is out of range: expected {expected}")
    return tuple(int(w) for w in value)


@dataclass(frozen=True, eq=False)
class Uni6DOptions:
    """Uni6D's own options, each checked at construction (see :class:`~uni6d_tv.models.Uni6D`
    for what each one does).

    Args:
        channels (ChannelConfig or str, optional): the network input; None is every channel.
            Stored as a ``ChannelConfig``.
        object_points (Tensor, ndarray, list or dict, optional): model points per class, as
            :func:`~uni6d_tv.models.object_points.object_points_table` takes them (resampled
            there, once the class count is known).
        symmetric_classes (iterable of int): class ids whose ``loss_rt`` is ADD-S. Stored as a tuple.
        num_model_points (int): model points per class, in ``[1, MAX_COUNT]``.
        loss_weights (dict[str, float], optional): initial loss weights, keys of
            :data:`LOSS_WEIGHT_GROUPS`, finite and non-negative. Stored as a dict of floats.
        return_obj_coords (bool): run the abc head at inference.
        pose_source (str, optional): None or one of :data:`~uni6d_tv.models.POSE_SOURCES`.
        return_pose_candidates (bool): return every pose source's candidate.
        rt_input_geometry (bool): the RT head reads the input's geometry channels.
        abc_input_colour (bool): the abc head reads the input's RGB channels.
        rotation_representation (str): one of :data:`~uni6d_tv.models.heads.ROTATION_REPRESENTATIONS`.
        abc_rois_per_image (int, optional): None (every positive RoI) or in ``[1, MAX_COUNT]``.
        representation_size (int): the default box and RT heads' width, in ``[1, MAX_WIDTH]``.
        mask_head_layers (sequence of int): the default mask and abc heads' convolution widths,
            1 to ``MAX_CONV_LAYERS`` of them, each in ``[1, MAX_CONV_WIDTH]``. Stored as a tuple.

    Raises:
        TypeError: an option of the wrong type.
        ValueError: an option out of its range.
    """

    channels: Union[ChannelConfig, str, None] = None
    object_points: Any = field(default=None, repr=False)
    symmetric_classes: Tuple[int, ...] = ()
    num_model_points: int = 500
    loss_weights: Optional[Mapping] = None
    return_obj_coords: bool = False
    pose_source: Optional[str] = None
    return_pose_candidates: bool = False
    rt_input_geometry: bool = True
    abc_input_colour: bool = False
    rotation_representation: str = "quaternion"
    abc_rois_per_image: Optional[int] = 32
    representation_size: int = 1024
    mask_head_layers: Tuple[int, ...] = (256, 256, 256, 256)

    def __post_init__(self) -> None:
        def store(name: str, value: Any) -> None:
            object.__setattr__(self, name, value)

        store("channels", as_channel_config(self.channels))
        points = self.object_points
        if points is not None and not isinstance(points, (Tensor, np.ndarray, Mapping, Sequence)):
            raise TypeError(f"object_points must be a tensor, a list or a dict, got {type(points).__name__}")
        try:
            symmetric = tuple(self.symmetric_classes)
        except TypeError as exc:
            raise TypeError(f"symmetric_classes must be an iterable of class ids, got {self.symmetric_classes!r}") from exc
        if not all(_is_int(c) or (isinstance(c, Tensor) and c.numel() == 1) for c in symmetric):
            raise TypeError(f"symmetric_classes must be int class ids, got {list(symmetric)}")
        store("symmetric_classes", tuple(int(c) for c in symmetric))
        store("num_model_points", _count("num_model_points", self.num_model_points, MAX_COUNT, "points per class"))
        store("loss_weights", check_loss_weights(dict(self.loss_weights or {})))
        for name in ("return_obj_coords", "return_pose_candidates", "rt_input_geometry", "abc_input_colour"):
            value = getattr(self, name)
            if not isinstance(value, (bool, np.bool_)):
                raise TypeError(f"{name}={value!r} must be True or False")
            store(name, bool(value))
        check_pose_source(self.pose_source)
        rotation_size(self.rotation_representation)
        check_abc_rois_per_image(self.abc_rois_per_image)
        store("representation_size", _count("representation_size", self.representation_size, MAX_WIDTH, "FC width"))
        store("mask_head_layers", _widths("mask_head_layers", self.mask_head_layers))
