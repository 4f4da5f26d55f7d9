"""What differs between devices when timing or copying: the one place that asks whether a device is CUDA.

Every other function takes the device as a parameter and runs the same code on any device, so
the CPU tests reach the code that a GPU runs.
"""

from __future__ import annotations

from typing import Any, Mapping

import torch
from torch import Tensor

__all__ = ["synchronize", "to_device"]


def synchronize(device: torch.device) -> None:
    """Wait for the device's queued work (``torch.cuda.synchronize``) before reading a clock;
    a no-op off CUDA, where every operation has finished when it returns.

    Args:
        device (torch.device): the device the timed work ran on.
    """
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def to_device(obj: Any, device: torch.device) -> Any:
    """Copy the tensors of a nested structure (tensors, mappings, lists, tuples) to ``device``.

    The copies are ``non_blocking``: from pinned host memory to a GPU they overlap with the
    work already queued; elsewhere they are ordinary copies. Other values are returned as they
    are; mappings come back as dicts.

    Args:
        obj (Any): a tensor, or a mapping, list or tuple holding them.
        device (torch.device): where to.

    Returns:
        Any: the same structure with its tensors on ``device``.
    """
    if isinstance(obj, Tensor):
        return obj.to(device, non_blocking=True)
    if isinstance(obj, Mapping):
        return {k: to_device(v, device) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(to_device(v, device) for v in obj)
    return obj
