"""The optimiser, the learning-rate schedule (per-iteration warm-up, then steps) and the λ0 schedule."""

from __future__ import annotations

import bisect
import math
from typing import List

import torch
from torch.optim.lr_scheduler import ChainedScheduler, LinearLR, LRScheduler, MultiStepLR

from .config import TrainConfig

__all__ = ["build_optimizer", "scaled_epoch", "lr_milestone_iters", "warmup_iters", "build_lr_scheduler", "rt_weight_at"]


def build_optimizer(params, config: TrainConfig) -> torch.optim.Optimizer:
    """The optimiser ``config.optimizer`` names, over ``params``, at ``config.lr``.

    Args:
        params (iterable of Parameter): the trainable parameters.
        config (TrainConfig): ``optimizer``, ``lr``, ``momentum`` (SGD only), ``weight_decay``.
    """
    if config.optimizer == "adamw":
        return torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay)
    return torch.optim.SGD(params, lr=config.lr, momentum=config.momentum, weight_decay=config.weight_decay)


def scaled_epoch(epoch: float, config: TrainConfig) -> float:
    """An epoch on the ``config.schedule_epochs`` scale, stretched to ``config.epochs``."""
    return epoch * config.epochs / config.schedule_epochs


def _whole_epoch(epoch: float, config: TrainConfig) -> int:
    # rounded up, so a short run never drops the learning rate (or raises λ0) earlier, as a
    # fraction of training, than the paper's 40-epoch schedule does
    return math.ceil(scaled_epoch(epoch, config) - 1e-9)


def warmup_iters(config: TrainConfig, iters_per_epoch: int) -> int:
    """Number of warm-up iterations (at least 1, so the scheduler is well defined)."""
    return max(1, math.floor(scaled_epoch(config.warmup_epochs, config) * iters_per_epoch + 0.5))


def lr_milestone_iters(config: TrainConfig, iters_per_epoch: int) -> List[int]:
    """The iterations at which the learning rate drops: scaled milestones, rounded up to epochs."""
    return [_whole_epoch(m, config) * iters_per_epoch for m in config.lr_milestones]


def build_lr_scheduler(optimizer: torch.optim.Optimizer, config: TrainConfig, iters_per_epoch: int) -> LRScheduler:
    """A scheduler stepped once per iteration: linear warm-up times a multi-step decay.

    Args:
        optimizer (Optimizer): the optimiser whose learning rates it drives.
        config (TrainConfig): warm-up and milestones (see :class:`TrainConfig`).
        iters_per_epoch (int): batches per epoch (per process).

    Returns:
        LRScheduler: ``ChainedScheduler(LinearLR, MultiStepLR)``; its ``state_dict`` holds both.
    """
    if iters_per_epoch < 1:
        raise ValueError(f"iters_per_epoch must be positive, got {iters_per_epoch}")
    warmup = LinearLR(
        optimizer,
        start_factor=config.warmup_factor if config.warmup_epochs > 0 else 1.0,
        end_factor=1.0,
        total_iters=warmup_iters(config, iters_per_epoch),
    )
    steps = MultiStepLR(optimizer, milestones=lr_milestone_iters(config, iters_per_epoch), gamma=config.lr_gamma)
    return ChainedScheduler([warmup, steps], optimizer=optimizer)


def rt_weight_at(epoch: int, config: TrainConfig) -> float:
    """λ0, the RT-loss weight, for a (0-based) epoch.

    The value of the last ``rt_weight_milestones`` entry whose scaled epoch, rounded to a whole
    epoch (rounded up), is at or before ``epoch``.
    """
    starts = [_whole_epoch(m, config) for m in config.rt_weight_milestones]
    return config.rt_weights[max(0, bisect.bisect_right(starts, epoch) - 1)]
