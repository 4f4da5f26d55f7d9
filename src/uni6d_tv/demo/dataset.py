"""The demo's datasets, decoded once and kept in memory: :class:`InMemoryDataset`."""

from __future__ import annotations

from typing import Any, Dict, List, Tuple

from torch import Tensor
from torch.utils.data import DataLoader, Dataset

from ..engine.data import collate_fn

__all__ = ["InMemoryDataset"]


class InMemoryDataset:
    """Every sample of a dataset, loaded once (with ``workers`` processes) and kept in memory.

    A map-style dataset (``len`` and indexing), as ``torch.utils.data.DataLoader`` takes.

    The demo's images are small and few, and its training runs many epochs over them, so
    decoding the PNGs and rendering the object coordinates once saves that work every epoch.

    Args:
        dataset (Dataset): the map-style dataset to load.
        workers (int): DataLoader processes for the one pass.
    """

    def __init__(self, dataset: Dataset, *, workers: int = 0):
        loader = DataLoader(dataset, batch_size=1, num_workers=workers, collate_fn=collate_fn)
        self.samples: List[Tuple[Tensor, Dict[str, Any]]] = [(frames[0], targets[0]) for frames, targets in loader]

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, index: int) -> Tuple[Tensor, Dict[str, Any]]:
        return self.samples[index]
