"""The guard against silent pass-through: supported transforms and the container that checks them.

torchvision passes any input that a transform has no kernel for through unchanged, without a
word. For a Uni6D sample that would leave the frame, the masks or the object coordinates
behind while the rest moves. :data:`SUPPORTED_TRANSFORMS` lists the transform classes whose
every functional has an RGBDFrame and ObjectCoordinates kernel (each is tested to move the
whole sample consistently); :class:`Uni6DCompose` refuses anything else, and checks each
sample's types before it is transformed.
"""

from __future__ import annotations

import traceback
from collections.abc import Mapping
from typing import Any, Callable, Optional, Sequence, Set, Tuple, Type

from torch import Tensor
from torch import nn
from torchvision import tv_tensors
from torchvision.transforms import v2

from ..tv_tensors import ObjectCoordinates, RGBDFrame
from . import transforms as uni6d_transforms
from .transforms import INSTANCE_KEYS, instance_fields

__all__ = [
    "SUPPORTED_TRANSFORMS",
    "register_supported_transform",
    "check_transform_supported",
    "check_sample",
    "check_instance_counts",
    "apply_transforms",
    "Uni6DCompose",
]

SUPPORTED_TRANSFORMS: Set[Type[nn.Module]] = {
    # geometric
    v2.Resize,
    v2.RandomResize,
    v2.RandomShortestSize,
    v2.ScaleJitter,
    v2.RandomResizedCrop,
    v2.RandomCrop,
    v2.CenterCrop,
    v2.Pad,
    v2.RandomZoomOut,
    v2.RandomIoUCrop,
    v2.RandomHorizontalFlip,
    v2.RandomVerticalFlip,
    v2.RandomAffine,
    v2.RandomRotation,
    v2.RandomPerspective,
    v2.ElasticTransform,
    # erase
    v2.RandomErasing,
    # colour (RGB only)
    v2.ColorJitter,
    v2.RandomPhotometricDistort,
    v2.Grayscale,
    v2.RandomGrayscale,
    v2.RandomChannelPermutation,
    v2.GaussianBlur,
    v2.GaussianNoise,
    v2.RandomAdjustSharpness,
    v2.RandomAutocontrast,
    v2.RandomEqualize,
    v2.RandomInvert,
    v2.RandomPosterize,
    v2.RandomSolarize,
    # meta
    v2.ClampBoundingBoxes,
    v2.ToDtype,
    v2.Identity,
    # Uni6D
    uni6d_transforms.RandomCropAroundObjects,
    uni6d_transforms.RandomBackground,
    uni6d_transforms.RandomErasingRGBD,
    uni6d_transforms.SanitizeInstances,
}
"""Transform classes known to move a whole Uni6D sample consistently (matched by exact type)."""

_CONTAINERS = (v2.Compose, v2.RandomApply, v2.RandomChoice, v2.RandomOrder)

_HINTS = {
    v2.SanitizeBoundingBoxes: "give it labels_getter=uni6d_tv.transforms.instance_fields, which keeps rotations "
    "and translations in step, or use uni6d_tv.transforms.SanitizeInstances, which also clears obj_coords",
    v2.Normalize: "the model normalises its derived channels itself (ChannelConfig.image_mean / image_std)",
    v2.Lambda: "a Lambda's effect on the frame and obj_coords cannot be checked",
    v2.ToImage: "frames are built by uni6d_tv.encode_rgbd",
    v2.ToPureTensor: "the model takes RGBDFrames as they are (they are tensors)",
}


def register_supported_transform(cls: Type[nn.Module]) -> Type[nn.Module]:
    """Declare a transform class safe for Uni6D samples (usable as a class decorator).

    Only do this for a transform all of whose functionals have RGBDFrame and ObjectCoordinates
    kernels, or which handles those types itself; test it on an analytic scene.
    """
    if not (isinstance(cls, type) and issubclass(cls, nn.Module)):
        raise TypeError(f"expected a transform class (an nn.Module subclass), got {cls!r}")
    SUPPORTED_TRANSFORMS.add(cls)
    return cls


def _supported_names() -> str:
    return ", ".join(sorted(cls.__name__ for cls in SUPPORTED_TRANSFORMS))


