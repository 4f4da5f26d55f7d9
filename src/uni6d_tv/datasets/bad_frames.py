"""Skipping the frames a dataset cannot load, counted across DataLoader worker processes."""

from __future__ import annotations

import warnings
from typing import Any, Callable, List

import torch

__all__ = ["BadFrameSkipper"]


class BadFrameSkipper:
    """Loads samples, turning a bad frame into ``None`` with a warning, and counts them.

    A frame is bad when loading it raises ``ValueError`` or ``FileNotFoundError`` (a
    missing or unreadable file, an all-zero depth image, depth in the wrong unit, ...). Which
    frames were skipped is kept in a shared-memory flag per frame, so the counts that
    DataLoader worker processes find are seen by the process that made the dataset.

    Args:
        size (int): the number of frames.
    """

    def __init__(self, size: int):
        self._flags = torch.zeros(size, dtype=torch.bool).share_memory_()

    def load(self, index: int, load: Callable[[int], Any], describe: Callable[[int], str]) -> Any:
        """``load(index)``, or ``None`` when it fails on bad data (warned once per frame)."""
        try:
            return load(index)
        except (ValueError, FileNotFoundError) as exc:
            if not self._flags[index]:
                self._flags[index] = True
                warnings.warn(f"skipping bad frame {describe(index)}: {exc}", stacklevel=3)
            return None

    @property
    def skipped(self) -> List[int]:
        """Indices of the frames skipped so far, in any process."""
        return torch.nonzero(self._flags).flatten().tolist()
