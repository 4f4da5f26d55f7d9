"""The checks at Uni6D's entry: frames and training targets, before anything reads them.

In the style of torchvision's ``GeneralizedRCNN`` asserts, but raising ``ValueError`` /
``TypeError`` whose message names the image index, the field and what was expected. Bad
targets otherwise reach ``roi_align`` (a NaN box crashes the process), index memory outside
a tensor (more boxes than masks) or give NaN or silently wrong losses.

Convention: boxes ``(x1, y1, x2, y2)`` in pixels; poses ``x_cam = R x_obj + t``; translations,
object coordinates and model points in metres.
"""

from collections.abc import Mapping, Sequence
from typing import Any, List, Optional, Tuple

import torch
from torch import Tensor

from ..frame import FRAME_LAYOUT, ChannelConfig
from ..geometry import ROTATION_TOLERANCE

__all__ = [
    "MAX_TRANSLATION_M",
    "MAX_MODEL_EXTENT_M",
    "ROTATION_TOLERANCE",
    "check_frame",
    "check_images",
    "check_targets",
    "check_object_points",
]

# a translation this far from the camera is almost surely in millimetres
MAX_TRANSLATION_M = 20.0
# model points (and object coordinates) this far from the model origin are almost surely millimetres
MAX_MODEL_EXTENT_M = 10.0
# [low, high] of each frame channel (FRAME_LAYOUT order): wide bounds that catch garbage and
# wrong units, not tight ones. RGB is [0, 1] from encode_rgbd but augmentations (random
# erasing with value="random") may draw normal noise; depth is metres; u, v are pixels of the
# captured image; x, y metres
_FRAME_RANGES = torch.tensor(
    [[-10.0, 10.0]] * 3 + [[0.0, 1e3]] + [[-1e5, 1e5]] * 2 + [[-1e4, 1e4]] * 2, dtype=torch.float64
)

_FRAME_VALUES = "RGB in [0, 1], depth >= 0 metres with 0 for missing, u and v in pixels, x and y in metres"

_TARGET_FIELDS = {
    "boxes": "[N, 4] float (x1, y1, x2, y2) boxes in pixels",
    "labels": "[N] int64 class ids",
    "masks": "[N, H, W] instance masks (values 0 or 1)",
    "rotations": "[N, 3, 3] float object-to-camera rotations",
    "translations": "[N, 3] float object-to-camera translations in metres",
    "obj_coords": "[3, H, W] float object-frame coordinates (metres) of the object seen at each pixel",
}


def check_frame(
    image: Any, *, channels: ChannelConfig, dtype: Optional[torch.dtype] = None, name: str = "image"
) -> None:
    """Check one ``encode_rgbd`` frame's type, shape and dtype.

    Args:
        image: the frame, expected a ``[8, H, W]`` float tensor (``FRAME_LAYOUT``).
        channels (ChannelConfig): the network input the model derives from it (named in the message).
        dtype (torch.dtype, optional): the dtype required (the model's); None accepts any float.
        name (str): how the message names the frame, e.g. ``"images[2]"``.

    Raises:
        TypeError: not a tensor, or the wrong dtype.
        ValueError: not ``[8, H, W]`` with ``H, W >= 1``.
    """
    if not isinstance(image, Tensor):
        raise TypeError(f"{name} must be an encode_rgbd frame tensor, got {type(image).__name__}")
    if image.ndim != 3 or image.shape[0] != FRAME_LAYOUT.num_channels or image.shape[1] < 1 or image.shape[2] < 1:
        raise ValueError(
            f"Uni6D expects {name} to be an encode_rgbd frame [{FRAME_LAYOUT.num_channels}, H, W] with "
            f"channels {', '.join(FRAME_LAYOUT.names)} (uni6d_tv.FRAME_LAYOUT); got shape {tuple(image.shape)}. "
            f"The model derives its input from the frame: {channels.describe()}. "
            "Build each image with uni6d_tv.encode_rgbd(rgb, depth, K)."
        )
    if not image.is_floating_point():
        raise TypeError(f"{name} must be a floating-point frame (encode_rgbd's float32), got {image.dtype}")
    if dtype is not None and image.dtype != dtype:
        raise TypeError(
            f"{name} is {image.dtype} but the model's parameters are {dtype}: pass {dtype} frames "
            f"(encode_rgbd returns float32), e.g. frame.to({dtype})"
        )


