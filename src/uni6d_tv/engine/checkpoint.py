"""Training checkpoints: atomic writes, safe loads, and the model's recipe inside.

A checkpoint is a plain dict that ``torch.load(..., weights_only=True)`` reads:

========================= ==============================================================
key                       value
========================= ==============================================================
``format``                ``"uni6d_tv.checkpoint/1"``
``model_spec``            :class:`ModelSpec` as a dict: the builder name and its kwargs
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
import importlib
import io
import os
import random
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch import Tensor, nn

from .._temporary_files import mkstemp_like_open
from ..frame import ChannelConfig

__all__ = [
    "CHECKPOINT_FORMAT",
    "ModelSpec",
    "model_spec_for",
    "save_checkpoint",
    "load_checkpoint",
    "build_model",
    "check_model_kwargs",
    "load_model",
    "load_state",
    "check_writable_dir",
    "check_weights",
    "rng_state",
    "set_rng_state",
]

CHECKPOINT_FORMAT = "uni6d_tv.checkpoint/1"

PathLike = Union[str, os.PathLike]

# Builder kwargs are stored as weights_only-safe values; these types are stored as tagged dicts.
_TAGGED_TYPES = {"ChannelConfig": ChannelConfig}


def to_storable(value: Any) -> Any:
    """``value`` as what ``torch.load(weights_only=True)`` reads back (inverse: :func:`from_storable`)."""
    if isinstance(value, tuple(_TAGGED_TYPES.values())):
        return {"__type__": type(value).__name__, "value": value.to_dict()}
    if isinstance(value, Mapping):
        return {k if isinstance(k, (int, str)) else str(k): to_storable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_storable(v) for v in value]
    if isinstance(value, Tensor):
        return value.detach().cpu().clone()
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(
        f"model builder argument of type {type(value).__name__} cannot be stored in a checkpoint; "
        "use tensors, numbers, strings, lists, dicts or a ChannelConfig"
    )


def from_storable(value: Any) -> Any:
    """Undo :func:`to_storable` (tagged dicts become their objects again)."""
    if isinstance(value, dict):
        if set(value) == {"__type__", "value"} and value["__type__"] in _TAGGED_TYPES:
            return _TAGGED_TYPES[value["__type__"]].from_dict(value["value"])
        return {k: from_storable(v) for k, v in value.items()}
    if isinstance(value, list):
        return [from_storable(v) for v in value]
    return value


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, Tensor) or isinstance(b, Tensor):
        both = isinstance(a, Tensor) and isinstance(b, Tensor)
        return both and a.shape == b.shape and bool(torch.equal(a.cpu(), b.cpu()))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


@dataclass
class ModelSpec:
    """How to rebuild a model: a builder registered with ``torchvision.models`` and its kwargs.

    ``torchvision.models.get_model(arch, **kwargs)`` must build it; importing ``uni6d_tv``
    registers the Uni6D builders, and torchvision's own detection builders work as well.

    Args:
        arch (str): builder name, e.g. ``"uni6d_resnet18_fpn"``.
        kwargs (dict): keyword arguments of the builder (channel config, ``num_classes``,
            object points, symmetric classes, ``min_size`` / ``max_size``, ...). Do not include
            download-related arguments: checkpoints carry all weights.
    """

    arch: str
    kwargs: Dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> Dict[str, Any]:
        return {"arch": self.arch, "kwargs": to_storable(self.kwargs)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "ModelSpec":
        return cls(arch=str(d["arch"]), kwargs=from_storable(dict(d.get("kwargs", {}))))

    def build(self, **overrides: Any) -> nn.Module:
        """Build the (untrained) model: ``build_model(self, **overrides)``."""
        return build_model(self, **overrides)

    def differences(self, other: "ModelSpec") -> list:
        """Human-readable differences to another spec (empty when they match)."""
        out = []
        if self.arch != other.arch:
            out.append(f"architecture {self.arch!r} != {other.arch!r}")
        mine, theirs = to_storable(self.kwargs), to_storable(other.kwargs)
        for key in sorted(set(mine) | set(theirs)):
            if key not in mine or key not in theirs or not _same(mine[key], theirs[key]):
                out.append(f"{key}: {_summary(mine.get(key))} != {_summary(theirs.get(key))}")
        return out


def model_spec_for(
    dataset: Any,
    arch: str,
    *,
    channels: Any,
    num_model_points: Optional[int] = None,
    symmetric_classes: Optional[Sequence[int]] = None,
    **kwargs: Any,
) -> ModelSpec:
    """The spec of a pose model for a dataset's classes (``dataset.classes``, a ``DatasetClasses``).

    It sets ``num_classes``, ``object_points`` and ``symmetric_classes`` from the classes, so
    ``uni6d train``, the demo and the ablation build their models the same way.

    Args:
        dataset (BOPDataset or YCBVideoDataset): the training dataset.
        arch (str): builder name, e.g. ``"uni6d_resnet18_fpn"``.
        channels (ChannelConfig): the network input's channels and normalisation.
        num_model_points (int, optional): model points per class in the spec (and in
            ``loss_rt``); default the models' own count, and the builder's ``num_model_points``.
        symmetric_classes (sequence of int, optional): labels trained with ADD-S; default the
            dataset's symmetric labels.
        **kwargs: more builder arguments.

    Returns:
        ModelSpec: ``arch`` with the kwargs.
    """
    if num_model_points is not None:  # before sampling that many points per class
        _check_range("num_model_points", num_model_points)
    classes = dataset.classes
    symmetric = classes.symmetric if symmetric_classes is None else symmetric_classes
    spec_kwargs: Dict[str, Any] = {
        "num_classes": classes.num_classes,
        "channels": channels,
        "object_points": classes.object_points(num_model_points),
    }
    if num_model_points is not None:
        spec_kwargs["num_model_points"] = num_model_points
    spec_kwargs["symmetric_classes"] = sorted(int(label) for label in symmetric)
    return ModelSpec(arch, {**spec_kwargs, **kwargs})


def _summary(value: Any) -> str:
    if isinstance(value, Tensor):
        return f"tensor{tuple(value.shape)}"
    if isinstance(value, list) and any(isinstance(v, Tensor) for v in value):
        return f"list of {len(value)} tensors"
    if isinstance(value, dict) and value.get("__type__") == "ChannelConfig":
        return repr(ChannelConfig.from_dict(value["value"]).spec)
    return repr(value)


# Sane ranges of the builder kwargs that size the network or steer detection, checked before
# anything is allocated: a checkpoint's spec is data, and representation_size=10**9 would ask
# for terabytes. Each entry: (kind, low, high): "int" and "float" a number in the inclusive range,
# "ints" an int or a list of 1-16 ints in it, "bool" True or False (the range unused).
_PROBABILITY = ("float", 0.0, 1.0)
_COUNT = ("int", 1, 100_000)
_KWARG_RANGES: Dict[str, Tuple[str, float, float]] = {
    "num_classes": ("int", 2, 10_000),
    "representation_size": ("int", 1, 16_384),
    "mask_head_layers": ("ints", 1, 4_096),
    "num_model_points": _COUNT,
    "abc_rois_per_image": _COUNT,
    "trainable_backbone_layers": ("int", 0, 5),
    "min_size": ("ints", 1, 10_000),
    "max_size": ("int", 1, 10_000),
    "rpn_pre_nms_top_n_train": _COUNT,
    "rpn_pre_nms_top_n_test": _COUNT,
    "rpn_post_nms_top_n_train": _COUNT,
    "rpn_post_nms_top_n_test": _COUNT,
    "rpn_batch_size_per_image": _COUNT,
    "box_batch_size_per_image": _COUNT,
    "box_detections_per_img": _COUNT,
    "rpn_nms_thresh": _PROBABILITY,
    "rpn_fg_iou_thresh": _PROBABILITY,
    "rpn_bg_iou_thresh": _PROBABILITY,
    "rpn_positive_fraction": _PROBABILITY,
    "rpn_score_thresh": _PROBABILITY,
    "box_score_thresh": _PROBABILITY,
    "box_nms_thresh": _PROBABILITY,
    "box_fg_iou_thresh": _PROBABILITY,
    "box_bg_iou_thresh": _PROBABILITY,
    "box_positive_fraction": _PROBABILITY,
    "return_obj_coords": ("bool", 0, 1),
    "rt_input_geometry": ("bool", 0, 1),
    "abc_input_colour": ("bool", 0, 1),
    "fpn_channels": ("int", 1, 4_096),
}
# kwargs whose None means "the default" (or "all", for abc_rois_per_image)
_NONE_ALLOWED = {"num_classes", "abc_rois_per_image", "trainable_backbone_layers"}


def _accepted_kwargs(builder: Any) -> Optional[Dict[str, Any]]:
    """The keywords ``builder`` accepts, with their defaults: its own and, where it forwards
    ``**kwargs`` to the model it returns, those of that model's constructors (down to
    ``GeneralizedRCNN``, whose arguments the detectors fill themselves); None when unknown."""
    import inspect

    from torchvision.models.detection.generalized_rcnn import GeneralizedRCNN

    def named(parameters: Mapping[str, inspect.Parameter]) -> Dict[str, Any]:
        plain = (inspect.Parameter.VAR_KEYWORD, inspect.Parameter.VAR_POSITIONAL)
        return {n: p.default for n, p in parameters.items() if n != "self" and p.kind not in plain}

    signature = inspect.signature(builder)
    accepted = named(signature.parameters)
    if not any(p.kind == p.VAR_KEYWORD for p in signature.parameters.values()):
        return accepted
    model_class = signature.return_annotation
    if isinstance(model_class, str):
        model_class = getattr(builder, "__globals__", {}).get(model_class)
    if not isinstance(model_class, type) or not issubclass(model_class, nn.Module):
        return None
    for cls in model_class.__mro__:
        if cls in (GeneralizedRCNN, nn.Module):
            break
        if "__init__" in vars(cls):
            accepted = {**named(inspect.signature(cls.__init__).parameters), **accepted}
    accepted.pop("backbone", None)
    return accepted


def _check_range(name: str, value: Any) -> None:
    if value is None and name in _NONE_ALLOWED:
        return
    kind, low, high = _KWARG_RANGES[name]
    if kind == "bool":
        if not isinstance(value, bool):
            raise TypeError(f"model kwarg {name}={value!r} must be True or False")
        return
    if kind == "ints":
        values = [value] if isinstance(value, int) and not isinstance(value, bool) else value
        if not isinstance(values, (list, tuple)) or not values or len(values) > 16:
            raise TypeError(f"model kwarg {name}={value!r} must be an int or a list of 1 to 16 ints in [{low}, {high}]")
        for item in values:
            _check_range_value(name, item, "int", low, high)
        return
    _check_range_value(name, value, kind, low, high)


def _check_range_value(name: str, value: Any, kind: str, low: float, high: float) -> None:
    number_type = int if kind == "int" else (int, float)
    if isinstance(value, bool) or not isinstance(value, number_type):
        raise TypeError(f"model kwarg {name}={value!r} must be {'an int' if kind == 'int' else 'a number'}")
    if not low <= value <= high:  # also False for NaN
        raise ValueError(f"model kwarg {name}={value!r} is out of range: expected {kind} in [{low}, {high}]")


def check_model_kwargs(arch: str, kwargs: Mapping[str, Any]) -> None:
    """Check a builder's kwargs (e.g. a checkpoint's ``model_spec``) before it allocates anything.

    Every name must be one the builder accepts (its signature, and that of the model class it
    passes ``**kwargs`` to), and the network sizes and detection thresholds must lie in sane
    ranges: widths up to 16384, counts up to 100000, image sizes up to 10000 pixels,
    thresholds and fractions in [0, 1], each background IoU threshold at most its foreground one.

    Raises:
        ValueError: an unknown architecture or kwarg, or a value out of its range.
        TypeError: a value of the wrong type.
    """
    import torchvision

    if arch.startswith("uni6d"):
        importlib.import_module("uni6d_tv.models")  # registers the Uni6D builders
    available = torchvision.models.list_models()
    if arch not in available:
        uni6d = [name for name in available if name.startswith("uni6d")]
        raise ValueError(f"unknown architecture {arch!r}; the Uni6D builders are {uni6d}")
    accepted = _accepted_kwargs(torchvision.models.get_model_builder(arch))
    if accepted is not None:
        unknown = sorted(set(kwargs) - set(accepted))
        if unknown:
            raise ValueError(f"{arch} takes no argument(s) {unknown}; it accepts {sorted(accepted)}")
    for name, value in kwargs.items():
        if name in _KWARG_RANGES:
            _check_range(name, value)
    for stage in ("rpn", "box"):
        keys = (f"{stage}_fg_iou_thresh", f"{stage}_bg_iou_thresh")
        fg, bg = (kwargs.get(key, (accepted or {}).get(key)) for key in keys)
        if isinstance(fg, (int, float)) and isinstance(bg, (int, float)) and bg > fg:
            raise ValueError(f"model kwarg {stage}_bg_iou_thresh={bg} must not exceed {stage}_fg_iou_thresh={fg}")


def build_model(spec: ModelSpec, **overrides: Any) -> nn.Module:
    """``torchvision.models.get_model(spec.arch, **spec.kwargs, **overrides)``, after
    :func:`check_model_kwargs`.

    Raises:
        ValueError: an architecture no builder is registered for, or kwargs that
            :func:`check_model_kwargs` refuses.
        TypeError: kwargs of the wrong type.
    """
    import torchvision

    kwargs = {**spec.kwargs, **overrides}
    check_model_kwargs(spec.arch, kwargs)
    return torchvision.models.get_model(spec.arch, **kwargs)


def _rebuild_for_weights(spec: ModelSpec, state_dict: Mapping[str, Tensor]) -> nn.Module:
    """Build ``spec``'s model to receive ``state_dict``, reading no pretrained file.

    The checkpoint holds every weight, so ``weights`` and ``weights_backbone`` are set to None.
    torchvision's builders use ``FrozenBatchNorm2d`` with pretrained backbones and
    ``BatchNorm2d`` without; norm layers whose saved state has no ``num_batches_tracked`` are
    therefore frozen again, which computes what they computed at inference.
    """
    import inspect

    import torchvision
    from torchvision.ops import FrozenBatchNorm2d

    if spec.arch.startswith("uni6d"):
        importlib.import_module("uni6d_tv.models")
    overrides: Dict[str, Any] = {}
    if spec.arch in torchvision.models.list_models():
        parameters = inspect.signature(torchvision.models.get_model_builder(spec.arch)).parameters
        overrides = {key: None for key in ("weights", "weights_backbone") if key in parameters}
        if "trainable_backbone_layers" in spec.kwargs:
            overrides["trainable_backbone_layers"] = None
    model = build_model(spec, **overrides)
    for name, module in list(model.named_modules()):
        if (
            isinstance(module, nn.BatchNorm2d)
            and f"{name}.running_mean" in state_dict
            and f"{name}.num_batches_tracked" not in state_dict
        ):
            parent_name, _, child = name.rpartition(".")
            setattr(model.get_submodule(parent_name), child, FrozenBatchNorm2d(module.num_features, eps=module.eps))
    return model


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
    model = _rebuild_for_weights(spec, ckpt["model"])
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
