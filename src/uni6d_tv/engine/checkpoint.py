"""Training checkpoints: atomic writes, safe loads, and the model's spec inside.

A checkpoint is a plain dict that ``torch.load(..., weights_only=True)`` reads:

========================= ==============================================================
key                       value
========================= ==============================================================
``format``                ``"uni6d_tv.checkpoint/1"``
``model_spec``            :class:`~.model_spec.ModelSpec` as a dict: the builder name and its kwargs
``model``                 the model's ``state_dict``
``optimizer``             the optimiser's ``state_dict`` (training checkpoints)
``lr_scheduler``          the scheduler's ``state_dict`` (training checkpoints)
``scaler``                the AMP ``GradScaler``'s ``state_dict`` (training checkpoints)
``epoch``, ``iteration``  where to resume: the epoch and the batches already done in it
``global_step``           optimiser steps taken so far
``config``                the :class:`TrainConfig` as a dict
``rng``                   torch (CPU and CUDA), numpy and Python ``random`` states
``epoch_loss_sums``       running loss sums of a checkpoint written mid-epoch
``metadata``              free-form extras, e.g. class names and object ids
========================= ==============================================================

The model spec lets evaluation and prediction rebuild the network from the file alone, and
lets every loader refuse a checkpoint of another architecture or channel layout with a clear
message instead of a wall of state-dict size mismatches.
"""

from __future__ import annotations

import contextlib
import io
import os
import random
import tempfile
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Tuple, Union

import numpy as np
import torch
from torch import Tensor, nn

from .._temporary_files import mkstemp_like_open
from .model_spec import ModelSpec, check_model_kwargs, rebuild_for_weights

__all__ = [
    "CHECKPOINT_FORMAT",
    "save_checkpoint",
    "load_checkpoint",
    "load_model",
    "load_state",
    "check_writable_dir",
    "check_weights",
    "rng_state",
    "set_rng_state",
]

CHECKPOINT_FORMAT = "uni6d_tv.checkpoint/1"

PathLike = Union[str, os.PathLike]


def check_writable_dir(path: PathLike, *, what: str = "output folder") -> Path:
    """Check that ``path`` is, or can be created as, a writable folder; create nothing.

    Run it before any training or writing, so a bad output path fails fast and leaves the disk
    as it was. Write access is probed with a temporary file in the nearest existing folder
    (removed at once), which also catches read-only mounts that ``os.access`` misses.

    Returns:
        Path: ``path``, absolute.

    Raises:
        NotADirectoryError: if ``path``, or the folder it would be created in, is a file.
        PermissionError: if that folder is not writable.
    """
    path = Path(path).expanduser().absolute()
    if path.exists() and not path.is_dir():
        raise NotADirectoryError(f"{what} {path} exists and is not a folder")
    existing = path
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise NotADirectoryError(f"{what} {path} cannot be created: {existing} is a file, not a folder")
    try:
        with tempfile.TemporaryFile(dir=existing):
            pass
    except OSError as exc:
        where = "is not writable" if existing == path else f"cannot be created: {existing} is not writable"
        raise PermissionError(f"{what} {path} {where} ({exc.strerror or exc})") from exc
    return path


class _WriteErrorRecorder:
    """A binary file for ``torch.save`` that keeps the first ``OSError`` its writes raise."""

    def __init__(self, file: io.BufferedWriter):
        self.file = file
        self.error: Optional[OSError] = None

    def write(self, data) -> int:
        try:
            return self.file.write(data)
        except OSError as exc:
            if self.error is None:
                self.error = exc
            raise

    def flush(self) -> None:
        self.file.flush()


