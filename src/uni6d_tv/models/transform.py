"""Uni6D's input transform: frame -> network channels, normalisation, resizing, batching.

Convention: images are ``encode_rgbd`` frames (:class:`~uni6d_tv.tv_tensors.FrameLayout`); targets follow
torchvision plus ``rotations`` / ``translations`` (object to camera, metres), which resizing
leaves alone, and ``obj_coords``, a per-pixel map resized with the image.
"""

from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import torch
from torch import Tensor
from torchvision import _is_tracing
from torchvision.models.detection.transform import GeneralizedRCNNTransform

from ..frame import FRAME_LAYOUT, ChannelConfig, network_input
from .module_subclass import module_as_subclass

__all__ = ["Uni6DTransform", "nearest_indices", "resize_nearest"]


def nearest_indices(input_size: Union[int, Tensor], output_size: Union[int, Tensor]) -> Tensor:
    """The source index of each output index of a nearest resize along one axis.

    ``floor(i * (input_size / output_size))`` in float32, clamped to ``input_size - 1``: the
    formula of ``F.interpolate(mode="nearest")`` given a size, so a gather at these indices
    picks exactly the pixels that eager ``interpolate`` picks. ONNX's ``Resize`` derives its
    source coordinates from the reciprocal scale instead, which rounds to another pixel at
    some inexact scales; a traced gather takes the indices it is given.

    Args:
        input_size (int or Tensor): the axis length before resizing (a 0-d tensor while tracing).
        output_size (int or Tensor): the axis length after resizing.

    Returns:
        Tensor: ``[output_size]`` int64 indices into ``[0, input_size)``.
    """
    # while tracing, shape entries are 0-d tensors that the graph computes; as_tensor would freeze them
    input_size, output_size = (n if isinstance(n, Tensor) else torch.tensor(n) for n in (input_size, output_size))
    scale = input_size.to(torch.float32) / output_size.to(torch.float32)
    positions = torch.arange(output_size, dtype=torch.float32) * scale
    return torch.min(positions.floor().to(torch.int64), input_size - 1)


def resize_nearest(values: Tensor, size: Sequence[Union[int, Tensor]]) -> Tensor:
    """Nearest resize of ``[C, H, W]`` values to ``size`` ``(H', W')`` by an integer gather.

    Eager, it equals ``F.interpolate(values[None], size=size, mode="nearest")[0]`` bit for bit;
    traced or exported to ONNX, it picks the same source pixels at every size (see
    :func:`nearest_indices`).

    Args:
        values (Tensor): ``[C, H, W]``.
        size (sequence of int or Tensor): the output ``(H', W')``.

    Returns:
        Tensor: ``[C, H', W']``, each pixel a copy of one source pixel.
    """
    if values.ndim != 3:
        raise ValueError(f"resize_nearest expects [C, H, W] values, got {list(values.shape)}")
    rows = nearest_indices(values.shape[-2], size[0]).to(values.device)
    columns = nearest_indices(values.shape[-1], size[1]).to(values.device)
    return values.index_select(-2, rows).index_select(-1, columns)


