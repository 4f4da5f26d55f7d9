"""The Uni6D builders, ``uni6d_resnet50_fpn`` and ``uni6d_resnet18_fpn``, and their weights.

As torchvision's ``maskrcnn_resnet50_fpn``: the builders make the ResNet-FPN backbone (its
first convolution widened to the network input's channels), read ImageNet or trained weights
from the local torch hub cache only, and return a :class:`~uni6d_tv.models.Uni6D`. They are
registered with ``torchvision.models.get_model``.
"""

# no ``from __future__ import annotations``: torchvision.models.get_model_weights reads the
# builders' ``weights`` annotation as a live class

import os
import warnings
from pathlib import Path
from typing import Any, Callable, Dict, NamedTuple, Optional, Union
from urllib.parse import urlparse

import torch
from torch import nn, Tensor
from torchvision.models import resnet18, ResNet18_Weights, resnet50, ResNet50_Weights
from torchvision.models._api import register_model, WeightsEnum
from torchvision.models._utils import _ovewrite_value_param
from torchvision.models.detection.backbone_utils import _resnet_fpn_extractor, _validate_trainable_layers
from torchvision.ops import FeaturePyramidNetwork, misc as misc_nn_ops

from ..frame import ChannelConfig
from .object_points import num_classes_of_points
from .options import as_channel_config
from .position_conv import position_channel_indices, PositionCachedConv2d
from .uni6d import Uni6D

__all__ = [
    "Uni6D_ResNet50_FPN_Weights",
    "Uni6D_ResNet18_FPN_Weights",
    "uni6d_resnet50_fpn",
    "uni6d_resnet18_fpn",
]


# --- weights -------------------------------------------------------------------------------


class _Uni6DWeights(WeightsEnum):
    @classmethod
    def verify(cls, obj: Any) -> Any:
        if obj is not None and len(cls) == 0:
            raise ValueError(
                f"no trained {cls.__name__} are published yet; pass weights=None and train, or load a checkpoint "
                "of `uni6d train` with `model, spec, checkpoint = uni6d_tv.load_model(path)` (it rebuilds the "
                "model too; the weights sit under checkpoint['model'])"
            )
        return super().verify(obj)


class Uni6D_ResNet50_FPN_Weights(_Uni6DWeights):
    """Trained weights for :func:`uni6d_resnet50_fpn`. None are published yet: the enum has no
    members, and ``weights=None`` (the default) is the only valid value."""


class Uni6D_ResNet18_FPN_Weights(_Uni6DWeights):
    """Trained weights for :func:`uni6d_resnet18_fpn`. None are published yet: the enum has no
    members, and ``weights=None`` (the default) is the only valid value."""


def _hub_checkpoint(weights: WeightsEnum) -> Path:
    """Where torchvision's downloader keeps ``weights``: ``<torch hub dir>/checkpoints/<file>``."""
    return Path(torch.hub.get_dir()) / "checkpoints" / os.path.basename(urlparse(weights.url).path)


def _cached_state_dict(weights: WeightsEnum) -> Dict[str, Tensor]:
    """Load ``weights`` from the local torch hub cache; nothing downloads."""
    path = _hub_checkpoint(weights)
    if not path.is_file():
        raise FileNotFoundError(
            f"{weights} is not in the local torch hub cache: expected the file {path} ({weights.url}). "
            "Nothing is downloaded: fetch it on a machine with network access (torchvision saves it there on first "
            "use) and copy it to that path, or pass weights_backbone=None to train the backbone from scratch."
        )
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - unpickling raises many types; re-raised naming the file
        raise ValueError(
            f"the cached {weights} file {path} is unreadable ({type(exc).__name__}: {exc}). It is damaged or "
            f"truncated: delete it and copy torchvision's file ({weights.url}) there again, or pass "
            "weights_backbone=None."
        ) from exc


def _resolve_backbone_weights(weights_backbone: Any, weights_enum: type) -> Optional[WeightsEnum]:
    """``"cached"``: the enum's default if its file is cached, else None with a warning."""
    if isinstance(weights_backbone, str) and weights_backbone == "cached":
        weights = weights_enum.IMAGENET1K_V1
        path = _hub_checkpoint(weights)
        if path.is_file():
            return weights
        warnings.warn(
            f"{weights} not found in the local torch hub cache ({path}); the backbone trains from scratch. "
            f"Put torchvision's file there to start from ImageNet, or pass weights_backbone=None to silence this.",
            stacklevel=3,
        )
        return None
    return weights_enum.verify(weights_backbone)