def save_checkpoint(state: Mapping[str, Any], path: PathLike) -> Path:
    """Write ``state`` to ``path`` atomically.

    The bytes go to a temporary file in the same folder, are flushed to disk, and the file is
    then renamed over ``path`` (``os.replace``), so a crash never leaves a truncated
    checkpoint: readers see the old file or the new one.

    Args:
        state (Mapping): what to save (see the module docstring).
        path (str or PathLike): destination file; its folder must exist.

    Returns:
        Path: ``path``.

    Raises:
        OSError: the write failed (e.g. ``ENOSPC``, a full disk), naming ``path``; the file
            already at ``path`` is left as it was.
    """
    path = Path(path)
    fd, tmp_name = mkstemp_like_open(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    writer = _WriteErrorRecorder(os.fdopen(fd, "wb"))
    try:
        with writer.file:
            torch.save(dict(state), writer)
            writer.file.flush()
            os.fsync(writer.file.fileno())
        os.replace(tmp_name, path)
    except BaseException as exc:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp_name)
        # torch's zip writer turns a failed write into RuntimeError("unexpected pos"): raise
        # the write's own OSError (e.g. ENOSPC, a full disk) instead
        error = writer.error if writer.error is not None else exc
        if isinstance(error, OSError) and error.filename is None:  # name the checkpoint
            raise OSError(error.errno, error.strerror or str(error), str(path)) from error
        if error is not exc:
            raise error from None
        raise
    with contextlib.suppress(OSError):  # make the rename itself durable where the OS allows
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
    return path


def load_checkpoint(path: PathLike, *, map_location: Union[str, torch.device, None] = "cpu") -> Dict[str, Any]:
    """Read a uni6d_tv checkpoint with ``weights_only=True``.

    Raises:
        FileNotFoundError: if ``path`` does not exist.
        ValueError: if the file is not a uni6d_tv checkpoint (e.g. a bare ``state_dict``).
    """
    from ..datasets.files import describe_missing

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(describe_missing(path, "checkpoint"))
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # noqa: BLE001 - re-raised naming the file
        raise ValueError(f"{path} is not a readable PyTorch checkpoint: {exc}") from exc
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT or "model_spec" not in ckpt:
        keys = sorted(map(str, ckpt))[:8] if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ValueError(
            f"{path} is not a uni6d_tv checkpoint (expected a dict with format={CHECKPOINT_FORMAT!r}, "
            f"model_spec and model; found {keys}). Checkpoints are written by `uni6d train` or "
            "uni6d_tv.engine.fit."
        )
    for key in ("metadata", "model_spec"):
        if ckpt.get(key) is not None and not isinstance(ckpt[key], dict):
            raise ValueError(f"{path} holds a {key} that is not a dict ({type(ckpt[key]).__name__}): it is damaged")
    if not isinstance(ckpt.get("model"), dict):
        found = type(ckpt.get("model")).__name__
        raise ValueError(f"{path} holds no state dict under 'model' (found {found}): it is damaged")
    return ckpt


def check_weights(state_dict: Mapping[str, Any], *, source: str) -> None:
    """Refuse weights a model would compute garbage with: NaN or infinite values (a run that
    diverged), and model points (``roi_heads.object_points``) that are empty or in millimetres.

    Raises:
        ValueError: naming ``source`` and the tensor.
    """
    from ..models.validation import check_object_points

    for name, value in state_dict.items():
        if isinstance(value, Tensor) and value.is_floating_point() and not bool(torch.isfinite(value).all()):
            raise ValueError(
                f"{source} holds weights that are not finite ({name} has NaN or inf): the run that wrote it diverged"
            )
    points = state_dict.get("roi_heads.object_points")
    if isinstance(points, Tensor):
        if points.ndim != 3 or points.shape[1] == 0 or points.shape[2] != 3:
            raise ValueError(
                f"{source} holds model points roi_heads.object_points of shape {tuple(points.shape)}: expected "
                "[num_classes, P, 3] with P >= 1"
            )
        check_object_points(points, where=f"the model points (roi_heads.object_points) of {source}")


