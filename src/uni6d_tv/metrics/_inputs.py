"""Reading what the evaluators are given: the per-image dicts of a detection model's outputs and targets."""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import torch
from torch import Tensor

# each per-instance key: its shape after the leading N (None: any), and how the messages write it
_INSTANCE_SHAPES = {
    "boxes": ((4,), "[N, 4] (x1, y1, x2, y2)"),
    "labels": ((), "[N]"),
    "scores": ((), "[N]"),
    "rotations": ((3, 3), "[N, 3, 3]"),
    "translations": ((3,), "[N, 3] (metres)"),
    "masks": (None, "[N, H, W] (predictions also [N, 1, H, W])"),
}


def check_instances(instances: Mapping[str, Tensor], keys: Sequence[str], what: str) -> int:
    """Check one prediction or target dict of per-instance tensors; returns its number of instances ``N``.

    Args:
        instances (Mapping[str, Tensor]): the dict (other keys than ``keys`` are not looked at).
        keys (Sequence[str]): the keys it needs, of ``boxes``, ``labels``, ``scores``,
            ``rotations``, ``translations``, ``masks``; ``N`` is the length of the first.
        what (str): how the messages name the dict, e.g. ``"predictions[0]"``.

    Raises:
        TypeError: if ``instances`` is not a mapping or a value is not a tensor.
        ValueError: on a missing key, a shape that is not ``N`` rows of the key's shape, or
            floating-point labels.
    """
    if not isinstance(instances, Mapping):
        raise TypeError(f"{what} must be a dict of tensors, got {type(instances).__name__}")
    missing = [key for key in keys if key not in instances]
    if missing:
        raise ValueError(f"{what} lacks the key(s) {missing}; it has {sorted(instances)} and needs {list(keys)}")
    for key in keys:
        if not isinstance(instances[key], Tensor):
            raise TypeError(f"{what}['{key}'] must be a torch.Tensor, got {type(instances[key]).__name__}")
    first = instances[keys[0]]
    n = first.shape[0] if first.ndim else -1
    for key in keys:
        shape, written = _INSTANCE_SHAPES[key]
        value = instances[key]
        if value.shape[:1] != (n,) or (shape is not None and tuple(value.shape[1:]) != shape):
            count = f" with N = {n}" if n >= 0 else ""
            layout = ", ".join(f"{k} {_INSTANCE_SHAPES[k][1]}" for k in keys)
            got = ", ".join(f"{k} {tuple(instances[k].shape)}" for k in keys)
            raise ValueError(
                f"{what}['{key}'] must be {written}{count}, one entry per instance: {what} must hold {layout}; "
                f"got {got}"
            )
    if "labels" in keys and instances["labels"].is_floating_point():
        raise ValueError(f"{what}['labels'] must be integer class ids, got dtype {instances['labels'].dtype}")
    return n


def image_id_of(target: Mapping[str, Any], fallback: int) -> int:
    """A target's ``image_id`` (an int or a one-element integer tensor), else ``fallback``."""
    if "image_id" not in target:
        return fallback
    image_id = torch.as_tensor(target["image_id"])
    if image_id.numel() != 1 or image_id.is_floating_point():
        raise ValueError(f"target['image_id'] must be one integer, got {target['image_id']!r}")
    return int(image_id)
