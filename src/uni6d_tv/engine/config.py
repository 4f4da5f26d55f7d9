"""The training recipe and run controls, as one JSON-serialisable dataclass."""

from __future__ import annotations

import json
import math
import numbers
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple, Union

__all__ = ["TrainConfig", "OPTIMIZERS", "scaled_paper_schedule"]

#: The optimisers :class:`TrainConfig` can name.
OPTIMIZERS = ("sgd", "adamw")


def _check_finite_number(name: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"TrainConfig.{name} must be a number, got {value!r}")
    if not math.isfinite(value):
        raise ValueError(f"TrainConfig.{name} must be finite, got {value!r}")


@dataclass
class TrainConfig:
    """Everything :func:`uni6d_tv.engine.fit` needs besides the model and the data.

    The defaults are the Uni6D paper's recipe: SGD with momentum 0.9 and weight decay 1e-4,
    learning rate 0.0075 with a linear warm-up over 4 epochs, ×0.1 at epochs 15, 25 and 35 of
    40, and the RT-loss weight λ0 raised 1 → 5 → 10 → 20 over training.

    Every epoch count of the schedule (``warmup_epochs``, ``lr_milestones``,
    ``rt_weight_milestones``) is given on a ``schedule_epochs``-long scale and stretched to
    ``epochs``: with ``epochs=20`` they scale to 7.5, 12.5 and 17.5, rounded up to whole epochs,
    so the learning rate drops after 8, 13 and 18 epochs (the warm-up stays fractional). Set
    ``schedule_epochs = epochs`` to give them in real epochs.

    Args:
        epochs (int): number of training epochs.
        batch_size (int): images per batch and per process.
        workers (int): DataLoader worker processes (0 loads in the main process).
        optimizer (str): ``"sgd"`` (the paper's: SGD with ``momentum``) or ``"adamw"``
            (``torch.optim.AdamW``, which ignores ``momentum``).
        lr (float): peak learning rate for the whole batch (after warm-up).
        momentum (float): SGD momentum.
        weight_decay (float): weight decay (decoupled for AdamW).
        warmup_epochs (float): length of the linear warm-up, stepped per iteration.
        warmup_factor (float): learning-rate factor at the first iteration of the warm-up.
        lr_milestones (tuple[float, ...]): epochs at which the learning rate is multiplied by
            ``lr_gamma``.
        lr_gamma (float): the multiplicative learning-rate drop.
        rt_weights (tuple[float, ...]): the λ0 values (RT-loss weight), one per milestone.
        rt_weight_milestones (tuple[float, ...]): the epochs at which each ``rt_weights``
            value starts; the first must be 0. The weight is set through the model's
            ``set_loss_weights(rt=...)`` at the start of each epoch; models without that
            method are left alone.
        schedule_epochs (int): the length of the scale the schedule epochs are given on.
        aspect_ratio_group_factor (int): group images of similar aspect ratio into batches
            (torchvision's ``GroupedBatchSampler`` with ``2 * factor + 1`` bins); -1 disables.
        amp (bool): mixed precision (``torch.autocast`` + ``GradScaler``); only takes effect
            on CUDA.
        grad_clip_norm (float, optional): clip the gradient norm to this value.
        seed (int): seeds the initial RNG state, the data order and each sample's
            augmentation randomness.
        device (str): ``"auto"`` (CUDA when available, each process on its ``LOCAL_RANK``
            device), ``"cpu"``, ``"cuda"`` or ``"cuda:N"``.
        checkpoint_every_iters (int): also write the checkpoint every this many iterations
            within an epoch (0: only at epoch ends).
        eval_every_epochs (int): evaluate on the validation set every this many epochs and
            after the last (0 disables).
        log_every_iters (int): write an iteration record to the log every this many
            iterations.
        max_iters (int, optional): stop (with a checkpoint) once this many iterations have
            run in total; the run can be resumed later.
        progress (bool): show tqdm progress bars (rank 0 only).
        find_unused_parameters (bool): passed to ``DistributedDataParallel``; needed only by
            models whose forward leaves some parameters out of the loss.
    """

    epochs: int = 40
    batch_size: int = 2
    workers: int = 0
    optimizer: str = field(default="sgd", metadata={"choices": OPTIMIZERS})
    lr: float = 0.0075
    momentum: float = 0.9
    weight_decay: float = 1e-4
    warmup_epochs: float = 4.0
    warmup_factor: float = 1e-3
    lr_milestones: Tuple[float, ...] = (15, 25, 35)
    lr_gamma: float = 0.1
    rt_weights: Tuple[float, ...] = (1.0, 5.0, 10.0, 20.0)
    rt_weight_milestones: Tuple[float, ...] = (0, 15, 25, 35)
    schedule_epochs: int = 40
    aspect_ratio_group_factor: int = -1
    amp: bool = True
    grad_clip_norm: Optional[float] = None
    seed: int = 0
    device: str = "auto"
    checkpoint_every_iters: int = 0
    eval_every_epochs: int = 0
    log_every_iters: int = 1
    max_iters: Optional[int] = None
    progress: bool = True
    find_unused_parameters: bool = False

    # Fields that only steer a run; a resumed run may change them. The others define what is
    # trained and must match the checkpoint's.
    RUN_CONTROL_FIELDS = (
        "workers",
        "device",
        "checkpoint_every_iters",
        "eval_every_epochs",
        "log_every_iters",
        "max_iters",
        "progress",
        "find_unused_parameters",
    )

    def __post_init__(self):
        for name in ("lr_milestones", "rt_weights", "rt_weight_milestones"):
            values = getattr(self, name)
            if isinstance(values, (str, bytes)) or not isinstance(values, Iterable):
                raise TypeError(f"TrainConfig.{name} must be a list of numbers, got {values!r}")
            values = tuple(values)
            for value in values:
                _check_finite_number(name, value)
            setattr(self, name, tuple(float(x) for x in values))
        for name in ("lr", "momentum", "weight_decay", "warmup_epochs", "warmup_factor", "lr_gamma", "grad_clip_norm"):
            if not (name == "grad_clip_norm" and self.grad_clip_norm is None):
                _check_finite_number(name, getattr(self, name))
        for name in ("seed", "aspect_ratio_group_factor"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int):
                raise TypeError(f"TrainConfig.{name} must be an integer, got {value!r}")
        for name in ("amp", "progress", "find_unused_parameters"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"TrainConfig.{name} must be true or false, got {getattr(self, name)!r}")
        for name in ("optimizer", "device"):
            if not isinstance(getattr(self, name), str):
                raise TypeError(f"TrainConfig.{name} must be a string, got {getattr(self, name)!r}")
        positive_ints = ("epochs", "batch_size", "schedule_epochs", "log_every_iters")
        for name in positive_ints:
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"TrainConfig.{name} must be a positive integer, got {value!r}")
        for name in ("workers", "checkpoint_every_iters", "eval_every_epochs"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 0:
                raise ValueError(f"TrainConfig.{name} must be a non-negative integer, got {value!r}")
        if self.max_iters is not None and (not isinstance(self.max_iters, int) or self.max_iters < 1):
            raise ValueError(f"TrainConfig.max_iters must be None or a positive integer, got {self.max_iters!r}")
        if self.grad_clip_norm is not None and not self.grad_clip_norm > 0:
            raise ValueError(f"TrainConfig.grad_clip_norm must be None or positive, got {self.grad_clip_norm}")
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f"TrainConfig.optimizer must be one of {OPTIMIZERS}, got {self.optimizer!r}")
        if not self.lr > 0:
            raise ValueError(f"TrainConfig.lr must be positive, got {self.lr}")
        if self.warmup_epochs < 0 or not 0 < self.warmup_factor <= 1:
            raise ValueError(
                f"TrainConfig needs warmup_epochs >= 0 and 0 < warmup_factor <= 1, got "
                f"{self.warmup_epochs} and {self.warmup_factor}"
            )
        if len(self.rt_weights) != len(self.rt_weight_milestones) or not self.rt_weights:
            raise ValueError(
                f"TrainConfig.rt_weights {self.rt_weights} and rt_weight_milestones "
                f"{self.rt_weight_milestones} must be non-empty and of the same length"
            )
        if self.rt_weight_milestones[0] != 0:
            raise ValueError(
                f"TrainConfig.rt_weight_milestones must start at epoch 0, got {self.rt_weight_milestones}"
            )
        for name in ("lr_milestones", "rt_weight_milestones"):
            values = getattr(self, name)
            if list(values) != sorted(values):
                raise ValueError(f"TrainConfig.{name} must be increasing, got {values}")
        if self.device != "auto" and not (self.device == "cpu" or self.device.startswith("cuda")):
            raise ValueError(f"TrainConfig.device must be 'auto', 'cpu', 'cuda' or 'cuda:N', got {self.device!r}")

    # --- serialisation ------------------------------------------------------------------------
    def to_dict(self) -> Dict[str, Any]:
        d = asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @classmethod
    def from_dict(cls, d: Dict[str, Any]) -> "TrainConfig":
        if not isinstance(d, dict):
            raise TypeError(f"a TrainConfig is read from an object of its fields, got {type(d).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown TrainConfig fields {unknown}; known fields are {sorted(known)}")
        return cls(**d)

    def save(self, path: Union[str, Path]) -> None:
        """Write the config as JSON."""
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: Union[str, Path]) -> "TrainConfig":
        """Read a config written by :meth:`save`.

        Raises:
            FileNotFoundError: no such file.
            ValueError, TypeError: not JSON, or fields :class:`TrainConfig` refuses; the message
                names the file.
        """
        from ..datasets.files import read_json

        try:
            return cls.from_dict(read_json(Path(path), "training config"))
        except (TypeError, ValueError) as exc:
            if str(path) in str(exc):
                raise
            raise type(exc)(f"training config {path}: {exc}") from exc

    def recipe_differences(self, other: "TrainConfig") -> List[str]:
        """The fields (other than run controls) whose values differ, as ``"name: a != b"``."""
        out = []
        for f in fields(self):
            if f.name in self.RUN_CONTROL_FIELDS:
                continue
            a, b = getattr(self, f.name), getattr(other, f.name)
            if a != b:
                out.append(f"{f.name}: {a!r} != {b!r}")
        return out


def scaled_paper_schedule(epochs: int) -> Dict[str, Any]:
    """The paper's schedule shape compressed into ``epochs``, as :class:`TrainConfig` fields.

    A warm-up of at most one epoch, the learning rate ×0.1 at 75 % and 90 % of the run, and λ0
    raised 1 -> 5 -> 10 at the same points: λ0 rises only as the learning rate drops, as in the
    paper's recipe.
    """
    drops = (round(0.75 * epochs), round(0.9 * epochs))
    return dict(
        epochs=epochs, schedule_epochs=epochs, warmup_epochs=min(1.0, epochs / 10), lr_milestones=drops,
        rt_weights=(1.0, 5.0, 10.0), rt_weight_milestones=(0, *drops),
    )
