"""Uni6D's own v2 transforms: object-preserving crop, background replacement, erasing, sanitising.

A Uni6D sample is ``(frame, target)``: ``frame`` an :class:`~uni6d_tv.tv_tensors.RGBDFrame`
``[8, H, W]`` and ``target`` a torchvision detection dict (``boxes``, ``labels``, ``masks``)
plus ``obj_coords`` (:class:`~uni6d_tv.tv_tensors.ObjectCoordinates` ``[3, H, W]``),
``rotations`` ``[N, 3, 3]`` and ``translations`` ``[N, 3]`` (metres). These transforms work on
that sample inside any v2 container, like the stock ones.

Convention: pixels move, values never change; poses and intrinsics are never touched.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import torch
from torch import Tensor
from torchvision import tv_tensors
from torchvision.transforms import v2
from torchvision.transforms.v2 import functional as F

from ..frame import FRAME_LAYOUT
from ..tv_tensors import ObjectCoordinates, RGBDFrame

__all__ = [
    "INSTANCE_KEYS",
    "RandomCropAroundObjects",
    "RandomBackground",
    "RandomErasingRGBD",
    "SanitizeInstances",
    "instance_fields",
    "procedural_background",
]

INSTANCE_KEYS: Tuple[str, ...] = ("labels", "rotations", "translations", "area", "iscrowd")
"""Target keys holding one row per instance, kept aligned with ``boxes`` and ``masks``."""

_IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".ppm")


class RandomCropAroundObjects(v2.Transform):
    """Randomly crop the sample with a window that contains every object's box.

    With probability ``p`` each side of the window is drawn uniformly between the image border
    and the union of all boxes, so no object loses a pixel. A sample without boxes is left
    unchanged. Every part of the sample is cropped by the registered kernels.

    Args:
        p (float): probability of cropping.
    """

    def __init__(self, p: float = 0.3) -> None:
        super().__init__()
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"p must be a probability in [0, 1], got {p}")
        self.p = p

    def make_params(self, flat_inputs: List[Any]) -> Dict[str, Any]:
        if torch.rand(1).item() >= self.p:
            return {}
        height, width = v2.query_size(flat_inputs)
        boxes = v2.get_bounding_boxes(flat_inputs)
        if boxes.shape[0] == 0:
            return {}
        xyxy = F.convert_bounding_box_format(
            boxes.as_subclass(Tensor), old_format=boxes.format, new_format=tv_tensors.BoundingBoxFormat.XYXY
        )
        x0 = min(max(math.floor(xyxy[:, 0].min().item()), 0), width)
        y0 = min(max(math.floor(xyxy[:, 1].min().item()), 0), height)
        x1 = max(min(math.ceil(xyxy[:, 2].max().item()), width), x0)
        y1 = max(min(math.ceil(xyxy[:, 3].max().item()), height), y0)
        left = int(torch.randint(0, x0 + 1, ()).item())
        top = int(torch.randint(0, y0 + 1, ()).item())
        right = int(torch.randint(x1, width + 1, ()).item())
        bottom = int(torch.randint(y1, height + 1, ()).item())
        if right - left < 1 or bottom - top < 1:
            return {}
        return dict(top=top, left=left, height=bottom - top, width=right - left)

    def transform(self, inpt: Any, params: Dict[str, Any]) -> Any:
        if not params:
            return inpt
        return self._call_kernel(F.crop, inpt, **params)


def procedural_background(
    height: int, width: int, *, dtype: torch.dtype = torch.float32, device: Optional[torch.device] = None
) -> Tensor:
    """A random background: a smooth colour field blended with a linear gradient and fine noise.

    Uses torch's global random generator, as v2 transforms do.

    Returns:
        Tensor: ``[3, height, width]`` RGB in [0, 1].
    """
    cells = int(torch.randint(2, 9, ()).item())
    coarse = torch.rand(1, 3, cells, cells, dtype=dtype, device=device)
    smooth = torch.nn.functional.interpolate(coarse, size=(height, width), mode="bilinear", align_corners=True)[0]
    angle = torch.rand((), dtype=dtype, device=device) * 2 * math.pi
    rows = torch.linspace(0, 1, height, dtype=dtype, device=device)[:, None]
    cols = torch.linspace(0, 1, width, dtype=dtype, device=device)[None, :]
    ramp = cols * angle.cos() + rows * angle.sin()
    ramp = (ramp - ramp.min()) / (ramp.max() - ramp.min()).clamp_min(1e-6)
    start, end = torch.rand(2, 3, 1, 1, dtype=dtype, device=device)
    gradient = start + (end - start) * ramp
    mix = torch.rand((), dtype=dtype, device=device)
    noise = 0.05 * torch.randn(3, height, width, dtype=dtype, device=device)
    return (mix * smooth + (1 - mix) * gradient + noise).clamp_(0, 1)


BackgroundSource = Union[Tensor, str, Path]


def _background_sources(backgrounds: Union[None, str, Path, Sequence[BackgroundSource]]) -> List[BackgroundSource]:
    if backgrounds is None:
        return []
    if isinstance(backgrounds, (str, Path)):
        folder = Path(backgrounds)
        if not folder.is_dir():
            raise FileNotFoundError(f"background folder {folder} does not exist (expected a folder of images)")
        files = sorted(p for p in folder.rglob("*") if p.suffix.lower() in _IMAGE_SUFFIXES)
        if not files:
            raise FileNotFoundError(f"background folder {folder} holds no {'/'.join(_IMAGE_SUFFIXES)} images")
        return list(files)
    sources: List[BackgroundSource] = []
    for i, source in enumerate(backgrounds):
        if isinstance(source, Tensor):
            if source.ndim != 3 or source.shape[0] != 3 or min(source.shape[-2:]) < 1:
                raise ValueError(f"background {i} must be an RGB image [3, H, W], got shape {tuple(source.shape)}")
            if not (source.dtype == torch.uint8 or source.is_floating_point()):
                raise ValueError(f"background {i} must be uint8 (0-255) or float (0-1), got dtype {source.dtype}")
        elif isinstance(source, (str, Path)):
            if not Path(source).is_file():
                raise FileNotFoundError(f"background image {source} does not exist")
        else:
            raise TypeError(f"background {i} must be a [3, H, W] tensor or an image path, got {type(source).__name__}")
        sources.append(source)
    if not sources:
        raise ValueError("backgrounds is an empty sequence; pass None for procedural backgrounds")
    return sources


def _read_rgb(path: Union[str, Path]) -> Tensor:
    from ..datasets.files import read_image  # imported here: the datasets import the transforms

    return torch.from_numpy(read_image(Path(path), "background image", color=True)).permute(2, 0, 1)


class RandomBackground(v2.Transform):
    """Replace the RGB outside the union of the instance masks by a random background.

    The background is a random crop (with the frame's aspect ratio) of one of ``backgrounds``,
    resized to the frame; without ``backgrounds`` it is :func:`procedural_background` noise
    and gradients. Only RGB changes: depth, u, v, x, y, masks, boxes and object coordinates
    stay, so the projection invariant is untouched. Typical use: synthetic renders, whose
    background is empty.

    Args:
        backgrounds (None, str, Path or sequence): a folder of images, a sequence of
            ``[3, H, W]`` tensors (uint8 0-255 or float 0-1) and/or image paths, or ``None`` for
            procedural backgrounds.
        p (float): probability of replacing the background.

    Raises:
        FileNotFoundError: a folder or image path that does not exist, or a folder without images.
    """

    _transformed_types = (RGBDFrame, tv_tensors.Mask)

    def __init__(self, backgrounds: Union[None, str, Path, Sequence[BackgroundSource]] = None, p: float = 0.5) -> None:
        super().__init__()
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"p must be a probability in [0, 1], got {p}")
        self.p = p
        self.backgrounds = _background_sources(backgrounds)

    def _background(self, height: int, width: int, dtype: torch.dtype, device: torch.device) -> Tensor:
        if not self.backgrounds:
            return procedural_background(height, width, dtype=dtype, device=device)
        source = self.backgrounds[int(torch.randint(len(self.backgrounds), ()).item())]
        image = (source if isinstance(source, Tensor) else _read_rgb(source)).to(device)
        image = image.to(dtype) / 255.0 if image.dtype == torch.uint8 else image.to(dtype)
        src_h, src_w = image.shape[-2:]
        scale = min(src_h / height, src_w / width)
        crop_h, crop_w = max(1, min(src_h, round(height * scale))), max(1, min(src_w, round(width * scale)))
        top = int(torch.randint(src_h - crop_h + 1, ()).item())
        left = int(torch.randint(src_w - crop_w + 1, ()).item())
        return F.resized_crop_image(image, top, left, crop_h, crop_w, [height, width], antialias=True).clamp_(0, 1)

    def make_params(self, flat_inputs: List[Any]) -> Dict[str, Any]:
        if torch.rand(1).item() >= self.p:
            return {}
        frames = [inpt for inpt in flat_inputs if isinstance(inpt, RGBDFrame)]
        masks = [inpt for inpt in flat_inputs if isinstance(inpt, tv_tensors.Mask)]
        if not frames:
            return {}
        if not masks:
            raise ValueError(
                "RandomBackground needs the instance masks (target['masks'] as tv_tensors.Mask) to tell the "
                "objects from the background"
            )
        height, width = v2.query_size(flat_inputs)
        foreground = torch.zeros(height, width, dtype=torch.bool, device=frames[0].device)
        for mask in masks:
            mask = mask.as_subclass(Tensor).bool()
            foreground |= mask.reshape(-1, height, width).any(dim=0)
        background = self._background(height, width, frames[0].dtype, frames[0].device)
        return dict(foreground=foreground, background=background)

    def transform(self, inpt: Any, params: Dict[str, Any]) -> Any:
        if not params or not isinstance(inpt, RGBDFrame):
            return inpt
        out = inpt.as_subclass(Tensor).clone()
        rgb = out[..., FRAME_LAYOUT.rgb, :, :]
        out[..., FRAME_LAYOUT.rgb, :, :] = torch.where(params["foreground"], rgb, params["background"])
        return tv_tensors.wrap(out, like=inpt)


class RandomErasingRGBD(v2.RandomErasing):
    """``v2.RandomErasing`` for Uni6D samples: an erased pixel loses its RGB and its depth.

    RGB in the rectangle becomes ``value`` (one number, 3 numbers or ``"random"``); depth, x and y
    become 0 (missing) while u and v keep their values (see the erase kernel in
    :mod:`uni6d_tv.transforms.kernels`). Masks, boxes and object coordinates are kept on
    purpose, so unlike the stock transform this one does not warn about passing them through.
    Arguments are those of ``v2.RandomErasing``; the default ``p`` is the paper's 0.1.
    """

    def __init__(self, p: float = 0.1, **kwargs: Any) -> None:
        super().__init__(p=p, **kwargs)

    def _call_kernel(self, functional, inpt, *args, **kwargs):
        # skip RandomErasing's "passing through masks/boxes" warning: keeping them is intended here
        return v2.Transform._call_kernel(self, functional, inpt, *args, **kwargs)


def _find_target(sample: Any) -> Mapping:
    if isinstance(sample, Mapping):
        return sample
    if isinstance(sample, (tuple, list)):
        for item in sample:
            if isinstance(item, Mapping):
                return item
    raise ValueError(
        f"expected a sample (frame, target) or a target dict with 'boxes', got {type(sample).__name__}"
    )


def _replace_target(sample: Any, old: Mapping, new: Dict[str, Any]) -> Any:
    if sample is old:
        return new
    return type(sample)(new if item is old else item for item in sample)


def instance_fields(sample: Any) -> Tuple[Tensor, ...]:
    """The per-instance fields of a sample: a ``labels_getter`` for ``v2.SanitizeBoundingBoxes``.

    ``v2.SanitizeBoundingBoxes(labels_getter=instance_fields)`` drops each removed box's row
    from every :data:`INSTANCE_KEYS` field the target holds (labels, rotations, translations,
    area, iscrowd) as well as from the boxes and masks; its default getter keeps only the labels
    in step. :class:`SanitizeInstances` does the same and also drops instances whose mask
    vanished and clears their object coordinates.

    Args:
        sample: ``(frame, target)`` or a target dict.

    Returns:
        tuple[Tensor, ...]: the target's fields of ``INSTANCE_KEYS``, in that order.
    """
    target = _find_target(sample)
    return tuple(target[key] for key in INSTANCE_KEYS if isinstance(target.get(key), Tensor))


class SanitizeInstances(v2.Transform):
    """Drop degenerate instances and keep every per-instance field aligned.

    An instance is dropped when its box is smaller than ``min_size`` / ``min_area`` or leaves
    the image (as ``v2.SanitizeBoundingBoxes`` decides) or when its visible mask has fewer than
    ``min_mask_pixels`` pixels. Its row is removed from ``boxes``, ``masks`` and every key of
    ``instance_keys`` present in the target, and its mask pixels are cleared in ``obj_coords``,
    so the coordinate map never holds a point of an instance the target no longer lists.

    ``v2.SanitizeBoundingBoxes(labels_getter=instance_fields)`` keeps labels, rotations and
    translations aligned too, but it cannot drop instances whose mask vanished nor clear their
    object coordinates.

    Args:
        min_size (float): smallest box side, pixels.
        min_area (float): smallest box area, pixels.
        min_mask_pixels (int): smallest visible mask.
        instance_keys (sequence of str): target keys with one row per instance.
    """

    def __init__(
        self,
        min_size: float = 1.0,
        min_area: float = 1.0,
        min_mask_pixels: int = 1,
        instance_keys: Sequence[str] = INSTANCE_KEYS,
    ) -> None:
        super().__init__()
        self.min_size = min_size
        self.min_area = min_area
        self.min_mask_pixels = min_mask_pixels
        self.instance_keys = tuple(instance_keys)

    def forward(self, *inputs: Any) -> Any:
        sample = inputs if len(inputs) > 1 else inputs[0]
        target = _find_target(sample)
        boxes = target.get("boxes")
        if not isinstance(boxes, tv_tensors.BoundingBoxes):
            raise ValueError(f"target['boxes'] must be tv_tensors.BoundingBoxes, got {type(boxes).__name__}")
        _, valid = F.sanitize_bounding_boxes(boxes, min_size=self.min_size, min_area=self.min_area)
        masks = target.get("masks")
        if masks is not None:
            if masks.shape[0] != boxes.shape[0]:
                raise ValueError(f"target has {boxes.shape[0]} boxes but {masks.shape[0]} masks")
            valid &= masks.as_subclass(Tensor).flatten(1).count_nonzero(dim=1) >= self.min_mask_pixels
        if bool(valid.all()):
            return sample

        new = dict(target)
        new["boxes"] = tv_tensors.wrap(boxes.as_subclass(Tensor)[valid], like=boxes)
        if masks is not None:
            new["masks"] = tv_tensors.wrap(masks.as_subclass(Tensor)[valid], like=masks)
            coords = target.get("obj_coords")
            if isinstance(coords, ObjectCoordinates):
                dropped = masks.as_subclass(Tensor)[~valid].bool().any(dim=0)
                plain = coords.as_subclass(Tensor)
                new["obj_coords"] = tv_tensors.wrap(plain.masked_fill(dropped, 0), like=coords)
        for key in self.instance_keys:
            if key in target:
                value = target[key]
                if not isinstance(value, Tensor) or value.ndim == 0 or value.shape[0] != boxes.shape[0]:
                    raise ValueError(
                        f"target[{key!r}] must have one row per box ({boxes.shape[0]}), got "
                        f"{tuple(value.shape) if isinstance(value, Tensor) else type(value).__name__}"
                    )
                new[key] = value[valid]
        return _replace_target(sample, target, new)