def check_transform_supported(transform: Any) -> None:
    """Raise ``TypeError`` unless ``transform`` (and, for containers, every member) is supported.

    Args:
        transform (nn.Module): a v2 transform or container (``Compose``, ``RandomApply``,
            ``RandomChoice``, ``RandomOrder``, ``Uni6DCompose``).
    """
    if type(transform) in _CONTAINERS or isinstance(transform, Uni6DCompose):
        for member in transform.transforms:
            check_transform_supported(member)
        return
    if type(transform) in SUPPORTED_TRANSFORMS:
        return
    if type(transform) is v2.SanitizeBoundingBoxes and transform.labels_getter is instance_fields:
        return
    name = type(transform).__name__
    hint = _HINTS.get(type(transform))
    raise TypeError(
        f"{name} is not supported on Uni6D samples"
        + (f" ({hint})" if hint else "")
        + ": torchvision would pass the RGBDFrame or ObjectCoordinates through it unchanged, or run an image "
        f"kernel on depth and pixel coordinates. Supported transforms: {_supported_names()}. A transform you "
        "have checked can be declared with uni6d_tv.transforms.register_supported_transform."
    )


def check_sample(frame: Any, target: Optional[Mapping] = None) -> None:
    """Check that a sample has the types the Uni6D kernels dispatch on, and consistent sizes.

    Plain tensors would be silently ignored (or taken for an image) by v2 transforms, so the
    frame must be an ``RGBDFrame``, boxes ``tv_tensors.BoundingBoxes``, masks ``tv_tensors.Mask``
    and ``obj_coords`` an ``ObjectCoordinates``.

    Args:
        frame (RGBDFrame): ``[8, H, W]``.
        target (dict, optional): detection target with optional ``boxes``, ``masks``,
            ``obj_coords`` and per-instance ``labels``, ``rotations``, ``translations``, ...

    Raises:
        TypeError: a part of the sample with the wrong type.
        ValueError: sizes or instance counts that do not match.
    """
    if not isinstance(frame, RGBDFrame):
        raise TypeError(
            f"the frame must be an RGBDFrame (build it with uni6d_tv.encode_rgbd(rgb, depth, K)), got "
            f"{type(frame).__name__}"
        )
    if target is None:
        return
    if not isinstance(target, Mapping):
        raise TypeError(f"the target must be a dict, got {type(target).__name__}")
    size = tuple(frame.shape[-2:])
    expected = {
        "boxes": (tv_tensors.BoundingBoxes, "torchvision.tv_tensors.BoundingBoxes"),
        "masks": (tv_tensors.Mask, "torchvision.tv_tensors.Mask"),
        "obj_coords": (ObjectCoordinates, "uni6d_tv.ObjectCoordinates"),
    }
    for key, (cls, cls_name) in expected.items():
        if key in target and not isinstance(target[key], cls):
            raise TypeError(
                f"target[{key!r}] must be {cls_name} (v2 transforms pass plain tensors through unchanged), "
                f"got {type(target[key]).__name__}"
            )
    sizes = {"frame": size}
    if "boxes" in target:
        sizes["boxes.canvas_size"] = tuple(target["boxes"].canvas_size)
    for key in ("masks", "obj_coords"):
        if key in target:
            sizes[key] = tuple(target[key].shape[-2:])
    if len(set(sizes.values())) > 1:
        raise ValueError(f"the sample's parts disagree on the image size (H, W): {sizes}")
    check_instance_counts(target)


def check_instance_counts(target: Mapping) -> None:
    """Check that ``boxes``, ``masks`` and every :data:`INSTANCE_KEYS` field have one row per instance.

    Args:
        target (dict): a detection target.

    Raises:
        ValueError: naming each field's count, and how to sanitise boxes without losing step.
    """
    counts = {
        key: target[key].shape[0]
        for key in ("boxes", "masks", *INSTANCE_KEYS)
        if isinstance(target.get(key), Tensor) and target[key].ndim
    }
    if len(set(counts.values())) > 1:
        raise ValueError(
            f"the target's per-instance fields disagree on the number of instances: {counts}. A plain "
            "v2.SanitizeBoundingBoxes filters only boxes, masks and labels: give it "
            "labels_getter=uni6d_tv.transforms.instance_fields, or use uni6d_tv.transforms.SanitizeInstances"
        )