def _widen_first_conv(resnet: nn.Module, channels: ChannelConfig, pretrained: bool) -> None:
    """Give the ResNet's conv1 the network's input channels, keeping pretrained RGB filters.

    With UV or PE channels it is a :class:`PositionCachedConv2d` (the same parameters as
    ``nn.Conv2d``), which adds its cached response to them at inference.
    """
    old = resnet.conv1
    shape = (channels.num_channels, old.out_channels, old.kernel_size, old.stride, old.padding)
    position = position_channel_indices(channels)
    new = PositionCachedConv2d(*shape, bias=False, position_channels=position) if position else nn.Conv2d(*shape, bias=False)
    with torch.no_grad():
        if pretrained:
            new.weight[:, :3] = old.weight
            nn.init.kaiming_uniform_(new.weight[:, 3:], mode="fan_out", nonlinearity="relu")
        else:
            nn.init.kaiming_normal_(new.weight, mode="fan_out", nonlinearity="relu")  # ResNet's own init
    resnet.conv1 = new


class _ResNetFPN(NamedTuple):
    """One builder's ResNet, its Uni6D weights enum and its ImageNet weights enum."""

    resnet: Callable[..., nn.Module]
    weights_enum: type
    backbone_weights_enum: type


def _uni6d_resnet_fpn(
    arch: _ResNetFPN,
    weights: Any,
    num_classes: Optional[int],
    weights_backbone: Any,
    trainable_backbone_layers: Optional[int],
    fpn_channels: int,
    kwargs: Dict[str, Any],
) -> Uni6D:
    resnet_fn, weights_enum, backbone_weights_enum = arch
    weights = weights_enum.verify(weights)
    if weights is not None:
        weights_backbone = None
        num_classes = _ovewrite_value_param("num_classes", num_classes, len(weights.meta["categories"]))
    else:
        weights_backbone = _resolve_backbone_weights(weights_backbone, backbone_weights_enum)
        if num_classes is None and kwargs.get("box_predictor") is None:
            num_classes = num_classes_of_points(kwargs.get("object_points")) or 22

    is_trained = weights is not None or weights_backbone is not None
    trainable_backbone_layers = _validate_trainable_layers(is_trained, trainable_backbone_layers, 5, 3)
    norm_layer = misc_nn_ops.FrozenBatchNorm2d if is_trained else nn.BatchNorm2d
    resnet = resnet_fn(weights=None, norm_layer=norm_layer)
    if weights_backbone is not None:
        resnet.load_state_dict(_cached_state_dict(weights_backbone))
    channels = as_channel_config(kwargs.pop("channels", None))
    _widen_first_conv(resnet, channels, pretrained=weights_backbone is not None)
    if not isinstance(fpn_channels, int) or isinstance(fpn_channels, bool) or fpn_channels < 1:
        raise ValueError(f"fpn_channels must be a positive integer (torchvision's FPN has 256), got {fpn_channels!r}")
    backbone = _resnet_fpn_extractor(resnet, trainable_backbone_layers)
    if fpn_channels != backbone.out_channels:
        # torchvision's extractor fixes 256 channels: keep its body and freezing, swap the FPN
        backbone.fpn = FeaturePyramidNetwork(
            [block[0].in_channels for block in backbone.fpn.inner_blocks], fpn_channels, backbone.fpn.extra_blocks
        )
        backbone.out_channels = fpn_channels
    # the extra input channels' filters are new, so conv1 trains even where torchvision freezes it
    backbone.body.conv1.requires_grad_(True)
    model = Uni6D(backbone, num_classes=num_classes, channels=channels, **kwargs)
    if weights is not None:
        model.load_state_dict(_cached_state_dict(weights))
    return model


