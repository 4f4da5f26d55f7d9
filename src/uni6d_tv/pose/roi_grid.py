"""Camera points on each detection's RoI grid: the correspondences of the abc head's object
coordinates.

Convention: pixel ``(u, v) = (column, row)`` with pixel centres at integers.
"""

from __future__ import annotations

from typing import Tuple

import torch
from torch import Tensor

__all__ = ["sample_roi_grid", "roi_grid_pixels"]


def sample_roi_grid(images: Tensor, image_index: Tensor, boxes: Tensor, M: int) -> Tensor:
    """Values of images at the cell centres of each box's ``M x M`` RoI grid, nearest pixel.

    The grid is RoI-Align's (``aligned=False``, torchvision's Mask R-CNN pooling and the grid
    of its ``28 x 28`` masks): cell ``(i, j)`` of box ``(x1, y1, x2, y2)`` is centred at
    ``u = x1 + (j + 1/2) (x2 - x1) / M``, ``v = y1 + (i + 1/2) (y2 - y1) / M``. Geometry is
    sampled at the nearest pixel, never interpolated, so a cell on an object's silhouette
    keeps a measured point rather than a blend of foreground and background depth.

    Convention: pixel ``(u, v) = (column, row)``, centres at integers.

    Args:
        images (Tensor): ``[B, C, H, W]`` per-pixel values (e.g. camera points ``x, y, z``).
        image_index (Tensor): ``[K]`` int64, the image of each box.
        boxes (Tensor): ``[K, 4]`` ``(x1, y1, x2, y2)`` in the images' pixels.
        M (int): grid side.

    Returns:
        Tensor: ``[K, C, M, M]``.
    """
    if images.ndim != 4:
        raise ValueError(f"images must be [B, C, H, W], got shape {tuple(images.shape)}")
    if boxes.ndim != 2 or boxes.shape[-1] != 4 or image_index.shape != boxes.shape[:1]:
        raise ValueError(
            f"boxes must be [K, 4] with image_index [K], got {tuple(boxes.shape)} and {tuple(image_index.shape)}"
        )
    pixel = roi_grid_pixels(boxes, M, images.shape[-2:])
    sampled = images.flatten(2)[image_index[:, None], :, pixel]  # [K, M*M, C]
    return sampled.permute(0, 2, 1).reshape(boxes.shape[0], images.shape[1], M, M)


def roi_grid_pixels(boxes: Tensor, M: int, image_size: Tuple[int, int]) -> Tensor:
    """``[K, M*M]`` int64 flat pixel index ``v * W + u`` of each cell of :func:`sample_roi_grid`.

    Args:
        boxes (Tensor): ``[K, 4]`` ``(x1, y1, x2, y2)``.
        M (int): grid side.
        image_size (tuple[int, int]): the image's ``(H, W)``.

    Returns:
        Tensor: ``[K, M*M]``, rows of cells first.
    """
    height, width = image_size
    steps = (torch.arange(M, dtype=boxes.dtype, device=boxes.device) + 0.5) / M
    x1, y1, x2, y2 = boxes.unbind(-1)
    u = (x1[:, None] + steps * (x2 - x1)[:, None]).round().long().clamp(0, width - 1)  # [K, M]
    v = (y1[:, None] + steps * (y2 - y1)[:, None]).round().long().clamp(0, height - 1)
    return (v[:, :, None] * width + u[:, None, :]).flatten(1)