def check_images(images: Any, *, channels: ChannelConfig, dtype: Optional[torch.dtype] = None) -> List[Tuple[int, int]]:
    """Check a batch of frames for training or inference (the images' half of the entry checks).

    Every frame must pass :func:`check_frame` and hold finite values in wide per-channel
    bounds: RGB in [-10, 10] (``encode_rgbd`` gives [0, 1]), depth in [0, 1000] metres (NaN/inf
    depth is missing, 0, in ``encode_rgbd``), u and v within 1e5 pixels, x and y within 1e4
    metres.

    Args:
        images: a non-empty list or tuple of ``[8, H, W]`` frames.
        channels (ChannelConfig): the model's network input.
        dtype (torch.dtype, optional): the dtype every frame must have.

    Returns:
        list[tuple[int, int]]: each frame's ``(H, W)``.

    Raises:
        TypeError, ValueError: naming the frame and what was expected.
    """
    if not isinstance(images, (list, tuple)):
        raise TypeError(
            f"Uni6D expects images to be a list of encode_rgbd frames [8, H, W], got {type(images).__name__}"
        )
    if not images:
        raise ValueError("Uni6D expects images to be a non-empty list of encode_rgbd frames [8, H, W], got []")
    low, high = _FRAME_RANGES.unbind(1)
    sizes = []
    for index, image in enumerate(images):
        check_frame(image, channels=channels, dtype=dtype, name=f"images[{index}]")
        # NaN propagates into the channel minima and maxima; amin and amax, two passes, are still
        # cheaper on the CPU than one aminmax along a dimension
        flat = image.detach().flatten(1)
        minima, maxima = flat.amin(dim=1), flat.amax(dim=1)
        minima, maxima = minima.cpu().double(), maxima.cpu().double()
        within = (minima >= low) & (maxima <= high)
        if torch.compiler.is_compiling():
            # torch.export and dynamo cannot branch on a frame's values: the check becomes an
            # assertion of the captured graph, whose message cannot quote the values
            torch._check_tensor_all_with(
                ValueError,
                within,
                lambda: f"images[{index}] holds values outside an encode_rgbd frame's bounds ({_FRAME_VALUES})",
            )
        elif not within.all():
            channel = int((~within).nonzero()[0])
            raise ValueError(
                f"images[{index}] channel {FRAME_LAYOUT.names[channel]!r} holds values in "
                f"[{minima[channel].item():.4g}, {maxima[channel].item():.4g}]; an encode_rgbd frame holds finite "
                f"values in [{low[channel].item():g}, {high[channel].item():g}] there ({_FRAME_VALUES})"
            )
        sizes.append((int(image.shape[1]), int(image.shape[2])))
    return sizes