def load_model(
    path_or_checkpoint: Union[PathLike, Mapping[str, Any]],
    *,
    expected: Optional[ModelSpec] = None,
    arch_prefix: Optional[str] = None,
    map_location: Union[str, torch.device, None] = "cpu",
) -> Tuple[nn.Module, ModelSpec, Dict[str, Any]]:
    """Rebuild a model from a checkpoint and load its weights.

    Args:
        path_or_checkpoint (str, PathLike or dict): a checkpoint file, or one already loaded.
        expected (ModelSpec, optional): refuse the checkpoint unless its spec equals this one.
        arch_prefix (str, optional): refuse architectures whose name does not start with it
            (``"uni6d"`` for commands that need pose outputs).
        map_location: where to load tensors.

    Returns:
        tuple[nn.Module, ModelSpec, dict]: the model (in eval mode), its spec and the checkpoint.

    Raises:
        ValueError: for a checkpoint of another architecture or channel configuration, or
            weights that do not fit the rebuilt model.
    """
    if isinstance(path_or_checkpoint, Mapping):
        ckpt, source = dict(path_or_checkpoint), "checkpoint"
    else:
        ckpt, source = load_checkpoint(path_or_checkpoint, map_location=map_location), str(path_or_checkpoint)
    if ckpt["model_spec"] is None:
        raise ValueError(
            f"{source} records no model spec (fit ran without model_spec): build the model yourself and "
            "load_state_dict(checkpoint['model'])"
        )
    try:
        spec = ModelSpec.from_dict(ckpt["model_spec"])
    except (KeyError, TypeError, ValueError) as exc:  # e.g. a channel config out of its ranges
        raise ValueError(f"{source} holds a model_spec that cannot be read: {exc}") from exc
    if arch_prefix is not None and not spec.arch.startswith(arch_prefix):
        raise ValueError(
            f"{source} holds a {spec.arch!r} model; this command needs a {arch_prefix}* architecture"
        )
    if expected is not None:
        diff = expected.differences(spec)
        if diff:
            raise ValueError(f"{source} was trained with another model configuration: " + "; ".join(diff))
    try:
        check_model_kwargs(spec.arch, spec.kwargs)
    except (TypeError, ValueError) as exc:
        raise type(exc)(f"{source} holds a model_spec that cannot be built: {exc}") from exc
    check_weights(ckpt["model"], source=source)
    model = rebuild_for_weights(spec, ckpt["model"])
    load_state(model, ckpt["model"], source=source, arch=spec.arch)
    return model.eval(), spec, ckpt


def load_state(model: nn.Module, state_dict: Mapping[str, Tensor], *, source: str, arch: Optional[str] = None) -> None:
    """``model.load_state_dict(state_dict)`` with a readable error for mismatched weights."""
    try:
        model.load_state_dict(state_dict)
    except RuntimeError as exc:
        what = f"this {arch!r} model" if arch else f"this {type(model).__name__}"
        raise ValueError(
            f"the weights in {source} do not fit {what}: it has another architecture, channel "
            f"configuration or number of classes. {exc}"
        ) from exc


# --- RNG state -------------------------------------------------------------------------------


def rng_state() -> Dict[str, Any]:
    """The torch (CPU, CUDA), numpy and Python ``random`` generator states, weights_only-safe."""
    name, keys, pos, has_gauss, cached = np.random.get_state()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": {
            "name": name,
            "keys": torch.from_numpy(keys.astype(np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached),
        },
        "python": random.getstate(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: Mapping[str, Any]) -> None:
    """Restore states returned by :func:`rng_state`."""
    torch.set_rng_state(state["torch"])
    np_state = state["numpy"]
    np.random.set_state(
        (
            np_state["name"],
            np_state["keys"].numpy().astype(np.uint32),
            np_state["pos"],
            np_state["has_gauss"],
            np_state["cached_gaussian"],
        )
    )
    random.setstate(_as_tuples(state["python"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _as_tuples(value: Any) -> Any:
    if isinstance(value, (list, tuple)):
        return tuple(_as_tuples(v) for v in value)
    return value
