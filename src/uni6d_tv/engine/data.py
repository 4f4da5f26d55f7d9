"""Data loading for training: collate, reproducible sample randomness, batch samplers.

The data order of an epoch is a function of ``(seed, epoch)`` alone (a ``DistributedSampler``
with ``set_epoch``, also with a single process), and every sample's augmentation randomness is a
function of ``(seed, epoch, index)`` (:class:`SeededDataset`). Neither depends on the number of
workers or on where a run was interrupted, so a resumed run loads exactly the batches the
uninterrupted run would have loaded.
"""

from __future__ import annotations

import bisect
import contextlib
import math
import random
from typing import Any, Iterator, List, Optional, Sequence, Tuple

import numpy as np
import torch
from torch.utils.data import BatchSampler, DataLoader, Dataset, Sampler
from torch.utils.data.distributed import DistributedSampler

__all__ = [
    "collate_fn",
    "SeededDataset",
    "GroupedBatchSampler",
    "aspect_ratio_groups",
    "SkipBatches",
    "build_train_loader",
    "spread_frames",
]


def collate_fn(batch: Sequence[Optional[Tuple[Any, Any]]]) -> Tuple[Tuple[Any, ...], ...]:
    """torchvision's detection collate: ``[(img, tgt), ...]`` to ``((img, ...), (tgt, ...))``.

    ``None`` samples (frames a dataset with ``skip_bad_frames=True`` skipped) are left out; a
    batch of skipped frames only is ``((), ())``.
    """
    samples = [sample for sample in batch if sample is not None]
    return tuple(zip(*samples)) if samples else ((), ())


@contextlib.contextmanager
def _forked_rngs(seed: int):
    """Run the body with torch, numpy and Python RNGs seeded to ``seed``; restore them after."""
    torch_state, np_state, py_state = torch.get_rng_state(), np.random.get_state(), random.getstate()
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)
    try:
        yield
    finally:
        torch.set_rng_state(torch_state)
        np.random.set_state(np_state)
        random.setstate(py_state)


class SeededDataset(Dataset):
    """Wrap a dataset so each sample's randomness depends only on ``(seed, epoch, index)``.

    ``dataset[i]`` runs with the torch, numpy and Python RNGs seeded from the triple, and the
    caller's RNG states are restored afterwards, so random augmentations are reproducible
    across resumes and worker counts and leave the training loop's RNG alone.

    A frame the dataset skips as bad (``None``, see ``skip_bad_frames``) is replaced by the
    next good one, so every batch keeps its size and every epoch its number of steps.

    Args:
        dataset (Dataset): a map-style dataset.
        seed (int): the run's seed.
    """

    def __init__(self, dataset: Dataset, seed: int):
        self.dataset = dataset
        self.seed = int(seed)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int):
        sample_seed = ((self.seed * 1_000_003 + self.epoch) * 1_000_033 + int(index)) % 2**63
        with _forked_rngs(sample_seed):
            for offset in range(len(self.dataset)):
                sample = self.dataset[(int(index) + offset) % len(self.dataset)]
                if sample is not None:
                    return sample
        raise ValueError(f"every one of the {len(self.dataset)} frames of the training dataset is bad")


def aspect_ratio_groups(dataset: Dataset, factor: int) -> List[int]:
    """Group ids of the images' aspect ratios, binned log-uniformly as torchvision does.

    Uses ``dataset.get_height_and_width(i)`` when the dataset has it (fast), otherwise loads
    each sample and reads its image size.

    Args:
        dataset (Dataset): the (unwrapped) training dataset.
        factor (int): ``2 * factor + 1`` bins between aspect ratios 0.5 and 2.

    Returns:
        list[int]: one group id per image.
    """
    base = dataset.dataset if isinstance(dataset, SeededDataset) else dataset
    ratios = []
    for i in range(len(base)):
        if hasattr(base, "get_height_and_width"):
            height, width = base.get_height_and_width(i)
        else:
            height, width = base[i][0].shape[-2:]
        ratios.append(float(width) / float(height))
    bins = (2 ** np.linspace(-1, 1, 2 * factor + 1)).tolist() if factor > 0 else [1.0]
    return [bisect.bisect_right(bins, r) for r in ratios]