def check_targets(
    targets: Any, *, num_classes: int, image_sizes: Optional[Sequence[Tuple[int, int]]] = None
) -> None:
    """Check training targets: one dict per image with consistent, finite, metric fields.

    Each target needs ``boxes``, ``labels``, ``masks``, ``rotations``, ``translations`` and
    ``obj_coords`` (see :class:`~uni6d_tv.models.Uni6D`). For ``N`` boxes it checks:

    - types: tensors; float boxes, rotations, translations and obj_coords; int64 labels;
    - counts and shapes: ``boxes [N, 4]``, ``labels [N]``, ``masks [N, H, W]``, ``rotations
      [N, 3, 3]``, ``translations [N, 3]``, ``obj_coords [3, H, W]`` with the masks' (and the
      image's) ``H, W``;
    - values: finite everywhere; boxes with positive width and height, within the image
      widened by its own size on each side; mask values in [0, 1]; labels in
      ``1..num_classes-1``; rotations orthonormal with det +1 (within ``ROTATION_TOLERANCE``);
      translations within ``MAX_TRANSLATION_M`` of the camera and object coordinates (on the
      masks) within ``MAX_MODEL_EXTENT_M`` of the model origin, both in metres.

    Args:
        targets: list of one dict per image.
        num_classes (int): the model's classes, including the background 0.
        image_sizes (sequence of tuple[int, int], optional): the images' ``(H, W)``; then
            ``len(targets)`` must match and the masks must have each image's size.

    Raises:
        TypeError, ValueError: naming ``targets[i][field]`` and what was expected.
    """
    if not isinstance(targets, (list, tuple)):
        raise TypeError(
            "Uni6D needs targets in training: a list with one dict per image (keys "
            f"{', '.join(_TARGET_FIELDS)}), got {type(targets).__name__}"
        )
    if image_sizes is not None and len(targets) != len(image_sizes):
        raise ValueError(f"got {len(targets)} targets for {len(image_sizes)} images: pass one target per image")
    for index, target in enumerate(targets):
        _check_target(target, index, num_classes, None if image_sizes is None else image_sizes[index])


def _field(target: Mapping, index: int, key: str, *, floating: bool = False) -> Tensor:
    if key not in target:
        raise ValueError(
            f"Every element of targets should have a {key!r} key ({_TARGET_FIELDS[key]}) to train Uni6D; "
            f"targets[{index}] has {sorted(map(str, target))}"
        )
    value = target[key]
    if not isinstance(value, Tensor):
        raise TypeError(
            f"targets[{index}][{key!r}] must be a tensor ({_TARGET_FIELDS[key]}), got {type(value).__name__}"
        )
    if floating and not value.is_floating_point():
        raise TypeError(f"targets[{index}][{key!r}] must be of float type ({_TARGET_FIELDS[key]}), got {value.dtype}")
    return value.detach().as_subclass(Tensor)


def _invalid(index: int, key: str, problem: str) -> ValueError:
    return ValueError(f"targets[{index}][{key!r}] {problem}")