# torchvision's v1 image functionals: a v1 transform (torchvision.transforms, or the detection
# references' transforms.py) reaches one of these, which know PIL images and plain tensors only
_V1_FUNCTIONAL_MODULES = (
    "torchvision.transforms.functional",
    "torchvision.transforms._functional_tensor",
    "torchvision.transforms._functional_pil",
)

_V1_ADVICE = (
    "v1 transforms (torchvision.transforms, and the ops of torchvision's detection references' transforms.py, "
    "which their presets use without --use-v2 and their 'lsj' policy uses even with it) take PIL images or "
    "plain tensors: they cannot read an RGBDFrame, and they move neither its geometry channels correctly nor "
    "target['obj_coords']. Use torchvision.transforms.v2 transforms (the references' presets with --use-v2 and "
    "the 'hflip' or 'multiscale' policy) or uni6d_tv.transforms.Uni6DPresetTrain / Uni6DPresetEval"
)


def _v1_call_site(error: BaseException) -> Optional[str]:
    """``"Caller -> module.functional"`` where ``error`` was raised inside a v1 functional, else None."""
    caller = None
    for frame, _ in traceback.walk_tb(error.__traceback__):
        module = frame.f_globals.get("__name__", "")
        if module in _V1_FUNCTIONAL_MODULES:
            return f"{caller or 'a transform'} -> {module}.{frame.f_code.co_name}"
        owner = frame.f_locals.get("self")
        if owner is not None:
            caller = type(owner).__name__
    return None


def _v1_transform(transforms: Any) -> Optional[str]:
    """The first member of ``transforms`` (followed through ``.transforms``) that is a v1 class."""
    pending, seen = [transforms], set()
    while pending:
        member = pending.pop(0)
        if id(member) in seen:
            continue
        seen.add(id(member))
        for cls in type(member).__mro__:
            if cls.__module__ == "torchvision.transforms.transforms":
                named = type(member).__name__
                return named if cls is type(member) else f"{named} (a torchvision.transforms.{cls.__name__})"
        members = getattr(member, "transforms", None)
        if isinstance(members, (list, tuple)):
            pending.extend(members)
        elif members is not None:
            pending.append(members)
    return None


def apply_transforms(transforms: Callable, frame: RGBDFrame, target: Mapping) -> Tuple[Any, Any]:
    """``transforms(frame, target)``, refusing v1 transforms with an error that says what to use.

    A v1 transform either raises deep inside torchvision (``pic should be PIL Image``) or, as
    a v1 flip does, moves the frame as a plain tensor and leaves ``obj_coords`` where it was.
    Members that are v1 ``torchvision.transforms`` classes (or subclass one) are refused
    before anything runs, and an error raised inside a v1 functional is re-raised naming the
    step; both are ``TypeError``. Any other error propagates unchanged.

    Args:
        transforms (callable): ``(frame, target) -> (frame, target)``; containers are followed
            through their ``transforms`` attribute.
        frame (RGBDFrame): ``[8, H, W]``.
        target (dict): its detection target.

    Returns:
        tuple: what ``transforms`` returned.
    """
    v1_member = _v1_transform(transforms)
    if v1_member is not None:
        raise TypeError(f"{v1_member} is a v1 transform: {_V1_ADVICE}")
    try:
        return transforms(frame, target)
    except Exception as error:
        call_site = _v1_call_site(error)
        if call_site is None:
            raise
        raise TypeError(f"the transforms failed on an RGBDFrame in {call_site} ({error}): {_V1_ADVICE}") from error


class Uni6DCompose(v2.Compose):
    """``v2.Compose`` that accepts only :data:`SUPPORTED_TRANSFORMS` and checks each sample.

    Args:
        transforms (sequence of nn.Module): the transforms, applied in order.

    Raises:
        TypeError: at construction, naming the first unsupported transform.
    """

    def __init__(self, transforms: Sequence[nn.Module]) -> None:
        for transform in transforms:
            check_transform_supported(transform)
        super().__init__(list(transforms))

    def forward(self, frame: RGBDFrame, target: Optional[Mapping] = None) -> Any:
        """Transform ``frame`` (and ``target``); returns ``(frame, target)`` or the frame alone."""
        check_sample(frame, target)
        if target is None:
            return super().forward(frame)
        return super().forward(frame, target)