_BUILDER_DOC = """Uni6D with a {arch}-FPN backbone, built like torchvision's ``maskrcnn_resnet50_fpn``.

    Nothing downloads. ImageNet backbone weights are read from torchvision's file in the local
    torch hub cache (``torch.hub.get_dir()/checkpoints/``, e.g. ``{file}``). conv1's RGB filters
    are copied from them and its extra input channels initialised kaiming-uniform; conv1 stays
    trainable whatever ``trainable_backbone_layers`` says, because those filters are new. With
    UV or PE channels conv1 is a :class:`~uni6d_tv.models.PositionCachedConv2d` (``nn.Conv2d``'s
    parameters and state dict), which at inference adds its cached response to those
    position-only channels instead of convolving them again.

    Example::

        >>> model = uni6d_tv.{name}(num_classes=22, object_points=points, symmetric_classes=[13, 16])
        >>> loss_dict = model([encode_rgbd(rgb, depth, K)], [target])

    Args:
        weights (:class:`{enum}`, optional): trained Uni6D weights; none are published yet, so
            only None is valid.
        progress (bool): unused, since nothing downloads; kept for torchvision's signature.
        num_classes (int, optional): number of classes including the background; default the
            length of ``object_points`` if given, else 22 (YCB-Video's 21 objects).
        weights_backbone (:class:`~torchvision.models.{backbone_enum}`, str or None): ``"cached"``
            (default) uses ImageNet weights if their file is cached and otherwise warns (saying
            where to put it) and trains from scratch; an explicit value (e.g.
            ``{backbone_enum}.IMAGENET1K_V1`` or ``"IMAGENET1K_V1"``) raises FileNotFoundError
            naming the path when the file is missing; None trains from scratch silently.
        trainable_backbone_layers (int, optional): layers to train from the last block, 0-5, as
            torchvision; default 3 with ImageNet weights, all 5 without (conv1 always trains).
        fpn_channels (int): channels of the FPN's outputs, and so of every RoI head's input
            (torchvision's and the paper's 256; narrower FPNs train faster on a CPU, as
            ``benchmarks/bench_demo_step.py`` measures).
        **kwargs: :class:`Uni6D` parameters (``channels``, ``object_points``,
            ``symmetric_classes``, ``loss_weights``, ``min_size``, ...).

    Returns:
        Uni6D: the model.
    """


@register_model()
def uni6d_resnet50_fpn(
    *,
    weights: Optional[Uni6D_ResNet50_FPN_Weights] = None,
    progress: bool = True,
    num_classes: Optional[int] = None,
    weights_backbone: Union[ResNet50_Weights, str, None] = "cached",
    trainable_backbone_layers: Optional[int] = None,
    fpn_channels: int = 256,
    **kwargs: Any,
) -> Uni6D:
    arch = _ResNetFPN(resnet50, Uni6D_ResNet50_FPN_Weights, ResNet50_Weights)
    return _uni6d_resnet_fpn(arch, weights, num_classes, weights_backbone, trainable_backbone_layers, fpn_channels, kwargs)


@register_model()
def uni6d_resnet18_fpn(
    *,
    weights: Optional[Uni6D_ResNet18_FPN_Weights] = None,
    progress: bool = True,
    num_classes: Optional[int] = None,
    weights_backbone: Union[ResNet18_Weights, str, None] = "cached",
    trainable_backbone_layers: Optional[int] = None,
    fpn_channels: int = 256,
    **kwargs: Any,
) -> Uni6D:
    arch = _ResNetFPN(resnet18, Uni6D_ResNet18_FPN_Weights, ResNet18_Weights)
    return _uni6d_resnet_fpn(arch, weights, num_classes, weights_backbone, trainable_backbone_layers, fpn_channels, kwargs)


uni6d_resnet50_fpn.__doc__ = _BUILDER_DOC.format(
    arch="ResNet-50",
    file="resnet50-0676ba61.pth",
    name="uni6d_resnet50_fpn",
    enum="Uni6D_ResNet50_FPN_Weights",
    backbone_enum="ResNet50_Weights",
)
uni6d_resnet18_fpn.__doc__ = (
    _BUILDER_DOC.format(
        arch="ResNet-18",
        file="resnet18-f37072fd.pth",
        name="uni6d_resnet18_fpn",
        enum="Uni6D_ResNet18_FPN_Weights",
        backbone_enum="ResNet18_Weights",
    )
    + "\n    The lighter model, for CPUs, demos and fast tests.\n"
)
