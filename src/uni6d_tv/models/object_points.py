"""Model points per class: resampling a point set to a fixed count, and the model's class table.

:func:`resample_points` is the package's one resampler of object model points: the model's
``object_points`` argument, :meth:`DatasetClasses.object_points
<uni6d_tv.datasets.DatasetClasses.object_points>` and the YCB-Video loader all go through it.

Convention: points are ``x_obj`` in metres in the object's model frame; class 0 is the
background, as torchvision counts classes.
"""

import numbers
from collections.abc import Mapping, Sequence
from typing import Any, Optional

import numpy as np
import torch
from torch import Tensor

from .validation import check_object_points

__all__ = ["resample_points", "object_points_table", "symmetric_class_mask", "num_classes_of_points"]


def _farthest_point_indices(points: Tensor, count: int) -> Tensor:
    """Deterministic farthest point sampling from the first point: ``count`` spread-out indices."""
    chosen = torch.zeros(count, dtype=torch.long)
    nearest = torch.full((points.shape[0],), float("inf"), dtype=points.dtype)
    for k in range(1, count):
        nearest = torch.minimum(nearest, (points - points[chosen[k - 1]]).square().sum(dim=-1))
        chosen[k] = nearest.argmax()
    return chosen


def resample_points(points: Tensor, num_points: int, *, seed: Optional[int] = None) -> Tensor:
    """``points`` resampled deterministically to ``num_points`` points.

    Without ``seed``: farthest point sampling from the first point when there are more points
    (a spread-out subset that keeps the set's extent), cycling through them when there are
    fewer (every point kept; a mean over the points weighs the repeats little). With ``seed``:
    a uniform random subset drawn by ``numpy.random.default_rng(seed)``, with replacement when
    there are fewer points, in the points' own order: the datasets' sampling, seeded per object
    so that every run draws the same points.

    Args:
        points (Tensor): ``[n, 3]`` points, ``n >= 1``.
        num_points (int): the count wanted, ``>= 1``.
        seed (int, optional): draw a seeded random subset instead (see above).

    Returns:
        Tensor: ``[num_points, 3]`` float32.
    """
    if points.ndim != 2 or points.shape[-1] != 3 or points.shape[0] == 0:
        raise ValueError(f"resample_points expects a non-empty [n, 3] point set, got shape {tuple(points.shape)}")
    if isinstance(num_points, bool) or not isinstance(num_points, numbers.Integral) or num_points < 1:
        raise ValueError(f"num_points must be a positive integer, got {num_points!r}")
    count, num_points = points.shape[0], int(num_points)
    if seed is not None:
        index = np.random.default_rng(seed).choice(count, size=num_points, replace=num_points > count)
        return points[torch.from_numpy(np.sort(index))].to(torch.float32)
    if count > num_points:
        points = points[_farthest_point_indices(points, num_points)]
    elif count < num_points:
        points = points[torch.arange(num_points) % count]
    return points.to(torch.float32)


def _class_points(points: Any, num_points: int, class_id: int) -> Tensor:
    """One class's model points as ``[num_points, 3]`` float32, checked and resampled."""
    where = f"object_points for class {class_id}"
    if isinstance(points, Tensor):
        points = points.detach().cpu()
    try:
        points = torch.as_tensor(np.asarray(points, dtype=np.float64))
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{where} must be an [n, 3] array of points, got {type(points).__name__}") from exc
    if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] == 0:
        raise ValueError(
            f"{where} must be a non-empty [n, 3] array of points (metres), got shape {tuple(points.shape)}"
        )
    check_object_points(points, where=where)
    return resample_points(points, num_points)


def object_points_table(object_points: Any, num_classes: int, num_points: int) -> Tensor:
    """Per-class model points ``[num_classes, num_points, 3]``; row 0 (background) is zero.

    Args:
        object_points (Tensor, list or dict): a ``[num_classes, P, 3]`` tensor, a list of
            ``num_classes`` ``[n, 3]`` arrays (entry 0 may be None) or a dict
            ``{class_id: [n, 3] array}`` for ids ``1..num_classes-1``; metres, model frame.
        num_classes (int): classes including the background.
        num_points (int): points per class after :func:`resample_points`.

    Raises:
        TypeError, ValueError: naming the class and what was expected.
    """
    expected = (
        f"one point set per class for num_classes={num_classes} (class 0 is the background and is ignored): "
        f"a [{num_classes}, P, 3] tensor, a list of {num_classes} [n, 3] arrays (entry 0 may be None) or a "
        f"dict {{class_id: [n, 3] array}} for ids 1..{num_classes - 1}"
    )
    if isinstance(object_points, Mapping):
        ids = {int(k) for k in object_points}
        missing = sorted(set(range(1, num_classes)) - ids)
        extra = sorted(ids - set(range(1, num_classes)))
        if missing or extra:
            raise ValueError(
                f"object_points has class ids {sorted(ids)}; missing {missing}, unknown {extra}. Expected {expected}"
            )
        per_class = {int(k): v for k, v in object_points.items()}
    elif isinstance(object_points, (Tensor, np.ndarray, Sequence)):
        is_array = isinstance(object_points, (Tensor, np.ndarray))
        if is_array and (object_points.ndim != 3 or object_points.shape[-1] != 3):
            raise ValueError(
                f"object_points tensor must be [num_classes, P, 3], got shape {tuple(object_points.shape)}"
            )
        if len(object_points) != num_classes:
            raise ValueError(f"object_points has {len(object_points)} entries, but the model has {expected}")
        per_class = {k: object_points[k] for k in range(1, num_classes)}
    else:
        raise TypeError(
            f"object_points must be a tensor, a list or a dict, got {type(object_points).__name__}. Expected {expected}"
        )
    table = torch.zeros(num_classes, num_points, 3)
    for class_id, points in per_class.items():
        table[class_id] = _class_points(points, num_points, class_id)
    return table


def symmetric_class_mask(symmetric_classes: Any, num_classes: int) -> Tensor:
    """``[num_classes]`` bool, True at the ``symmetric_classes`` ids (object ids ``1..num_classes-1``)."""
    ids = [int(c) for c in symmetric_classes]
    bad = [c for c in ids if not 1 <= c < num_classes]
    if bad:
        raise ValueError(f"symmetric_classes {bad} are not object class ids 1..{num_classes - 1}")
    mask = torch.zeros(num_classes, dtype=torch.bool)
    mask[ids] = True
    return mask


def num_classes_of_points(object_points: Any) -> Optional[int]:
    """The class count that ``object_points`` implies (largest id + 1, or its length), or None."""
    if object_points is None:
        return None
    if isinstance(object_points, Mapping):
        return max(int(k) for k in object_points) + 1
    return len(object_points)
