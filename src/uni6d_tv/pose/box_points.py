"""Observed points of each detection at the frame's full resolution: an even lattice of its
box, weighted by the mask probability as torchvision pastes masks and by valid depth, with
normals, depth edges dropped.

Convention: pixel ``(u, v) = (column, row)``; boxes are torchvision's ``(x1, y1, x2, y2)``, in
which pixel ``u`` covers ``[u, u + 1)``; metres.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Tuple

import torch
from torch import Tensor

__all__ = ["ObservedPoints", "sample_box_points", "pasted_mask_values", "distinct_pixel_count"]


class ObservedPoints(NamedTuple):
    """Depth points sampled inside each detection's box (:func:`sample_box_points`).

    Attributes:
        points (Tensor): ``[K, N, 3]`` camera-frame points (metres).
        normals (Tensor): ``[K, N, 3]`` their unit normals, facing the camera; zero where unknown.
        weights (Tensor): ``[K, N]`` mask probability where it reaches the mask threshold, times
            valid depth, times "not on a depth edge"; 0 excludes a point.
        pixels (Tensor): ``[K, N]`` int64 flat index ``v * W + u`` of each point's pixel in its
            image, ``-1`` for lattice slots the box is too small to fill.
    """

    points: Tensor
    normals: Tensor
    weights: Tensor
    pixels: Tensor


def _check_box_inputs(camera_points: Tensor, mask_probs: Tensor, boxes: Tensor, image_index: Tensor) -> None:
    if camera_points.ndim != 4 or camera_points.shape[1] != 3:
        raise ValueError(f"camera_points must be [B, 3, H, W] camera points (x, y, d) in metres, got {tuple(camera_points.shape)}")
    num = boxes.shape[0] if boxes.ndim == 2 else -1
    if boxes.ndim != 2 or boxes.shape[-1] != 4:
        raise ValueError(f"boxes must be [K, 4] (x1, y1, x2, y2) in the camera points' pixels, got {tuple(boxes.shape)}")
    if mask_probs.ndim != 3 or mask_probs.shape[0] != num or mask_probs.shape[1] != mask_probs.shape[2]:
        raise ValueError(f"mask_probs must be [K={num}, M, M] box-local mask probabilities, got {tuple(mask_probs.shape)}")
    if image_index.shape != (num,) or image_index.dtype not in (torch.int32, torch.int64):
        raise ValueError(f"image_index must be [K={num}] integer image indices, got {image_index.dtype} {tuple(image_index.shape)}")
    if num and (int(image_index.min()) < 0 or int(image_index.max()) >= camera_points.shape[0]):
        raise ValueError(f"image_index must lie in 0..{camera_points.shape[0] - 1} (B images), got {image_index.tolist()}")
    for name, value in (("camera_points", camera_points), ("mask_probs", mask_probs), ("boxes", boxes)):
        if not torch.isfinite(value).all():
            raise ValueError(f"{name} holds NaN or inf; missing depth must be 0, not NaN")
    if (camera_points[:, 2] < 0).any():
        raise ValueError("camera_points holds negative depth; missing depth must be 0")
    if ((mask_probs < 0) | (mask_probs > 1)).any():
        raise ValueError("mask_probs must be probabilities in [0, 1]")


def _lattice(boxes: Tensor, num_points: int) -> Tuple[Tensor, Tensor, Tensor]:
    """``[K, N]`` continuous ``(u, v)`` of an even lattice of at most ``num_points`` cells per box
    (never more cells along a side than the box has pixels), and which slots are used."""
    width = (boxes[:, 2] - boxes[:, 0]).clamp_min(1e-6)
    height = (boxes[:, 3] - boxes[:, 1]).clamp_min(1e-6)
    cols = (num_points * width / height).sqrt().round().clamp(1, num_points)
    cols = torch.minimum(cols, width.ceil()).clamp_min(1)
    rows = torch.minimum((num_points / cols).floor(), height.ceil()).clamp_min(1)
    slot = torch.arange(num_points, dtype=boxes.dtype, device=boxes.device)
    row, col = (slot[None] / cols[:, None]).floor(), slot[None] % cols[:, None]
    used = row < rows[:, None]
    u = boxes[:, :1] + (col + 0.5) * (width / cols)[:, None]
    v = boxes[:, 1:2] + (row + 0.5) * (height / rows)[:, None]
    return u, v, used


def pasted_mask_values(mask_probs: Tensor, boxes: Tensor, rows: Tensor, cols: Tensor) -> Tensor:
    """``[K, N]`` the probabilities that torchvision's ``paste_masks_in_image`` would give the
    pixels ``(rows, cols)`` of each detection, without pasting whole images.

    As torchvision does: the ``M x M`` mask is padded by one zero cell, its box widened to
    match and cut to whole pixels, and the padded mask resized bilinearly (``align_corners=False``)
    onto that box; pixels outside it get 0.

    Args:
        mask_probs (Tensor): ``[K, M, M]`` box-local mask probabilities.
        boxes (Tensor): ``[K, 4]`` ``(x1, y1, x2, y2)``, pixels.
        rows (Tensor): ``[K, N]`` int64 pixel rows ``v``.
        cols (Tensor): ``[K, N]`` int64 pixel columns ``u``.

    Returns:
        Tensor: ``[K, N]`` in the dtype of ``mask_probs``.
    """
    size = mask_probs.shape[-1]
    padded = torch.nn.functional.pad(mask_probs, (1, 1, 1, 1))
    scale = float(size + 2) / size
    centre = (boxes[:, :2] + boxes[:, 2:]) * 0.5
    half = (boxes[:, 2:] - boxes[:, :2]) * 0.5 * scale
    corner_low, corner_high = (centre - half).to(torch.int64), (centre + half).to(torch.int64)
    extent = (corner_high - corner_low + 1).clamp_min(1)  # [K, 2] (w, h) in whole pixels

    def axis(pixel: Tensor, k: int) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
        offset = pixel - corner_low[:, k : k + 1]
        inside = (offset >= 0) & (offset < extent[:, k : k + 1])
        ratio = (size + 2) / extent[:, k : k + 1].to(mask_probs.dtype)
        source = ((offset.to(mask_probs.dtype) + 0.5) * ratio - 0.5).clamp_min(0)
        low = source.floor().long().clamp(max=size + 1)
        return low, (low + 1).clamp(max=size + 1), source - low, inside

    x0, x1, fx, inside_x = axis(cols, 0)
    y0, y1, fy, inside_y = axis(rows, 1)
    flat = padded.flatten(1)
    side = size + 2

    def at(y: Tensor, x: Tensor) -> Tensor:
        return flat.gather(1, y * side + x)

    top = at(y0, x0) * (1 - fx) + at(y0, x1) * fx
    bottom = at(y1, x0) * (1 - fx) + at(y1, x1) * fx
    return (top * (1 - fy) + bottom * fy) * (inside_x & inside_y)


def sample_box_points(
    camera_points: Tensor,
    mask_probs: Tensor,
    boxes: Tensor,
    image_index: Tensor,
    *,
    num_points: int = 1024,
    mask_threshold: float = 0.5,
    normal_step: int = 2,
    max_slope: float = 75.0,
) -> ObservedPoints:
    """Observed points of each detection: an even lattice of its box at full resolution.

    Each lattice cell takes the pixel it falls in. A point's weight is the detection's mask
    probability there, as torchvision pastes masks (:func:`pasted_mask_values`), where that
    reaches ``mask_threshold``, times valid depth. Its normal is the
    cross product of the points ``normal_step`` pixels to either side along the row and the
    column, turned to face the camera. A point whose surface is steeper than ``max_slope``
    degrees to the viewing ray by those neighbours is dropped: that is a depth edge, where
    sensors mix foreground and background depth into points on neither.

    Convention: pixel ``(u, v) = (column, row)``; boxes are torchvision's ``(x1, y1, x2, y2)``,
    in which pixel ``u`` covers ``[u, u + 1)``.

    Args:
        camera_points (Tensor): ``[B, 3, H, W]`` camera points ``(x, y, d)`` of the frames at
            their full resolution (metres; 0 where depth is missing).
        mask_probs (Tensor): ``[K, M, M]`` box-local mask probabilities (Mask R-CNN's mask
            head's grid).
        boxes (Tensor): ``[K, 4]`` the detections' boxes in the camera points' pixels.
        image_index (Tensor): ``[K]`` int64, the image of each detection.
        num_points (int): lattice cells per box, at most.
        mask_threshold (float): mask probability below which a point does not count.
        normal_step (int): pixels between a point and the neighbours of its normal.
        max_slope (float): degrees; steeper surfaces count as depth edges.

    Returns:
        ObservedPoints: ``points``, ``normals``, ``weights`` ``[K, N]`` and ``pixels``, with
        ``N = num_points``.
    """
    _check_box_inputs(camera_points, mask_probs, boxes, image_index)
    if num_points < 1 or normal_step < 1 or not 0 < max_slope < 90 or not 0 <= mask_threshold <= 1:
        raise ValueError(
            f"num_points and normal_step must be >= 1, max_slope in (0, 90) degrees and mask_threshold in [0, 1], "
            f"got {num_points}, {normal_step}, {max_slope} and {mask_threshold}"
        )
    height, width = camera_points.shape[-2:]
    u, v, used = _lattice(boxes.to(torch.float64), num_points)
    col = u.floor().long().clamp(0, width - 1)
    row = v.floor().long().clamp(0, height - 1)
    flat = camera_points.flatten(2)  # [B, 3, H*W]

    def at(r: Tensor, c: Tensor) -> Tensor:
        pixel = r.clamp(0, height - 1) * width + c.clamp(0, width - 1)
        return flat[image_index[:, None], :, pixel]  # [K, N, 3]

    centre = at(row, col)
    step = normal_step
    left, right, up, down = at(row, col - step), at(row, col + step), at(row - step, col), at(row + step, col)
    normal = torch.linalg.cross(right - left, down - up, dim=-1)
    normal = torch.where((normal * centre).sum(-1, keepdim=True) > 0, -normal, normal)
    length = normal.norm(dim=-1, keepdim=True)
    normal = normal / length.clamp_min(1e-12)
    depths = torch.stack([p[..., 2] for p in (centre, left, right, up, down)])
    measured = (depths > 0).all(dim=0) & (length[..., 0] > 0)
    # the rays' angular step to the neighbours is exact whatever the depth, so the depth step a
    # surface at max_slope would give is known at each point
    ray = lambda p: p[..., :2] / p[..., 2:].clamp_min(1e-9)  # noqa: E731
    spread = torch.maximum((ray(right) - ray(left)).norm(dim=-1), (ray(down) - ray(up)).norm(dim=-1)) / 2
    limit = math.tan(math.radians(max_slope)) * centre[..., 2] * spread
    jump = (depths[1:] - depths[:1]).abs().amax(dim=0)
    smooth = jump <= limit
    prob = pasted_mask_values(mask_probs, boxes, row, col)
    inside = (col >= 0) & used
    weights = prob * (prob >= mask_threshold) * (measured & smooth & inside)
    pixels = torch.where(used, row * width + col, torch.full_like(row, -1))
    dtype = camera_points.dtype
    return ObservedPoints(centre.to(dtype), (normal * measured[..., None]).to(dtype), weights.to(dtype), pixels)


def distinct_pixel_count(pixels: Tensor, weights: Tensor) -> Tensor:
    """``[K]`` how many distinct pixels carry weight in each row (repeated samples count once).

    Args:
        pixels (Tensor): ``[K, N]`` int64 pixel indices.
        weights (Tensor): ``[K, N]`` weights; 0 excludes a sample.

    Returns:
        Tensor: ``[K]`` int64.
    """
    if pixels.shape != weights.shape or pixels.ndim != 2:
        raise ValueError(f"pixels and weights must both be [K, N], got {tuple(pixels.shape)} and {tuple(weights.shape)}")
    marked = torch.where(weights > 0, pixels, torch.full_like(pixels, -1)).sort(dim=1).values
    first = torch.ones_like(marked, dtype=torch.bool)
    first[:, 1:] = marked[:, 1:] != marked[:, :-1]
    return (first & (marked >= 0)).sum(dim=1)
