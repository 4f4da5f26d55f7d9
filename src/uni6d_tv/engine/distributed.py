"""This process's place in a ``torchrun`` run, its device, and losses averaged over processes.

``fit`` reads ``RANK``, ``WORLD_SIZE`` and ``LOCAL_RANK`` through :meth:`DistributedContext.from_env`
and joins the process group (NCCL on CUDA, gloo on CPU); a one-process run needs none of it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Dict, Mapping

import torch
import torch.distributed as dist
from torch import Tensor

from .config import TrainConfig

__all__ = ["DistributedContext", "training_device", "reduce_losses"]


@dataclass
class DistributedContext:
    """This process's place in a (possibly one-process) run."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    owns_group: bool = False

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @classmethod
    def from_env(cls, device_type: str) -> "DistributedContext":
        """Join the process group ``torchrun`` describes in ``RANK``/``WORLD_SIZE``/``LOCAL_RANK``."""
        if dist.is_available() and dist.is_initialized():
            return cls(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", 0)), False)
        world_size = int(os.environ.get("WORLD_SIZE", 1))
        if world_size <= 1:
            return cls()
        for name in ("RANK", "MASTER_ADDR", "MASTER_PORT"):
            if name not in os.environ:
                raise RuntimeError(
                    f"WORLD_SIZE={world_size} but {name} is not set: launch distributed runs with torchrun"
                )
        backend = "nccl" if device_type == "cuda" else "gloo"
        dist.init_process_group(backend=backend, init_method="env://")
        return cls(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", 0)), True)

    def close(self) -> None:
        if self.owns_group and dist.is_initialized():
            dist.destroy_process_group()


def training_device(config: TrainConfig) -> torch.device:
    if config.device == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
        return torch.device("cpu")
    device = torch.device(config.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"TrainConfig.device={config.device!r} but CUDA is not available; use 'cpu' or 'auto'")
    if device.type == "cuda" and device.index is None:
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
    return device


def reduce_losses(loss_dict: Mapping[str, Tensor], ctx: DistributedContext) -> Dict[str, float]:
    """Loss values averaged over processes, as floats, plus their sum under ``"loss"``."""
    names = sorted(loss_dict)
    values = torch.stack([loss_dict[k].detach().float() for k in names])
    if ctx.distributed:
        dist.all_reduce(values)
        values /= ctx.world_size
    out = dict(zip(names, values.tolist()))
    out["loss"] = float(sum(out.values()))
    return out