class GroupedBatchSampler(BatchSampler):
    """Batches of images from the same aspect-ratio group, in the order the sampler gives.

    Full batches are yielded as each group fills; the images left over at the end are batched
    together across groups. The number of batches is therefore always
    ``ceil(len(sampler) / batch_size)``, the same on every process of a distributed run.

    Args:
        sampler (Sampler): yields dataset indices.
        group_ids (list[int]): the group of each dataset index.
        batch_size (int): images per batch.
    """

    def __init__(self, sampler: Sampler, group_ids: Sequence[int], batch_size: int):
        self.sampler = sampler
        self.group_ids = list(group_ids)
        self.batch_size = int(batch_size)
        self.drop_last = False

    def __iter__(self) -> Iterator[List[int]]:
        buffers: dict = {}
        for index in self.sampler:
            buffer = buffers.setdefault(self.group_ids[index], [])
            buffer.append(index)
            if len(buffer) == self.batch_size:
                yield list(buffer)
                buffer.clear()
        leftovers = [i for group in sorted(buffers) for i in buffers[group]]
        for start in range(0, len(leftovers), self.batch_size):
            yield leftovers[start : start + self.batch_size]

    def __len__(self) -> int:
        return math.ceil(len(self.sampler) / self.batch_size)


class SkipBatches(Sampler):
    """A batch sampler without its first ``skip`` batches (indices only: nothing is loaded)."""

    def __init__(self, batch_sampler: Sampler, skip: int):
        self.batch_sampler = batch_sampler
        self.skip = int(skip)

    def __iter__(self) -> Iterator[List[int]]:
        for i, batch in enumerate(self.batch_sampler):
            if i >= self.skip:
                yield batch

    def __len__(self) -> int:
        return max(0, len(self.batch_sampler) - self.skip)


def build_train_loader(
    dataset: SeededDataset,
    *,
    batch_size: int,
    workers: int,
    seed: int,
    epoch: int,
    num_replicas: int = 1,
    rank: int = 0,
    group_ids: Optional[Sequence[int]] = None,
    skip_batches: int = 0,
) -> DataLoader:
    """The loader of one epoch, its order fixed by ``(seed, epoch)``.

    Args:
        dataset (SeededDataset): the wrapped training set.
        batch_size (int): images per batch and process.
        workers (int): DataLoader workers.
        seed (int): the run's seed.
        epoch (int): the 0-based epoch (sets the shuffle and sample seeds).
        num_replicas (int): processes of a distributed run.
        rank (int): this process's rank.
        group_ids (list[int], optional): aspect-ratio groups; ``None`` batches in sampler order.
        skip_batches (int): batches already done in this epoch (when resuming).

    Returns:
        DataLoader: yields ``(images, targets)`` tuples.
    """
    dataset.set_epoch(epoch)
    sampler = DistributedSampler(dataset, num_replicas=num_replicas, rank=rank, shuffle=True, seed=seed)
    sampler.set_epoch(epoch)
    if group_ids is not None:
        batch_sampler: Sampler = GroupedBatchSampler(sampler, group_ids, batch_size)
    else:
        batch_sampler = BatchSampler(sampler, batch_size, drop_last=False)
    if skip_batches:
        batch_sampler = SkipBatches(batch_sampler, skip_batches)
    # the loader's own generator keeps iterator creation from drawing on the global RNG, which
    # would shift the training randomness of a resumed run
    generator = torch.Generator().manual_seed(seed * 1_000_003 + epoch)
    return DataLoader(
        dataset, batch_sampler=batch_sampler, num_workers=workers, collate_fn=collate_fn, generator=generator
    )


def spread_frames(dataset: Dataset, count: int) -> Iterator[Any]:
    """The frames of ``count`` samples spread evenly over ``dataset`` (all of a smaller one),
    e.g. for :meth:`~uni6d_tv.frame.ChannelConfig.from_frames`."""
    indices = sorted({round(i * (len(dataset) - 1) / max(count - 1, 1)) for i in range(count)})
    samples = (dataset[i] for i in indices)
    return (sample[0] for sample in samples if sample is not None)  # None: a frame skipped as bad
