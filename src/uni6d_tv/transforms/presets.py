"""Train and eval presets, as torchvision's detection references build ``DetectionPresetTrain/Eval``.

Both are callables ``preset(frame, target)`` built from a :class:`Uni6DCompose`, so every
member is a supported transform and every sample is type-checked.

*Composing with the model's resize.* Like torchvision's detection models, the Uni6D model
resizes each image itself (``min_size`` / ``max_size``); that resize must resample the
geometry channels nearest, as these kernels do. Either keep the preset's multi-scale resize
and let the model's resize act after it, or pass ``scales=None`` here and let the model draw
the scale (torchvision-style ``min_size=(320, 400, 480, 600, 720), max_size=900``).
"""

from __future__ import annotations

import numbers
from collections.abc import Mapping
from pathlib import Path
from typing import Any, List, Optional, Sequence, Tuple, Union

from torch import nn
from torchvision.transforms import v2

from ..tv_tensors import RGBDFrame
from .compose import Uni6DCompose
from .transforms import (
    BackgroundSource,
    RandomBackground,
    RandomCropAroundObjects,
    RandomErasingRGBD,
    SanitizeInstances,
)

__all__ = ["Uni6DPresetTrain", "Uni6DPresetEval"]


class Uni6DPresetTrain:
    """The paper's training augmentations for ``(frame, target)`` samples.

    In order: background replacement (optional), a random crop that keeps every object
    (``crop_p``), multi-scale resize of the shorter side to one of ``scales`` capped at
    ``max_size``, horizontal / vertical flips, colour jitter, random erasing (``erase_p``), and
    :class:`SanitizeInstances`.

    Flips are off by default because the paper's recipe lists none. They are safe for the
    labels (each pixel keeps its own camera point, and normals are camera-facing), but a
    flipped image shows the mirror image of an object, which a pose network for chiral
    objects should not learn from unless the task has mirror symmetry.

    Args:
        scales (sequence of int, optional): shorter-side sizes drawn uniformly; ``None`` leaves
            the size to the model.
        max_size (int): longer-side cap of the multi-scale resize, > 0.
        crop_p (float): probability of the object-preserving crop. Every probability here
            must lie in [0, 1].
        erase_p (float): probability of random erasing.
        hflip_p (float): probability of a horizontal flip.
        vflip_p (float): probability of a vertical flip.
        color_jitter (tuple of 4 floats, optional): brightness, contrast, saturation, hue of
            ``v2.ColorJitter`` (FFB6D's values by default); ``None`` disables it.
        backgrounds (None, str, Path or sequence): images for background replacement, see
            :class:`RandomBackground`; ``None`` means procedural backgrounds.
        background_p (float, optional): probability of background replacement; by default 0.5
            when ``backgrounds`` is given and 0 (off) otherwise.
    """

    def __init__(
        self,
        *,
        scales: Optional[Sequence[int]] = (320, 400, 480, 600, 720),
        max_size: int = 900,
        crop_p: float = 0.3,
        erase_p: float = 0.1,
        hflip_p: float = 0.0,
        vflip_p: float = 0.0,
        color_jitter: Optional[Tuple[float, float, float, float]] = (0.2, 0.2, 0.2, 0.05),
        backgrounds: Union[None, str, Path, Sequence[BackgroundSource]] = None,
        background_p: Optional[float] = None,
    ) -> None:
        if background_p is None:
            background_p = 0.5 if backgrounds is not None else 0.0
        probabilities = dict(
            crop_p=crop_p, erase_p=erase_p, hflip_p=hflip_p, vflip_p=vflip_p, background_p=background_p
        )
        for name, p in probabilities.items():
            if isinstance(p, bool) or not isinstance(p, numbers.Real):
                raise TypeError(f"{name} must be a probability in [0, 1], got {type(p).__name__} {p!r}")
            if not 0.0 <= p <= 1.0:  # also False for NaN
                raise ValueError(f"{name} must be a probability in [0, 1], got {p}")
        if isinstance(max_size, bool) or not isinstance(max_size, numbers.Integral) or max_size <= 0:
            raise ValueError(f"max_size must be a positive int (pixels of the longer side), got {max_size!r}")
        transforms: List[nn.Module] = []
        if background_p > 0:
            transforms.append(RandomBackground(backgrounds, p=background_p))
        if crop_p > 0:
            transforms.append(RandomCropAroundObjects(p=crop_p))
        if scales is not None:
            if not scales or any(int(s) <= 0 for s in scales):
                raise ValueError(f"scales must be positive shorter-side sizes, got {scales}")
            transforms.append(v2.RandomShortestSize([int(s) for s in scales], max_size=max_size))
        if hflip_p > 0:
            transforms.append(v2.RandomHorizontalFlip(p=hflip_p))
        if vflip_p > 0:
            transforms.append(v2.RandomVerticalFlip(p=vflip_p))
        if color_jitter is not None:
            if len(color_jitter) != 4:
                raise ValueError(
                    f"color_jitter must be (brightness, contrast, saturation, hue), got {color_jitter}"
                )
            transforms.append(v2.ColorJitter(*color_jitter))
        if erase_p > 0:
            transforms.append(RandomErasingRGBD(p=erase_p))
        transforms.append(SanitizeInstances())
        self.transforms = Uni6DCompose(transforms)

    def __call__(self, frame: RGBDFrame, target: Mapping) -> Any:
        return self.transforms(frame, target)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.transforms!r})"


class Uni6DPresetEval:
    """Evaluation preset: checks the sample and leaves it as it is.

    The model resizes and normalises by itself, and K travels inside the frame, so evaluation
    needs no transform beyond the type checks of :func:`check_sample`.
    """

    def __init__(self) -> None:
        self.transforms = Uni6DCompose([v2.Identity()])

    def __call__(self, frame: RGBDFrame, target: Optional[Mapping] = None) -> Any:
        return self.transforms(frame, target)

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"
