"""Pose errors of the 6D pose benchmarks: ADD, ADD-S and ADD(S), batched in torch.

Every function takes ``N`` estimated and ``N`` ground-truth poses and the object's model
points, and returns one error per instance: an ``[N]`` tensor in metres. The work runs on the
device of ``R_pred``, in blocks of at most ``chunk_size`` point pairs, so memory stays bounded
whatever ``N`` and the number of points, and a GPU runs it at full speed.

Convention: lengths are metres; a pose maps object to camera, ``x_cam = R x_obj + t``, with
``R`` a ``[3, 3]`` rotation and ``t`` a ``[3]`` translation (see :mod:`uni6d_tv.geometry`).

The arguments of :func:`add_error`, :func:`add_s_error` and :func:`add_or_add_s_error`:

* ``R_pred`` (Tensor): ``[N, 3, 3]`` estimated rotations.
* ``t_pred`` (Tensor): ``[N, 3]`` estimated translations (metres).
* ``R_gt`` (Tensor): ``[N, 3, 3]`` ground-truth rotations.
* ``t_gt`` (Tensor): ``[N, 3]`` ground-truth translations (metres).
* ``points`` (Tensor): ``[P, 3]`` model points shared by all instances, or ``[N, P, 3]`` per
  instance, in the object frame (metres).
* ``chunk_size`` (int, keyword): the most point-pair distances held at once.

* **ADD** (Hinterstoisser et al. 2012): the mean distance between corresponding model points,
  ``mean_x ||(R x + t) - (R* x + t*)||``.
* **ADD-S** (also ADI; Xiang et al. 2018): the mean distance from each ground-truth-posed point
  to the *nearest* estimated-posed point, ``mean_x min_y ||(R* x + t*) - (R y + t)||``, the
  direction the YCB-Video toolbox and the BOP toolkit use. The nearest neighbours are exact.
* **ADD(S)**: ADD-S for the symmetric classes, ADD for the others.
"""

from __future__ import annotations

from typing import Tuple, Union

import torch
from torch import Tensor

from ..geometry import transform_points

__all__ = [
    "DEFAULT_CHUNK_SIZE",
    "add_error",
    "add_s_error",
    "add_or_add_s_error",
    "translation_error",
    "rotation_error",
]

#: Point pairs held at once: 2**24 distances are 64 MiB in float32.
DEFAULT_CHUNK_SIZE = 2**24


def _check_chunk_size(chunk_size: int) -> None:
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
        raise ValueError(f"chunk_size must be a positive int (point pairs per block), got {chunk_size!r}")


def _check_poses(
    R_pred: Tensor, t_pred: Tensor, R_gt: Tensor, t_gt: Tensor, points: Tensor, chunk_size: int
) -> Tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Validate ``chunk_size`` and the shapes, move everything to ``R_pred``'s device and to one floating dtype."""
    _check_chunk_size(chunk_size)
    for name, value in (("R_pred", R_pred), ("t_pred", t_pred), ("R_gt", R_gt), ("t_gt", t_gt), ("points", points)):
        if not isinstance(value, Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(value).__name__}")
    for name, R in (("R_pred", R_pred), ("R_gt", R_gt)):
        if R.ndim != 3 or R.shape[-2:] != (3, 3):
            raise ValueError(f"{name} must be [N, 3, 3] rotations, got shape {tuple(R.shape)}")
    for name, t in (("t_pred", t_pred), ("t_gt", t_gt)):
        if t.ndim != 2 or t.shape[-1] != 3:
            raise ValueError(f"{name} must be [N, 3] translations in metres, got shape {tuple(t.shape)}")
    n = R_pred.shape[0]
    if not (R_gt.shape[0] == t_pred.shape[0] == t_gt.shape[0] == n):
        raise ValueError(
            "R_pred, t_pred, R_gt and t_gt must hold the same number of instances N, got "
            f"{n}, {t_pred.shape[0]}, {R_gt.shape[0]} and {t_gt.shape[0]}"
        )
    if points.ndim not in (2, 3) or points.shape[-1] != 3 or (points.ndim == 3 and points.shape[0] != n):
        raise ValueError(
            f"points must be [P, 3] (shared by all instances) or [N, P, 3] with N={n}, got shape {tuple(points.shape)}"
        )
    if points.shape[-2] == 0:
        raise ValueError("points must hold at least one model point, got P=0")
    dtype = torch.float32
    for value in (R_pred, t_pred, R_gt, t_gt, points):
        if value.is_floating_point():
            dtype = torch.promote_types(dtype, value.dtype)
    device = R_pred.device
    return tuple(v.to(device=device, dtype=dtype) for v in (R_pred, t_pred, R_gt, t_gt, points))


