"""The frame's channel layout and the tv_tensor types that ``torchvision.transforms.v2`` dispatches on.

:class:`FrameLayout` is the one table of an ``encode_rgbd`` frame's eight channels.
``RGBDFrame`` is the model's input image, in that layout, and ``ObjectCoordinates`` the
per-pixel object-frame coordinate target. Both are ``torch.Tensor`` subclasses: the model and
any tensor code take them as plain tensors. Their transform kernels live in
:mod:`uni6d_tv.transforms`, which registers them on import.
"""

from __future__ import annotations

from typing import Any, Tuple

import torch
from torchvision.tv_tensors import Image, TVTensor

__all__ = ["FrameLayout", "FRAME_LAYOUT", "RGBDFrame", "ObjectCoordinates"]


class FrameLayout:
    """Channel layout of an ``encode_rgbd`` frame, ``[8, H, W]`` float32.

    ====== ======= ===============================================================
    index  name    value
    ====== ======= ===============================================================
    0-2    red..   RGB in [0, 1]
    3      depth   metric depth d (metres), 0 where missing
    4      u       the pixel's original column in the captured image
    5      v       the pixel's original row in the captured image
    6      x       ``(u - cx) d / fx`` with the original K (metres), 0 where missing
    7      y       ``(v - cy) d / fy`` with the original K (metres), 0 where missing
    ====== ======= ===============================================================

    ``(x, y, depth)`` is the pixel's camera point, wherever augmentation moved the pixel.
    Channels 3-7 are *geometry*: they are resampled nearest, never interpolated.
    """

    names: Tuple[str, ...] = ("red", "green", "blue", "depth", "u", "v", "x", "y")
    rgb = slice(0, 3)
    depth = 3
    uv = slice(4, 6)
    xy = slice(6, 8)
    geometry = slice(3, 8)

    @property
    def num_channels(self) -> int:
        return len(self.names)


FRAME_LAYOUT = FrameLayout()


def _tensor_with_channels(
    cls: type, data: Any, channels: int, problem: str, **options: Any
) -> torch.Tensor:
    """``data`` as a ``cls`` tensor, or a ValueError (``problem``, then the shape) unless it is
    ``[..., channels, H, W]``."""
    tensor = cls._to_tensor(data, **options)
    if tensor.ndim < 3 or tensor.shape[-3] != channels:
        raise ValueError(problem.format(shape=tuple(tensor.shape)))
    return tensor.as_subclass(cls)


class RGBDFrame(Image):
    """An ``encode_rgbd`` frame, ``[..., 8, H, W]`` float, with the channels of :class:`FrameLayout`.

    Every channel is a per-pixel *value* measured in the original image: moving a pixel moves
    its values with it, so they keep describing the same 3D point.

    It subclasses ``tv_tensors.Image`` because v2 transforms look for "the image" of a sample
    by that type: to size their random parameters (``query_size``, ``query_chw``) and to leave
    the target's plain tensors (labels, rotations, ...) alone. ``uni6d_tv.transforms`` gives
    it its own kernels and blocks every image kernel it does not override, so no ``Image``
    kernel ever runs on the geometry channels.
    """

    def __new__(
        cls,
        data: Any,
        *,
        dtype: torch.dtype | None = None,
        device: torch.device | str | int | None = None,
        requires_grad: bool | None = None,
    ) -> "RGBDFrame":
        problem = (
            f"an RGBDFrame is [..., {FRAME_LAYOUT.num_channels}, H, W] with channels {FRAME_LAYOUT.names}, "
            "got shape {shape}; build one with uni6d_tv.encode_rgbd"
        )
        return _tensor_with_channels(
            cls, data, FRAME_LAYOUT.num_channels, problem, dtype=dtype, device=device, requires_grad=requires_grad
        )


class ObjectCoordinates(TVTensor):
    """Per-pixel object-frame coordinates ``[..., 3, H, W]`` in metres (zero on background).

    Each pixel holds the ``(a, b, c)`` model-frame point of the object seen there, so that
    ``R @ abc + t`` is that pixel's camera point. It is a label: geometric transforms move it
    with nearest resampling, colour transforms leave it alone.
    """

    def __new__(
        cls,
        data: Any,
        *,
        dtype: torch.dtype | None = None,
        device: torch.device | str | int | None = None,
        requires_grad: bool | None = None,
    ) -> "ObjectCoordinates":
        problem = "ObjectCoordinates are [..., 3, H, W], got shape {shape}"
        return _tensor_with_channels(cls, data, 3, problem, dtype=dtype, device=device, requires_grad=requires_grad)
