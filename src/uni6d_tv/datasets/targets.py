"""The sample every loader returns, and the checks it passes before it is returned.

``dataset[i]`` is ``(frame, target)``: ``frame = uni6d_tv.encode_rgbd(rgb, depth_m, K)`` and
``target`` the torchvision detection target extended with poses and object coordinates:

============== ======================================= ==========================================
key            type                                    value
============== ======================================= ==========================================
boxes          ``tv_tensors.BoundingBoxes`` [N, 4]     XYXY float32 from the visible masks
labels         int64 [N]                               class labels (1-based, 0 = background)
masks          ``tv_tensors.Mask`` uint8 [N, H, W]     visible masks
obj_coords     ``ObjectCoordinates`` [3, H, W]         object-frame point at each pixel, metres
rotations      float32 [N, 3, 3]                       object to camera
translations   float32 [N, 3]                          metres
image_id       int                                     unique within the dataset
area           float32 [N]                             visible pixel count
iscrowd        int64 [N]                               zeros
============== ======================================= ==========================================

Convention: ``x_cam = R @ x_obj + t`` in metres, OpenCV camera frame; ``obj_coords`` holds at
each pixel the object-frame point of the (one) visible object there, so ``R @ abc + t`` is the
pixel's camera point; it is 0 on background. Boxes follow torchvision / COCO: pixel ``(u, v)``
spans ``[u, u + 1) x [v, v + 1)``, so a mask's box is ``[min u, min v, max u + 1, max v + 1]``
(never degenerate, and consistent under torchvision's flips and resizes).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Dict, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch
from torchvision import tv_tensors

from ..frame import encode_rgbd
from ..transforms.compose import apply_transforms, check_instance_counts
from ..tv_tensors import ObjectCoordinates, RGBDFrame

__all__ = ["build_sample", "build_target", "check_depth_units", "masks_to_boxes_xyxy"]


def masks_to_boxes_xyxy(masks: np.ndarray) -> np.ndarray:
    """Boxes ``[min u, min v, max u + 1, max v + 1]`` of non-empty ``[N, H, W]`` masks."""
    boxes = np.zeros((len(masks), 4), dtype=np.float32)
    for i, mask in enumerate(masks):
        rows = np.flatnonzero(mask.any(axis=1))
        cols = np.flatnonzero(mask.any(axis=0))
        boxes[i] = (cols[0], rows[0], cols[-1] + 1, rows[-1] + 1)
    return boxes


def check_depth_units(
    depth: np.ndarray,
    masks: np.ndarray,
    translations: np.ndarray,
    diameters: Sequence[float],
    *,
    depth_path: Path,
    min_pixels: int = 20,
) -> None:
    """Refuse depth whose unit disagrees with the poses and the models' size.

    For each instance with at least ``min_pixels`` measured depth pixels inside its visible
    mask, the median depth there must lie within ``max(2 * diameter, 5 cm)`` of the object
    centre's depth ``t_z``: the visible surface is never farther from the centre than the
    object is large. Depth read with a scale off by 10 or 1000 fails this for every object;
    the error is raised when most checked objects fail, so one bad annotation does not.

    Args:
        depth (ndarray): ``[H, W]`` depth as loaded, metres.
        masks (ndarray): ``[N, H, W]`` bool visible masks.
        translations (ndarray): ``[N, 3]`` metres.
        diameters (Sequence[float]): ``N`` object diameters, metres.
        depth_path (Path): the depth file, named in the error.
        min_pixels (int): fewer measured pixels than this skip an instance.

    Raises:
        ValueError: naming the depth file, the medians found and the expected depths.
    """
    failures, checked = [], 0
    ratios = []
    for mask, t, diameter in zip(masks, translations, diameters):
        values = depth[mask & (depth > 0)]
        if values.size < min_pixels:
            continue
        checked += 1
        median = float(np.median(values))
        if abs(median - float(t[2])) > max(2.0 * float(diameter), 0.05):
            failures.append(f"median {median:.4g} m vs t_z {float(t[2]):.4g} m (diameter {float(diameter):.3g} m)")
            ratios.append(median / float(t[2]) if t[2] else float("inf"))
    if checked and 2 * len(failures) > checked:
        ratio = float(np.median(ratios))
        hint = f"; the depth is about {ratio:.3g}x the poses' depth: check depth_scale / factor_depth" if np.isfinite(ratio) else ""
        raise ValueError(
            f"depth in {depth_path} disagrees with the ground-truth poses for {len(failures)} of {checked} objects "
            f"({'; '.join(failures)}): the depth unit is likely wrong{hint}"
        )


def build_target(
    *,
    masks: np.ndarray,
    labels: Sequence[int],
    rotations: np.ndarray,
    translations: np.ndarray,
    obj_coords: np.ndarray,
    image_id: int,
    min_visible_pixels: int = 1,
) -> Dict[str, Any]:
    """Assemble the target dict, dropping instances with too few visible pixels.

    Args:
        masks (ndarray): ``[N, H, W]`` bool visible masks.
        labels (Sequence[int]): ``N`` class labels (>= 1).
        rotations (ndarray): ``[N, 3, 3]`` object-to-camera rotations.
        translations (ndarray): ``[N, 3]`` translations, metres.
        obj_coords (ndarray): ``[H, W, 3]`` object coordinates, metres; zeroed outside the
            kept masks.
        image_id (int): the image's id.
        min_visible_pixels (int): instances with fewer mask pixels are dropped (at least 1).

    Returns:
        dict: the target (see the module docstring).
    """
    height, width = obj_coords.shape[:2]
    masks = np.asarray(masks, dtype=bool).reshape(-1, height, width)
    area = masks.sum(axis=(1, 2))
    keep = area >= max(1, int(min_visible_pixels))
    masks = masks[keep]
    foreground = masks.any(axis=0) if len(masks) else np.zeros((height, width), dtype=bool)
    coords = np.where(foreground[..., None], obj_coords, 0.0).astype(np.float32)
    return {
        "boxes": tv_tensors.BoundingBoxes(
            torch.from_numpy(masks_to_boxes_xyxy(masks)), format="XYXY", canvas_size=(height, width)
        ),
        "labels": torch.as_tensor(np.asarray(labels, dtype=np.int64).reshape(-1)[keep]),
        "masks": tv_tensors.Mask(torch.from_numpy(masks.astype(np.uint8))),
        "obj_coords": ObjectCoordinates(torch.from_numpy(np.ascontiguousarray(coords.transpose(2, 0, 1)))),
        "rotations": torch.as_tensor(np.asarray(rotations, dtype=np.float32).reshape(-1, 3, 3)[keep]),
        "translations": torch.as_tensor(np.asarray(translations, dtype=np.float32).reshape(-1, 3)[keep]),
        "image_id": int(image_id),
        "area": torch.as_tensor(area[keep].astype(np.float32)),
        "iscrowd": torch.zeros(int(keep.sum()), dtype=torch.int64),
    }


def build_sample(
    rgb: np.ndarray,
    depth: np.ndarray,
    K: np.ndarray,
    *,
    depth_fill: Optional[Callable[[np.ndarray], np.ndarray]] = None,
    transforms: Optional[Callable] = None,
    **target_fields: Any,
) -> Tuple[RGBDFrame, Dict[str, Any]]:
    """The ``(frame, target)`` a loader returns for one loaded image.

    Fills the depth holes (``depth_fill``), encodes the frame with ``encode_rgbd``, assembles
    the target with :func:`build_target` and applies the joint ``transforms``; a target they
    return with per-instance fields out of step (e.g. after a plain ``v2.SanitizeBoundingBoxes``)
    raises at once, and so do v1 transforms (``torchvision.transforms``, the detection
    references' presets without ``--use-v2``), which cannot handle an RGBDFrame.

    Args:
        rgb (ndarray): ``[H, W, 3]`` uint8 colour image.
        depth (ndarray): ``[H, W]`` float32 depth, metres (0 = missing).
        K (ndarray): ``[3, 3]`` intrinsics.
        depth_fill (callable, optional): applied to the metric depth before encoding.
        transforms (callable, optional): ``(frame, target) -> (frame, target)``.
        **target_fields: the keyword arguments of :func:`build_target`.

    Returns:
        tuple[RGBDFrame, dict]: the sample (see the module docstring).
    """
    if depth_fill is not None:
        depth = depth_fill(depth)
    frame = encode_rgbd(rgb, depth, K)
    target = build_target(**target_fields)
    if transforms is not None:
        frame, target = apply_transforms(transforms, frame, target)
        if isinstance(target, Mapping):  # a transform that lost step fails here, not in the model
            check_instance_counts(target)
    return frame, target