class Uni6DTransform(GeneralizedRCNNTransform):
    """torchvision's detection transform for ``encode_rgbd`` frames.

    For each ``[8, H, W]`` frame (:class:`~uni6d_tv.tv_tensors.FrameLayout`) it derives the
    network input of ``channels`` (:func:`uni6d_tv.network_input`, on the frame's device, so PE
    and normals cost GPU time when the model runs there), normalises every channel with ``channels.image_mean`` /
    ``image_std``, and resizes as torchvision does (``min_size`` / ``max_size``, a random
    ``min_size`` per image in training when several are given). RGB is resized bilinear; every
    other channel (depth, UV, XY, PE, normals) nearest, so a pixel's values still describe one
    3D point. The derived channels are computed before resizing, at the captured resolution,
    so upsampling never makes neighbouring pixels identical when the normals are taken.

    Targets: boxes and masks are resized as torchvision does; ``obj_coords`` ``[3, H, W]`` is
    resized nearest exactly like the masks (the same source pixel for both), and
    ``rotations`` / ``translations`` are untouched. Batching and ``postprocess`` are
    torchvision's.

    Args:
        min_size (int or tuple[int, ...]): torchvision's ``min_size``.
        max_size (int): torchvision's ``max_size``.
        channels (ChannelConfig): the network input channels and their normalisation.
        size_divisible (int): batch padding multiple.
        fixed_size (tuple[int, int], optional): torchvision's ``fixed_size`` ``(W, H)``.
        **kwargs: passed to ``GeneralizedRCNNTransform``.
    """

    def __init__(
        self,
        min_size: Union[int, Sequence[int]],
        max_size: int,
        channels: ChannelConfig,
        size_divisible: int = 32,
        fixed_size: Optional[Tuple[int, int]] = None,
        **kwargs: Any,
    ):
        mean, std = list(channels.image_mean), list(channels.image_std)
        super().__init__(min_size, max_size, mean, std, size_divisible, fixed_size, **kwargs)
        self.channels = channels

    @classmethod
    def extend(cls, transform: GeneralizedRCNNTransform, channels: ChannelConfig) -> "Uni6DTransform":
        """torchvision's detection ``transform`` (its sizes and settings, not copies) made to
        take frames and derive the network input of ``channels``, normalised with their
        statistics; ``transform`` is not to be used after.

        Args:
            transform (GeneralizedRCNNTransform): e.g. the one ``MaskRCNN`` builds.
            channels (ChannelConfig): the network input channels and their normalisation.
        """
        extended = module_as_subclass(transform, cls)
        extended.image_mean, extended.image_std = list(channels.image_mean), list(channels.image_std)
        extended.channels = channels
        return extended

    def normalize(self, image: Tensor) -> Tensor:
        """Derive and normalise the network input of one frame.

        The frame is trusted: :meth:`Uni6D.check_inputs <uni6d_tv.models.Uni6D.check_inputs>`
        checked it at the model's entry.

        Args:
            image (Tensor): ``[8, H, W]`` float frame (:class:`~uni6d_tv.tv_tensors.FrameLayout`).

        Returns:
            Tensor: ``[channels.num_channels, H, W]``.
        """
        return network_input(image, self.channels, normalized=True)

    def resize(
        self, image: Tensor, target: Optional[Dict[str, Tensor]] = None
    ) -> Tuple[Tensor, Optional[Dict[str, Tensor]]]:
        """Resize one normalised network input and its target.

        Args:
            image (Tensor): ``[C, H, W]`` normalised network input.
            target (dict[str, Tensor], optional): its target (a copy, updated in place).

        Returns:
            tuple[Tensor, dict[str, Tensor] or None]: the resized input and target.
        """
        if not _is_tracing():
            self.check_resizable(image.shape[-2:])
        if target is not None and "obj_coords" in target:
            coords = target["obj_coords"]
            if (
                coords.ndim != 3
                or coords.shape[0] != 3
                or coords.shape[-2:] != image.shape[-2:]
                or not coords.is_floating_point()
            ):
                raise ValueError(
                    f"target obj_coords must be a float [3, H, W] map with the image's H, W = "
                    f"{list(image.shape[-2:])}, got {coords.dtype} {list(coords.shape)}"
                )
        # torchvision picks the size, resizes RGB bilinear and resizes boxes and masks; the
        # network input starts with the frame's RGB channels, every later one is a geometric value
        rgb, target = super().resize(image[FRAME_LAYOUT.rgb], target)
        size = rgb.shape[-2:]
        # the shortcut is for eager mode only: a trace would freeze the comparison of its
        # example's sizes. At scale 1 bilinear resampling samples each pixel at its own centre,
        # so rgb is image[:3] and the whole input is returned as it is
        if not _is_tracing() and size == image.shape[-2:]:
            return image, target
        values = resize_nearest(image[FRAME_LAYOUT.rgb.stop :], size)
        if target is not None and "obj_coords" in target:
            # the same nearest sampling as torchvision's masks, so each coordinate stays on its mask
            target["obj_coords"] = resize_nearest(target["obj_coords"], size)
        return torch.cat((rgb, values)), target

    def check_resizable(self, size: Sequence[int]) -> None:
        """Refuse a frame ``(H, W)`` that torchvision's resize would shrink to no pixel a side.

        The resize scales by ``min(min_size / shorter side, max_size / longer side)``; a frame
        much longer than it is wide (e.g. 2x2000 under ``max_size`` 128) loses its shorter side.

        Raises:
            ValueError: naming the frame's size, the side it would get and the sizes allowed.
        """
        if self.fixed_size is not None:
            return
        short, long = float(min(size)), float(max(size))
        scale = min(float(min(self.min_size)) / short, float(self.max_size) / long)
        if int(short * scale) < 1:
            raise ValueError(
                f"a frame of {size[0]}x{size[1]} pixels (H x W) would be resized to {short * scale:.3g} pixels across "
                f"(scale {scale:.3g}, max_size {self.max_size}): its shorter side must be at least "
                f"{long / self.max_size:.4g} pixels, 1 / max_size of its longer side"
            )

    def batch_images(self, images: List[Tensor], size_divisible: int = 32) -> Tensor:
        """torchvision's zero-padded batch; one image whose sides are multiples of ``size_divisible``
        is batched as a view of itself, without the copy into a zero-filled tensor."""
        height, width = images[0].shape[-2:]
        if len(images) == 1 and height % size_divisible == 0 and width % size_divisible == 0 and not _is_tracing():
            return images[0][None]
        return super().batch_images(images, size_divisible)

    def __repr__(self) -> str:
        indent = "\n    "
        return (
            f"{self.__class__.__name__}("
            f"{indent}NetworkInput({self.channels.describe()})"
            f"{indent}Normalize(mean={list(self.image_mean)}, std={list(self.image_std)})"
            f"{indent}Resize(min_size={self.min_size}, max_size={self.max_size}, "
            "rgb='bilinear', other channels='nearest')"
            "\n)"
        )
