"""The training loop: ``train_one_epoch`` and ``fit`` (single process, DDP, AMP, resume).

Works with any torchvision-style detection model: in train mode ``model(images, targets)``
returns a dict of losses, in eval mode ``model(images)`` a list of per-image dicts. Models with a
``set_loss_weights(rt=...)`` method (Uni6D) get the λ0 schedule.

Multi-GPU and multi-node runs use ``torchrun``: ``fit`` reads ``RANK``, ``WORLD_SIZE`` and
``LOCAL_RANK``, joins the process group (NCCL on CUDA, gloo on CPU), wraps the model in
``DistributedDataParallel`` and shards each epoch with a ``DistributedSampler``. Only rank 0
writes checkpoints and logs.
"""

from __future__ import annotations

import contextlib
import functools
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, Iterator, List, Mapping, Optional, Union

import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import Dataset
from tqdm.auto import tqdm

from .checkpoint import (
    CHECKPOINT_FORMAT,
    check_writable_dir,
    load_checkpoint,
    load_state,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from .config import TrainConfig
from .data import SeededDataset, aspect_ratio_groups, build_train_loader
from .device import to_device
from .distributed import DistributedContext, reduce_losses, training_device
from .model_spec import ModelSpec, to_storable
from .run_lock import run_lock
from .schedule import build_lr_scheduler, build_optimizer, rt_weight_at

__all__ = ["FitResult", "train_one_epoch", "fit", "CHECKPOINT_NAME", "LOG_NAME"]

CHECKPOINT_NAME = "last.pt"
LOG_NAME = "log.jsonl"

# (model, val_dataset, device) -> {metric name: value}
Evaluator = Callable[[nn.Module, Dataset, torch.device], Mapping[str, float]]
# (iteration done in this epoch, 1-based; reduced float losses, with "loss" their sum) -> stop?
IterationHook = Callable[[int, Dict[str, float]], bool]


# --- one epoch -------------------------------------------------------------------------------


def train_one_epoch(
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    data_loader: Iterable,
    device: torch.device,
    *,
    lr_scheduler: Optional[torch.optim.lr_scheduler.LRScheduler] = None,
    scaler: Optional[torch.amp.GradScaler] = None,
    grad_clip_norm: Optional[float] = None,
    start_iter: int = 0,
    iteration_hook: Optional[IterationHook] = None,
    progress: bool = False,
    description: str = "train",
    distributed: Optional[DistributedContext] = None,
) -> Dict[str, float]:
    """Train for one pass over ``data_loader``, torchvision-reference style.

    Args:
        model (nn.Module): a detection model (or its DDP wrapper) in train mode.
        optimizer (Optimizer): its optimiser.
        data_loader (iterable): yields ``(images, targets)`` tuples of per-image tensors/dicts.
        device (torch.device): where to run.
        lr_scheduler (LRScheduler, optional): stepped after every iteration.
        scaler (GradScaler, optional): AMP gradient scaler; autocast is on when it is enabled.
        grad_clip_norm (float, optional): clip the total gradient norm.
        start_iter (int): iterations of this epoch already done (when resuming; the loader
            must already skip them). Only used to number iterations and the progress bar.
        iteration_hook (callable, optional): called after each step with the 1-based iteration
            within the epoch and the process-averaged float losses (``"loss"`` is their sum);
            returning True stops the epoch there.
        progress (bool): show a tqdm bar.
        description (str): the bar's label.
        distributed (DistributedContext, optional): averages the logged losses over processes.

    Returns:
        dict[str, float]: mean of each loss over the iterations run, ``"iterations"`` and
        ``"instances"`` (the object instances, ``labels``, of this process's targets; None
        when no target has ``labels``).

    Raises:
        FloatingPointError: if the loss is not finite (on every process at once).
    """
    ctx = distributed or DistributedContext()
    model.train()
    use_amp = scaler is not None and scaler.is_enabled()
    total = start_iter + len(data_loader) if hasattr(data_loader, "__len__") else None
    sums: Dict[str, float] = {}
    done, instances = 0, None
    bar = tqdm(total=total, initial=start_iter, desc=description, disable=not progress, dynamic_ncols=True)
    try:
        for iteration, (images, targets) in enumerate(data_loader, start=start_iter + 1):
            images, targets = list(to_device(images, device)), list(to_device(targets, device))
            with torch.autocast(device_type=device.type, enabled=use_amp):
                loss_dict = model(images, targets)
                loss = sum(loss_dict.values())
            logged = reduce_losses(loss_dict, ctx)
            if not math.isfinite(logged["loss"]):
                raise FloatingPointError(
                    f"training loss is {logged['loss']} at iteration {iteration} ({description}): "
                    f"{ {k: v for k, v in logged.items() if k != 'loss'} }. Lower the learning rate or "
                    "check the targets"
                )
            optimizer.zero_grad(set_to_none=True)
            if use_amp:
                scaler.scale(loss).backward()
                if grad_clip_norm is not None:
                    scaler.unscale_(optimizer)
                    nn.utils.clip_grad_norm_(model.parameters(), grad_clip_norm)
                scaler.step(optimizer)
                scaler.update()
            else:
                loss.backward()
                if grad_clip_norm is not None:
                    nn.utils.clip_grad_norm_(model.parameters(), grad_clip_norm)
                optimizer.step()
            if lr_scheduler is not None:
                lr_scheduler.step()
            done += 1
            labelled = [target["labels"] for target in targets if isinstance(target, Mapping) and "labels" in target]
            if labelled:
                instances = (instances or 0) + sum(len(labels) for labels in labelled)
            for k, v in logged.items():
                sums[k] = sums.get(k, 0.0) + v
            bar.update(1)
            bar.set_postfix(loss=f"{logged['loss']:.4f}", lr=f"{optimizer.param_groups[0]['lr']:.2e}")
            if iteration_hook is not None and iteration_hook(iteration, logged):
                break
    finally:
        bar.close()
    means = {k: v / max(done, 1) for k, v in sums.items()}
    means["iterations"] = done
    means["instances"] = instances
    return means


# --- fit -------------------------------------------------------------------------------------


@dataclass
class FitResult:
    """What :func:`fit` did.

    Attributes:
        checkpoint (Path): the last checkpoint written.
        epochs_done (int): completed epochs.
        global_step (int): optimiser steps taken in total.
        stopped_early (bool): whether ``max_iters`` (or a hook) stopped the run before its end.
        history (list[dict]): one record per completed epoch (mean losses, learning rate and
            evaluation metrics), as written to the log.
    """

    checkpoint: Path
    epochs_done: int
    global_step: int
    stopped_early: bool
    history: List[Dict[str, Any]] = field(default_factory=list)


class _JsonLog:
    """Appends one JSON object per line; a no-op off rank 0."""

    def __init__(self, path: Path, enabled: bool):
        self.path, self.enabled = path, enabled

    def write(self, record: Mapping[str, Any]) -> None:
        if self.enabled:
            try:
                with self.path.open("a") as f:
                    f.write(json.dumps(record) + "\n")
            except OSError as exc:  # e.g. a full disk: name the log
                raise OSError(exc.errno, exc.strerror or str(exc), str(self.path)) from exc

    def drop_after(self, step: int) -> None:
        """Forget records past ``step``: a resumed run redoes those iterations and logs them again."""
        if not (self.enabled and self.path.is_file()):
            return
        lines = self.path.read_text().splitlines()
        kept = [line for line in lines if _step_of(line) <= step]
        if len(kept) != len(lines):
            tmp = self.path.with_name(f".{self.path.name}.tmp")
            tmp.write_text("".join(line + "\n" for line in kept))
            os.replace(tmp, self.path)


def _step_of(line: str) -> float:
    """A log line's step; a line cut short by a killed run counts as past every checkpoint."""
    try:
        return json.loads(line).get("step", 0)
    except json.JSONDecodeError:
        return math.inf


def _check_dataset(dataset: Any, name: str) -> None:
    try:
        size = len(dataset)
    except TypeError as exc:
        raise TypeError(f"{name} must be a map-style dataset with __len__ and __getitem__") from exc
    if size == 0:
        raise ValueError(f"{name} is empty: expected at least one (image, target) sample")


def fit(
    model: nn.Module,
    train_dataset: Dataset,
    config: Optional[TrainConfig] = None,
    *,
    out_dir: Union[str, os.PathLike],
    val_dataset: Optional[Dataset] = None,
    evaluator: Optional[Evaluator] = None,
    model_spec: Optional[ModelSpec] = None,
    metadata: Optional[Mapping[str, Any]] = None,
    resume: Union[bool, str, os.PathLike] = False,
) -> FitResult:
    """Train a detection model with the Uni6D recipe, resumably.

    Writes ``out_dir/last.pt`` atomically at every epoch end (and every
    ``config.checkpoint_every_iters`` iterations), ``out_dir/log.jsonl`` (one JSON record per
    logged iteration, epoch and evaluation) and ``out_dir/config.json``.

    Args:
        model (nn.Module): a torchvision-style detection model (e.g. ``uni6d_resnet18_fpn()``).
        train_dataset (Dataset): map-style, yielding ``(image, target)``.
        config (TrainConfig, optional): recipe and run controls; defaults to the paper's.
        out_dir (str or PathLike): run folder; created if needed, checked for write access
            before anything runs.
        val_dataset (Dataset, optional): evaluated every ``config.eval_every_epochs`` epochs.
        evaluator (callable, optional): ``evaluator(model, val_dataset, device) -> {name: value}``
            for the periodic evaluation (rank 0 only; the model is in eval mode). Required when
            ``val_dataset`` is given and ``eval_every_epochs > 0``.
        model_spec (ModelSpec, optional): how to rebuild ``model``; stored in the checkpoint so
            ``uni6d eval`` / ``predict`` and :func:`~uni6d_tv.engine.load_model` can rebuild it.
        metadata (dict, optional): anything else to keep in the checkpoint under
            ``"metadata"`` (tensors, numbers, strings, lists, dicts), e.g. class names.
        resume (bool or path): ``True`` resumes from ``out_dir/last.pt``, a path from that file.
            The checkpoint's recipe must equal ``config`` except for run controls
            (:attr:`TrainConfig.RUN_CONTROL_FIELDS`), and its model spec ``model_spec``.

    Returns:
        FitResult: the last checkpoint, progress counters and the per-epoch history.

    Raises:
        ValueError: an empty dataset, a resume checkpoint of another recipe or architecture, a
            CUDA device where CUDA is not available, or an epoch whose targets hold no object.
        FileNotFoundError: ``resume`` without a checkpoint to resume from.
        PermissionError, NotADirectoryError: an output folder that cannot be written.
        FileExistsError: another run is writing into ``out_dir`` (its lock file,
            ``out_dir/train.lock``, names the process; see :func:`~uni6d_tv.engine.run_lock.run_lock`).
        FloatingPointError: a non-finite loss; the message says which checkpoint, if any, holds
            the last good state.
    """
    config = config if config is not None else TrainConfig()
    if not isinstance(config, TrainConfig):
        raise TypeError(f"config must be a TrainConfig, got {type(config).__name__}")
    out_dir = check_writable_dir(out_dir, what="training output folder")
    _check_dataset(train_dataset, "train_dataset")
    if val_dataset is not None and config.eval_every_epochs > 0:
        _check_dataset(val_dataset, "val_dataset")
        if evaluator is None:
            raise ValueError("val_dataset with eval_every_epochs > 0 needs an evaluator(model, dataset, device)")
    ckpt = _resume_checkpoint(resume, out_dir, config, model_spec)

    device = training_device(config)
    ctx = DistributedContext.from_env(device.type)
    try:
        with run_lock(out_dir) if ctx.is_main else contextlib.nullcontext():
            trainer = _Trainer(
                model, train_dataset, config, out_dir, model_spec=model_spec, metadata=metadata, ckpt=ckpt,
                device=device, ctx=ctx,
            )  # fmt: skip
            return trainer.run(val_dataset, evaluator)
    finally:
        ctx.close()


def _resume_checkpoint(
    resume: Union[bool, str, os.PathLike], out_dir: Path, config: TrainConfig, model_spec: Optional[ModelSpec]
) -> Optional[Dict[str, Any]]:
    if resume is False or resume is None:
        return None
    path = out_dir / CHECKPOINT_NAME if resume is True else Path(resume)
    if not path.is_file():
        raise FileNotFoundError(f"cannot resume: no checkpoint at {path} (start without resume to train afresh)")
    ckpt = load_checkpoint(path)
    if "optimizer" not in ckpt or "config" not in ckpt:
        raise ValueError(f"{path} holds model weights only (no optimiser state): it cannot be resumed")
    diff = TrainConfig.from_dict(ckpt["config"]).recipe_differences(config)
    if diff:
        raise ValueError(
            f"cannot resume from {path}: its training recipe differs from this one ({'; '.join(diff)}). "
            "Resume with the same settings, or train into a new output folder."
        )
    if model_spec is not None and ckpt["model_spec"] is not None:
        diff = ModelSpec.from_dict(ckpt["model_spec"]).differences(model_spec)
        if diff:
            raise ValueError(f"cannot resume from {path}: it holds another model ({'; '.join(diff)})")
    return ckpt


class _Trainer:
    """One run of :func:`fit`: the model and its optimiser, scheduler and scaler, the run's
    counters, and the steps of an epoch (train, log, checkpoint, evaluate).

    Built from a resume checkpoint ``ckpt``, it continues where that run stopped.
    """

    def __init__(
        self,
        model: nn.Module,
        train_dataset: Dataset,
        config: TrainConfig,
        out_dir: Path,
        *,
        model_spec: Optional[ModelSpec],
        metadata: Optional[Mapping[str, Any]],
        ckpt: Optional[Dict[str, Any]],
        device: torch.device,
        ctx: DistributedContext,
    ):
        self.config, self.model_spec, self.device, self.ctx = config, model_spec, device, ctx
        self.stored_metadata = to_storable(dict(metadata or {}))
        if ctx.is_main:
            out_dir.mkdir(parents=True, exist_ok=True)
            config.save(out_dir / "config.json")
            for stale in out_dir.glob(f".{CHECKPOINT_NAME}.*.tmp"):  # left by a run killed while saving
                stale.unlink()
        self.log = _JsonLog(out_dir / LOG_NAME, ctx.is_main)
        if ckpt is not None:
            self.log.drop_after(ckpt["global_step"])
        self.ckpt_path = out_dir / CHECKPOINT_NAME

        if ckpt is None:
            torch.manual_seed(config.seed)
        model.to(device)
        self.base_model = model
        self.model = model
        if ctx.distributed:
            self.model = nn.parallel.DistributedDataParallel(
                model,
                device_ids=[device.index] if device.type == "cuda" else None,
                find_unused_parameters=config.find_unused_parameters,
            )
        params = [p for p in model.parameters() if p.requires_grad]
        self.optimizer = build_optimizer(params, config)
        self.seeded = SeededDataset(train_dataset, config.seed)
        self.group_ids = (
            aspect_ratio_groups(train_dataset, config.aspect_ratio_group_factor)
            if config.aspect_ratio_group_factor >= 0
            else None
        )
        self.iters_per_epoch = len(self.loader(0, 0))
        self.lr_scheduler = build_lr_scheduler(self.optimizer, config, self.iters_per_epoch)
        self.scaler = torch.amp.GradScaler(device.type, enabled=config.amp and device.type == "cuda")

        self.start_epoch, self.start_iter, self.global_step = 0, 0, 0
        # running loss sums of the epoch in progress, checkpointed so a resumed epoch's means
        # cover the iterations done before the interruption too
        self.epoch_sums: Dict[str, float] = {}
        if ckpt is not None:
            load_state(model, ckpt["model"], source=str(self.ckpt_path), arch=model_spec.arch if model_spec else None)
            self.optimizer.load_state_dict(ckpt["optimizer"])
            self.lr_scheduler.load_state_dict(ckpt["lr_scheduler"])
            self.scaler.load_state_dict(ckpt["scaler"])
            self.start_epoch, self.start_iter, self.global_step = ckpt["epoch"], ckpt["iteration"], ckpt["global_step"]
            set_rng_state(ckpt["rng"])
            self.epoch_sums = dict(ckpt.get("epoch_loss_sums", {}))
        # the global step the checkpoint file holds, for the message of a diverging loss
        self.saved_step: Optional[int] = ckpt["global_step"] if ckpt is not None else None

    def loader(self, epoch: int, skip: int):
        """Epoch ``epoch``'s training batches, the first ``skip`` left out (a resumed epoch)."""
        config = self.config
        return build_train_loader(
            self.seeded,
            batch_size=config.batch_size,
            workers=config.workers,
            seed=config.seed,
            epoch=epoch,
            num_replicas=self.ctx.world_size,
            rank=self.ctx.rank,
            group_ids=self.group_ids,
            skip_batches=skip,
        )

    def write_checkpoint(self, epoch: int, iteration: int) -> None:
        """Save the state after ``iteration`` of ``epoch`` (an epoch's last: the next epoch's start).

        Raises:
            FloatingPointError: the weights are no longer finite (a step with a finite loss can
                still overflow them); nothing is written, so the checkpoint keeps the last good state.
        """
        broken = next(
            (name for name, value in self.base_model.state_dict().items()
             if value.is_floating_point() and not bool(torch.isfinite(value).all())),
            None,
        )  # fmt: skip
        if broken is not None:
            raise FloatingPointError(
                f"the weights are not finite after step {self.global_step} ({broken} holds NaN or inf): training "
                "diverged. Lower the learning rate or check the targets"
            )
        self.saved_step = self.global_step
        if iteration == self.iters_per_epoch:
            epoch, iteration = epoch + 1, 0
        if self.ctx.is_main:
            save_checkpoint(
                {
                    "format": CHECKPOINT_FORMAT,
                    "model_spec": self.model_spec.to_dict() if self.model_spec is not None else None,
                    "metadata": self.stored_metadata,
                    "model": self.base_model.state_dict(),
                    "optimizer": self.optimizer.state_dict(),
                    "lr_scheduler": self.lr_scheduler.state_dict(),
                    "scaler": self.scaler.state_dict(),
                    "epoch": epoch,
                    "iteration": iteration,
                    "global_step": self.global_step,
                    "epoch_loss_sums": dict(self.epoch_sums) if iteration else {},
                    "config": self.config.to_dict(),
                    "rng": rng_state(),
                },
                self.ckpt_path,
            )

    def after_iteration(self, epoch: int, iteration: int, losses: Dict[str, float]) -> bool:
        """Count, log and checkpoint one training step; whether ``max_iters`` stops the run."""
        config = self.config
        self.global_step += 1
        for k, v in losses.items():
            self.epoch_sums[k] = self.epoch_sums.get(k, 0.0) + v
        if iteration % config.log_every_iters == 0:
            self.log.write(
                {"type": "iter", "epoch": epoch, "iter": iteration, "step": self.global_step,
                 "lr": self.lr_scheduler.get_last_lr()[0], **losses}
            )  # fmt: skip
        stop = config.max_iters is not None and self.global_step >= config.max_iters
        periodic = config.checkpoint_every_iters and iteration % config.checkpoint_every_iters == 0
        if (stop or periodic) and iteration < self.iters_per_epoch:
            self.write_checkpoint(epoch, iteration)
        return stop

    def train_epoch(self, epoch: int, skip: int) -> Dict[str, float]:
        """:func:`train_one_epoch` over epoch ``epoch`` from batch ``skip``; its loss means.

        Raises:
            FloatingPointError: a non-finite loss, saying which checkpoint holds the last good state.
        """
        with self.divergence_names_the_last_good_state():
            return train_one_epoch(
                self.model,
                self.optimizer,
                self.loader(epoch, skip),
                self.device,
                lr_scheduler=self.lr_scheduler,
                scaler=self.scaler,
                grad_clip_norm=self.config.grad_clip_norm,
                start_iter=skip,
                iteration_hook=functools.partial(self.after_iteration, epoch),
                progress=self.config.progress and self.ctx.is_main,
                description=f"epoch {epoch + 1}/{self.config.epochs}",
                distributed=self.ctx,
            )

    def count_over_processes(self, count: int) -> int:
        """The sum of ``count`` over the processes of the run (every process must call it)."""
        total = torch.tensor(float(count), device=self.device)
        if self.ctx.distributed:
            dist.all_reduce(total)
        return int(total.item())

    @contextlib.contextmanager
    def divergence_names_the_last_good_state(self) -> Iterator[None]:
        """Add to a ``FloatingPointError`` which checkpoint, if any, holds the last good state."""
        try:
            yield
        except FloatingPointError as exc:
            state = (
                f"{self.ckpt_path} holds the state after step {self.saved_step}"
                if self.saved_step is not None
                else "no checkpoint was written in this run"
            )
            raise FloatingPointError(f"{exc}; {state}") from None

    def run(self, val_dataset: Optional[Dataset], evaluator: Optional[Evaluator]) -> FitResult:
        """Train the remaining epochs, evaluating ``val_dataset`` when due."""
        config = self.config
        history: List[Dict[str, Any]] = []
        stopped_early = False
        epochs_done = self.start_epoch
        for epoch in range(self.start_epoch, config.epochs):
            if config.max_iters is not None and self.global_step >= config.max_iters:
                stopped_early = True
                break
            rt_weight = rt_weight_at(epoch, config)
            if hasattr(self.base_model, "set_loss_weights"):
                self.base_model.set_loss_weights(rt=rt_weight)
            skip = self.start_iter if epoch == self.start_epoch else 0
            if not skip:
                self.epoch_sums = {}
            started = time.perf_counter()
            means = self.train_epoch(epoch, skip)
            if skip + means["iterations"] < self.iters_per_epoch:
                stopped_early = True
                break
            if not skip and means["instances"] is not None and not self.count_over_processes(means["instances"]):
                raise ValueError(
                    f"the training data holds no object instances: every target of epoch {epoch + 1} is empty "
                    "(check the split, its annotations, the label map and the visibility thresholds)"
                )
            epochs_done = epoch + 1
            with self.divergence_names_the_last_good_state():
                self.write_checkpoint(epoch, self.iters_per_epoch)
            record = {"type": "epoch", "epoch": epoch, "step": self.global_step, "rt_weight": rt_weight,
                      "lr": self.lr_scheduler.get_last_lr()[0], "time_s": time.perf_counter() - started,
                      **{k: v / self.iters_per_epoch for k, v in self.epoch_sums.items()}}  # fmt: skip
            if _evaluation_due(config, epoch) and val_dataset is not None:
                metrics = _evaluate(self.base_model, val_dataset, evaluator, self.device, self.ctx)
                if metrics is not None:
                    self.log.write({"type": "eval", "epoch": epoch, "step": self.global_step, **metrics})
                    record["eval"] = dict(metrics)
            self.log.write(record)
            history.append(record)
        return FitResult(self.ckpt_path, epochs_done, self.global_step, stopped_early, history)


def _evaluation_due(config: TrainConfig, epoch: int) -> bool:
    if config.eval_every_epochs <= 0:
        return False
    return (epoch + 1) % config.eval_every_epochs == 0 or epoch + 1 == config.epochs


def _evaluate(model, val_dataset, evaluator, device, ctx) -> Optional[Mapping[str, float]]:
    metrics = None
    if ctx.is_main:
        # evaluation must not shift the training RNG, or a resumed run would diverge from an
        # uninterrupted one after the first evaluation
        saved = rng_state()
        model.eval()
        try:
            with torch.no_grad():
                metrics = {k: float(v) for k, v in evaluator(model, val_dataset, device).items()}
        finally:
            model.train()
            set_rng_state(saved)
    if ctx.distributed:
        dist.barrier()
    return metrics
