"""How to rebuild a model from a file alone: :class:`ModelSpec`, the builder's name and arguments.

A spec is stored in every checkpoint (:mod:`.checkpoint`), so evaluation and prediction rebuild
the network without the training code, and every loader refuses a checkpoint of another
architecture or channel layout with a clear message instead of a wall of state-dict size
mismatches. :func:`check_model_kwargs` checks the builder's arguments before anything is built.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field, fields
from typing import Any, Dict, Mapping, Optional, Sequence, Tuple

import torch
from torch import Tensor, nn

from ..frame import ChannelConfig

__all__ = [
    "ModelSpec",
    "model_spec_for",
    "build_model",
    "check_model_kwargs",
    "rebuild_for_weights",
    "to_storable",
    "from_storable",
]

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
        from ..models.options import Uni6DOptions

        Uni6DOptions(num_model_points=num_model_points)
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


# Sane ranges of the torchvision builder kwargs that size the network or steer detection, checked
# before anything is allocated: a checkpoint's spec is data, and a width of 10**9 would ask for
# terabytes (Uni6D's own options are Uni6DOptions' to check). Each entry: (kind, low, high):
# "int" and "float" a number in the inclusive range, "ints" an int or a list of 1-16 ints in it.
_PROBABILITY = ("float", 0.0, 1.0)
_COUNT = ("int", 1, 100_000)
_KWARG_RANGES: Dict[str, Tuple[str, float, float]] = {
    "num_classes": ("int", 2, 10_000),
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
    "fpn_channels": ("int", 1, 4_096),
}
# kwargs whose None means "the default" (or "all", for abc_rois_per_image)
_NONE_ALLOWED = {"num_classes", "trainable_backbone_layers"}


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
    if arch.startswith("uni6d"):
        # Uni6D's own options are checked where the model checks them, before it allocates
        from ..models.options import Uni6DOptions

        own = {f.name for f in fields(Uni6DOptions)}
        Uni6DOptions(**{name: value for name, value in kwargs.items() if name in own})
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


def rebuild_for_weights(spec: ModelSpec, state_dict: Mapping[str, Tensor]) -> nn.Module:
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