def _check_target(target: Any, index: int, num_classes: int, image_size: Optional[Tuple[int, int]]) -> None:
    if not isinstance(target, Mapping):
        raise TypeError(f"targets[{index}] must be a dict ({', '.join(_TARGET_FIELDS)}), got {type(target).__name__}")
    boxes = _field(target, index, "boxes", floating=True)
    labels = _field(target, index, "labels")
    masks = _field(target, index, "masks")
    rotations = _field(target, index, "rotations", floating=True)
    translations = _field(target, index, "translations", floating=True)
    coords = _field(target, index, "obj_coords", floating=True)
    if labels.dtype != torch.int64:
        raise TypeError(f"targets[{index}]['labels'] must be int64 class ids, got {labels.dtype}")

    # shapes and counts first: every later check indexes the fields row by row
    if boxes.ndim != 2 or boxes.shape[-1] != 4:
        raise _invalid(index, "boxes", f"must be [N, 4], got {list(boxes.shape)}")
    n = boxes.shape[0]
    per_box = {"labels": (labels, (n,)), "rotations": (rotations, (n, 3, 3)), "translations": (translations, (n, 3))}
    for key, (value, shape) in per_box.items():
        if tuple(value.shape) != shape:
            raise _invalid(index, key, f"must be {list(shape)} (one per box), got {list(value.shape)}")
    if masks.ndim != 3 or masks.shape[0] != n:
        raise _invalid(index, "masks", f"must be [N={n}, H, W] (one per box), got {list(masks.shape)}")
    height, width = masks.shape[-2:]
    if image_size is not None and (height, width) != tuple(image_size):
        raise _invalid(index, "masks", f"must have the image's H, W = {list(image_size)}, got {[height, width]}")
    if coords.ndim != 3 or coords.shape[0] != 3 or tuple(coords.shape[-2:]) != (height, width):
        raise _invalid(
            index, "obj_coords", f"must be [3, H, W] like the masks' H, W = {[height, width]}, got {list(coords.shape)}"
        )
    finite = {"boxes": boxes, "rotations": rotations, "translations": translations, "obj_coords": coords}
    for key, value in finite.items():
        if not torch.isfinite(value).all():
            raise _invalid(index, key, "must be finite, got NaN or inf")
    if n == 0:
        return

    degenerate = (boxes[:, 2:] <= boxes[:, :2]).any(dim=1)
    if degenerate.any():
        raise _invalid(
            index, "boxes", f"must have positive height and width, got {boxes[degenerate][0].tolist()} (x1, y1, x2, y2)"
        )
    limits = boxes.new_tensor([width, height, width, height])
    outside = ((boxes < -limits) | (boxes > 2 * limits)).any(dim=1)
    if outside.any():
        raise _invalid(
            index,
            "boxes",
            f"must lie near the {width}x{height} image (at most one image size outside it, in pixels), "
            f"got {boxes[outside][0].tolist()}",
        )
    low, high = (0, 1) if masks.dtype == torch.bool else (masks.min().item(), masks.max().item())
    if not (0 <= low and high <= 1):
        raise _invalid(index, "masks", f"must hold 0 or 1 (uint8, bool or float), got values in [{low}, {high}]")
    bad_labels = labels[(labels < 1) | (labels >= num_classes)]
    if bad_labels.numel():
        raise _invalid(
            index,
            "labels",
            f"must be object class ids 1..{num_classes - 1} (0 is the background), got {bad_labels.tolist()}",
        )
    _check_rotations(rotations, index)
    distance = translations.double().norm(dim=-1).max().item()
    if distance > MAX_TRANSLATION_M:
        raise _invalid(
            index,
            "translations",
            f"reach {distance:.4g} from the camera: expected metres, at most {MAX_TRANSLATION_M} "
            "(BOP's cam_t_m2c is in millimetres: divide by 1000)",
        )
    on_objects = masks.bool().any(dim=0)
    extent = coords[:, on_objects].abs().max().item() if on_objects.any() else 0.0
    if extent > MAX_MODEL_EXTENT_M:
        raise _invalid(
            index,
            "obj_coords",
            f"reach {extent:.4g} from the model origin on the masks: expected metres, at most {MAX_MODEL_EXTENT_M}",
        )


def _check_rotations(rotations: Tensor, index: int) -> None:
    rotations = rotations.double()
    identity = torch.eye(3, dtype=rotations.dtype, device=rotations.device)
    error = (rotations @ rotations.transpose(-1, -2) - identity).abs().amax(dim=(-1, -2))
    valid = (error <= ROTATION_TOLERANCE) & (torch.linalg.det(rotations) > 0)
    if not valid.all():
        box = int((~valid).nonzero()[0])
        raise _invalid(
            index,
            "rotations",
            f"must be rotation matrices (R R^T = I within {ROTATION_TOLERANCE}, det R = +1); "
            f"box {box} has {rotations[box].tolist()}",
        )


def check_object_points(points: Tensor, *, where: str = "object_points") -> None:
    """Check model points: finite and within ``MAX_MODEL_EXTENT_M`` of the model origin (metres).

    Raises:
        ValueError: naming ``where``.
    """
    if not torch.isfinite(points).all():
        raise ValueError(f"{where} contain NaN or inf")
    extent = points.abs().max().item() if points.numel() else 0.0
    if extent > MAX_MODEL_EXTENT_M:
        raise ValueError(
            f"{where} reach {extent:.4g} from the model origin: expected metres (BOP models are millimetres, "
            "divide them by 1000)"
        )