def _instances_per_block(num_points: int, pairs_per_point: int, chunk_size: int) -> int:
    return max(1, chunk_size // max(1, num_points * pairs_per_point))


def _points_of(points: Tensor, instances: Union[slice, Tensor]) -> Tensor:
    """The model points of some instances: ``[P, 3]`` when shared, else ``points[instances]``."""
    return points if points.ndim == 2 else points[instances]


def add_error(
    R_pred: Tensor, t_pred: Tensor, R_gt: Tensor, t_gt: Tensor, points: Tensor, *, chunk_size: int = DEFAULT_CHUNK_SIZE
) -> Tensor:
    """ADD: mean distance between corresponding model points under the two poses.

    Args:
        R_pred, t_pred, R_gt, t_gt, points, chunk_size: see the module docstring, and its
            *Convention* (metres, ``x_cam = R x_obj + t``).

    Returns:
        Tensor: ``[N]`` ADD errors in metres, on ``R_pred``'s device.
    """
    R_pred, t_pred, R_gt, t_gt, points = _check_poses(R_pred, t_pred, R_gt, t_gt, points, chunk_size)
    # (R x + t) - (R* x + t*) = (R - R*) x + (t - t*): no cancellation of two large camera points
    dR, dt = R_pred - R_gt, t_pred - t_gt
    step = _instances_per_block(points.shape[-2], 3, chunk_size)
    errors = []
    for i in range(0, R_pred.shape[0], step):
        block = slice(i, i + step)
        errors.append(transform_points(dR[block], dt[block], _points_of(points, block)).norm(dim=-1).mean(dim=-1))
    return torch.cat(errors) if errors else R_pred.new_zeros(0)


def _mean_nearest_distance(query: Tensor, reference: Tensor, chunk_size: int) -> Tensor:
    """``[n]`` mean over the ``[n, Q, 3]`` query points of the distance to the nearest of ``[n, R, 3]``."""
    num_query, num_reference = query.shape[1], reference.shape[1]
    query_step = max(1, min(num_query, chunk_size // num_reference))
    total = query.new_zeros(query.shape[0])
    for start in range(0, num_query, query_step):
        block = query[:, start : start + query_step]
        # the matrix-product distances pick the neighbour fast; the distance itself is then
        # recomputed as a difference, so rounding in ||a||^2 - 2ab + ||b||^2 can at most pick
        # a neighbour that is as near within that rounding, never inflate the distance
        nearest = torch.cdist(block, reference, compute_mode="use_mm_for_euclid_dist").argmin(dim=-1)
        neighbours = reference.gather(1, nearest[..., None].expand(-1, -1, 3))
        total = total + (block - neighbours).norm(dim=-1).sum(dim=-1)
    return total / num_query


def add_s_error(
    R_pred: Tensor, t_pred: Tensor, R_gt: Tensor, t_gt: Tensor, points: Tensor, *, chunk_size: int = DEFAULT_CHUNK_SIZE
) -> Tensor:
    """ADD-S: mean distance from each ground-truth-posed point to the nearest estimated-posed one.

    The nearest neighbours are exact (all pairs, in blocks of ``chunk_size``), not approximate.
    Args:
        R_pred, t_pred, R_gt, t_gt, points, chunk_size: see the module docstring, and its
            *Convention* (metres, ``x_cam = R x_obj + t``).

    Returns:
        Tensor: ``[N]`` ADD-S errors in metres, on ``R_pred``'s device.
    """
    R_pred, t_pred, R_gt, t_gt, points = _check_poses(R_pred, t_pred, R_gt, t_gt, points, chunk_size)
    num_points = points.shape[-2]
    step = _instances_per_block(num_points, min(num_points, chunk_size), chunk_size)
    errors = []
    for i in range(0, R_pred.shape[0], step):
        block = slice(i, i + step)
        model = _points_of(points, block)
        # both point sets shifted by -t*, so the distances are those of object-sized vectors
        ground_truth = transform_points(R_gt[block], torch.zeros_like(t_gt[block]), model)
        estimate = transform_points(R_pred[block], t_pred[block] - t_gt[block], model)
        errors.append(_mean_nearest_distance(ground_truth, estimate, chunk_size))
    return torch.cat(errors) if errors else R_pred.new_zeros(0)


def add_or_add_s_error(
    R_pred: Tensor,
    t_pred: Tensor,
    R_gt: Tensor,
    t_gt: Tensor,
    points: Tensor,
    symmetric: Union[bool, Tensor],
    *,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
) -> Tensor:
    """ADD(S): ADD-S for symmetric instances, ADD for the others.

    Args:
        R_pred, t_pred, R_gt, t_gt, points, chunk_size: see the module docstring, and its
            *Convention* (metres, ``x_cam = R x_obj + t``).
        symmetric (bool or Tensor): whether each instance's object is symmetric; a bool for
            all instances or an ``[N]`` bool tensor.

    Returns:
        Tensor: ``[N]`` ADD(S) errors in metres, on ``R_pred``'s device.
    """
    if isinstance(symmetric, bool):
        error = add_s_error if symmetric else add_error
        return error(R_pred, t_pred, R_gt, t_gt, points, chunk_size=chunk_size)
    R_pred, t_pred, R_gt, t_gt, points = _check_poses(R_pred, t_pred, R_gt, t_gt, points, chunk_size)
    n = R_pred.shape[0]
    if not isinstance(symmetric, Tensor) or symmetric.dtype != torch.bool or symmetric.shape != (n,):
        got = (
            f"shape {tuple(symmetric.shape)}, dtype {symmetric.dtype}"
            if isinstance(symmetric, Tensor)
            else type(symmetric).__name__
        )
        raise ValueError(f"symmetric must be a bool or an [N] bool tensor with N={n}, got {got}")
    symmetric = symmetric.to(R_pred.device)
    errors = R_pred.new_empty(n)
    for rows, error in ((~symmetric, add_error), (symmetric, add_s_error)):
        if rows.any():
            errors[rows] = error(
                R_pred[rows], t_pred[rows], R_gt[rows], t_gt[rows], _points_of(points, rows), chunk_size=chunk_size
            )
    return errors


def translation_error(t_pred: Tensor, t_gt: Tensor) -> Tensor:
    """Euclidean distance between estimated and ground-truth translations.

    Convention: metres, camera frame.

    Args:
        t_pred (Tensor): ``[N, 3]`` estimated translations.
        t_gt (Tensor): ``[N, 3]`` ground-truth translations.

    Returns:
        Tensor: ``[N]`` distances in metres.
    """
    if t_pred.ndim != 2 or t_pred.shape[-1] != 3 or t_pred.shape != t_gt.shape:
        raise ValueError(
            f"t_pred and t_gt must both be [N, 3] translations, got {tuple(t_pred.shape)} and {tuple(t_gt.shape)}"
        )
    return (t_pred - t_gt.to(t_pred)).norm(dim=-1)


def rotation_error(R_pred: Tensor, R_gt: Tensor) -> Tensor:
    """Angle of the rotation between estimated and ground-truth rotations, in degrees.

    The geodesic distance ``arccos((trace(R_pred^T R_gt) - 1) / 2)``. It is not aware of
    symmetries: for a symmetric object an equally right pose can score up to 180 degrees
    (ADD-S is the symmetric-aware measure).

    Args:
        R_pred (Tensor): ``[N, 3, 3]`` estimated rotations.
        R_gt (Tensor): ``[N, 3, 3]`` ground-truth rotations.

    Returns:
        Tensor: ``[N]`` angles in degrees, in ``[0, 180]``.
    """
    if R_pred.ndim != 3 or R_pred.shape[-2:] != (3, 3) or R_pred.shape != R_gt.shape:
        raise ValueError(
            f"R_pred and R_gt must both be [N, 3, 3] rotations, got {tuple(R_pred.shape)} and {tuple(R_gt.shape)}"
        )
    R_gt = R_gt.to(R_pred)
    cosine = ((R_pred * R_gt).sum(dim=(-1, -2)) - 1) / 2
    return torch.rad2deg(torch.arccos(cosine.clamp(-1.0, 1.0)))
