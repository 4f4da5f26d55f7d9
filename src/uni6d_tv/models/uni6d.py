"""The Uni6D model (Jiang et al., CVPR 2022) as a torchvision ``MaskRCNN``, and its builders."""

# no ``from __future__ import annotations``: torchvision.models.get_model_weights reads the
# builders' ``weights`` annotation as a live class

import json
import math
import os
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Tuple, Union
from urllib.parse import urlparse

import numpy as np
import torch
from torch import nn, Tensor
from torchvision.models import resnet18, ResNet18_Weights, resnet50, ResNet50_Weights
from torchvision.models._api import register_model, WeightsEnum
from torchvision.models._utils import _ovewrite_value_param
from torchvision.models.detection.backbone_utils import _resnet_fpn_extractor, _validate_trainable_layers
from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
from torchvision.models.detection.mask_rcnn import MaskRCNN, MaskRCNNHeads, MaskRCNNPredictor
from torchvision.ops import FeaturePyramidNetwork, misc as misc_nn_ops

from ..frame import FRAME_LAYOUT, ChannelConfig, frame_points
from .heads import ABCPredictor, RTPredictor
from .position_conv import position_channel_indices, PositionCachedConv2d
from .roi_heads import Uni6DRoIHeads
from .transform import Uni6DTransform
from .validation import check_images, check_object_points

__all__ = [
    "Uni6D",
    "Uni6D_ResNet50_FPN_Weights",
    "Uni6D_ResNet18_FPN_Weights",
    "uni6d_resnet50_fpn",
    "uni6d_resnet18_fpn",
]

# the loss-weight names of set_loss_weights and the torchvision / Uni6D losses each scales
LOSS_WEIGHT_GROUPS = {
    "rt": ("loss_rt",),
    "abc": ("loss_abc",),
    "mask": ("loss_mask",),
    "box": ("loss_classifier", "loss_box_reg"),
    "rpn": ("loss_objectness", "loss_rpn_box_reg"),
}


# --- model points --------------------------------------------------------------------------


def _farthest_point_indices(points: Tensor, count: int) -> Tensor:
    """Deterministic farthest point sampling from the first point: ``count`` spread-out indices."""
    chosen = torch.zeros(count, dtype=torch.long)
    nearest = torch.full((points.shape[0],), float("inf"), dtype=points.dtype)
    for k in range(1, count):
        nearest = torch.minimum(nearest, (points - points[chosen[k - 1]]).square().sum(dim=-1))
        chosen[k] = nearest.argmax()
    return chosen


def _resample_points(points: Any, num_points: int, class_id: int) -> Tensor:
    """One class's model points as ``[num_points, 3]`` float32, resampled deterministically."""
    where = f"object_points for class {class_id}"
    if isinstance(points, Tensor):
        points = points.detach().cpu()
    try:
        points = torch.as_tensor(np.asarray(points, dtype=np.float64))
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{where} must be an [n, 3] array of points, got {type(points).__name__}") from exc
    if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] == 0:
        raise ValueError(
            f"{where} must be a non-empty [n, 3] array of points (metres), got shape {tuple(points.shape)}"
        )
    check_object_points(points, where=where)
    if points.shape[0] > num_points:
        points = points[_farthest_point_indices(points, num_points)]
    elif points.shape[0] < num_points:
        # cycling keeps every point and the set's shape; the loss is a mean, so repeats weigh little
        points = points[torch.arange(num_points) % points.shape[0]]
    return points.to(torch.float32)


def _object_points_tensor(object_points: Any, num_classes: int, num_points: int) -> Tensor:
    """Per-class model points ``[num_classes, num_points, 3]``; row 0 (background) is zero."""
    expected = (
        f"one point set per class for num_classes={num_classes} (class 0 is the background and is ignored): "
        f"a [{num_classes}, P, 3] tensor, a list of {num_classes} [n, 3] arrays (entry 0 may be None) or a "
        f"dict {{class_id: [n, 3] array}} for ids 1..{num_classes - 1}"
    )
    if isinstance(object_points, Mapping):
        ids = {int(k) for k in object_points}
        missing = sorted(set(range(1, num_classes)) - ids)
        extra = sorted(ids - set(range(1, num_classes)))
        if missing or extra:
            raise ValueError(
                f"object_points has class ids {sorted(ids)}; missing {missing}, unknown {extra}. Expected {expected}"
            )
        per_class = {int(k): v for k, v in object_points.items()}
    elif isinstance(object_points, (Tensor, np.ndarray, Sequence)):
        is_array = isinstance(object_points, (Tensor, np.ndarray))
        if is_array and (object_points.ndim != 3 or object_points.shape[-1] != 3):
            raise ValueError(
                f"object_points tensor must be [num_classes, P, 3], got shape {tuple(object_points.shape)}"
            )
        if len(object_points) != num_classes:
            raise ValueError(f"object_points has {len(object_points)} entries, but the model has {expected}")
        per_class = {k: object_points[k] for k in range(1, num_classes)}
    else:
        raise TypeError(
            f"object_points must be a tensor, a list or a dict, got {type(object_points).__name__}. Expected {expected}"
        )
    table = torch.zeros(num_classes, num_points, 3)
    for class_id, points in per_class.items():
        table[class_id] = _resample_points(points, num_points, class_id)
    return table


def _symmetric_mask(symmetric_classes: Any, num_classes: int) -> Tensor:
    ids = [int(c) for c in symmetric_classes]
    bad = [c for c in ids if not 1 <= c < num_classes]
    if bad:
        raise ValueError(f"symmetric_classes {bad} are not object class ids 1..{num_classes - 1}")
    mask = torch.zeros(num_classes, dtype=torch.bool)
    mask[ids] = True
    return mask


# --- the model -----------------------------------------------------------------------------


class Uni6D(MaskRCNN):
    """Uni6D: Mask R-CNN on RGB-D + UV (+ XY, PE, normals) frames, with an RT and an abc head.

    It is a :class:`~torchvision.models.detection.MaskRCNN`, used the same way; only the images
    and targets carry more.

    The input is a list of ``encode_rgbd`` frames (:class:`~uni6d_tv.RGBDFrame` or plain
    tensors), each ``[8, H, W]`` (``uni6d_tv.FRAME_LAYOUT``); different images can have
    different sizes, and ``K`` is never passed: it is inside the frame. The model derives its
    network channels from the frames (``channels``).

    During training, the targets (list of dict) contain torchvision's

        - boxes (``FloatTensor[N, 4]``): ``[x1, y1, x2, y2]`` boxes in pixels,
        - labels (``Int64Tensor[N]``): class ids, 0 being the background,
        - masks (``UInt8Tensor[N, H, W]``): each instance's (visible) mask,

    and Uni6D's

        - rotations (``FloatTensor[N, 3, 3]``): ``R`` of each instance's pose,
        - translations (``FloatTensor[N, 3]``): ``t`` in metres,
        - obj_coords (``FloatTensor[3, H, W]``): for each pixel, the model-frame point
          ``x_obj`` of the object seen there (any finite value elsewhere: each instance's
          mask selects its pixels).

    :meth:`check_inputs` refuses frames and targets that break these formats (see
    :mod:`uni6d_tv.models.validation`).

    *Convention:* ``x_cam = R x_obj + t`` in the OpenCV camera frame (metres). The model
    returns the weighted losses (``loss_classifier``, ``loss_box_reg``, ``loss_mask``,
    ``loss_objectness``, ``loss_rpn_box_reg``, ``loss_rt``, ``loss_abc``; see
    :meth:`set_loss_weights`), so ``sum(loss_dict.values())`` is the paper's total loss.

    During inference it returns torchvision's ``boxes``, ``labels``, ``scores`` and ``masks``
    plus, for each of the ``N`` detections,

        - rotations (``FloatTensor[N, 3, 3]``), translations (``FloatTensor[N, 3]``, metres),
        - quaternions (``FloatTensor[N, 4]``): the rotations as ``(w, x, y, z)``, ``w >= 0``,
        - obj_coords (``FloatTensor[N, 3, M, M]``, only with ``return_obj_coords``): predicted
          object coordinates on each box's ``M x M`` RoI grid,
        - rotations_rt (``FloatTensor[N, 3, 3]``), translations_rt (``FloatTensor[N, 3]``):
          the RT head's own pose, whatever ``pose_source`` says,
        - pose_fallback (``BoolTensor[N]``): True where ``pose_source`` could not fit and kept
          the pose it started from,
        - with ``return_pose_candidates``, every pose source's rotations, translations and
          fallback flags, under ``uni6d_tv.models.pose_output_keys(source)``.

    ``pose_source`` picks the pose (also settable later, ``model.pose_source = "abc+icp"``):
    one of ``uni6d_tv.models.POSE_SOURCES``, described in :mod:`uni6d_tv.models.pose_sources`.
    ``"rt"`` is the paper's RT head with no post-processing; the others fit and refine the
    pose on the frame's own depth at full resolution and need ``object_points``.

    The channel config is saved in the state dict; loading a checkpoint saved with another
    config is refused.

    Args:
        backbone (nn.Module): as for ``MaskRCNN``; its first convolution must take
            ``channels.num_channels`` inputs (the builders do this).
        num_classes (int, optional): number of classes including the background.
        channels (ChannelConfig or str, optional): the network input, e.g.
            ``ChannelConfig(pe_dim=16)`` or ``"rgbd+uv+xy+pe+nrm"``; default ``ChannelConfig()``
            (all of them). Normalisation comes from it, so ``image_mean`` / ``image_std`` are
            not accepted.
        object_points (Tensor, list or dict, optional): model points per class in metres, model
            frame: a ``[num_classes, P, 3]`` tensor, a list of ``num_classes`` ``[n, 3]`` arrays
            (entry 0, the background, may be None) or a dict ``{class_id: [n, 3]}``. Each set is
            resampled deterministically (farthest point sampling, or cycling when smaller) to
            ``num_model_points`` and kept in the ``roi_heads.object_points`` buffer (so it is in
            the state dict). Needed for training (``loss_rt``).
        symmetric_classes (iterable of int): class ids whose ``loss_rt`` is ADD-S instead of ADD.
        num_model_points (int): the number of model points per class.
        loss_weights (dict[str, float], optional): initial loss weights, keys of
            :meth:`set_loss_weights`; each defaults to 1.
        return_obj_coords (bool): also run the abc head at inference.
        pose_source (str, optional): where inference poses come from (see above). None
            (default) is ``uni6d_tv.models.DEFAULT_POSE_SOURCE`` where the model has
            ``object_points``, else ``"rt"``.
        return_pose_candidates (bool): also return every pose source's candidate, so that one
            pass scores them all.
        rt_head (nn.Module, optional): RT head shared layers, on ``[K, (C + G) * R * R]``: the
            box RoI-pooled features (``C = backbone.out_channels``, ``R`` the box pool's output
            size) and, with ``rt_input_geometry``, the ``G`` RoI-aligned geometry channels;
            default a ``TwoMLPHead`` with ``representation_size`` features.
        rt_predictor (nn.Module, optional): default :class:`~uni6d_tv.models.heads.RTPredictor`
            with ``representation_size`` inputs, regressing ``t`` around ``(0, 0,
            channels.depth_mean)`` in units of ``(xy_std, xy_std, depth_std)``.
        abc_head (nn.Module, optional): default ``MaskRCNNHeads`` with ``mask_head_layers``, on
            ``C`` channels, ``C + 3`` with ``abc_input_colour``.
        abc_predictor (nn.Module, optional): default :class:`~uni6d_tv.models.heads.ABCPredictor`.
        rt_input_geometry (bool): the RT head also reads the network input's non-colour
            channels (depth, UV, XY, PE, normals: whichever ``channels`` has), RoI-aligned on
            the same grid as the features. RoI-Align of the input keeps each cell's original
            coordinates exactly, which the FPN features carry only once trained; the RT head
            learns the translation far sooner (see BENCHMARKS.md). False gives the paper's head.
        abc_input_colour (bool): the abc head also reads the network input's RGB channels,
            RoI-aligned on its grid: each cell's own colour, which the pooled FPN features
            carry only once trained. Where the surface colour tells the position on the
            object it learns the coordinates sooner: on the full demo (12 epochs), the
            ``abc+icp`` pose's ADD(S) AUC was 50.9 with it and 41.0 without, its mean
            rotation error 61° against 77° (BENCHMARKS.md). False (default) gives the paper's
            head.
        rotation_representation (str): the default RT predictor's rotation output:
            ``"quaternion"`` (the paper's) or ``"6d"`` (Zhou et al., CVPR 2019: two columns of
            ``R``, Gram-Schmidt-orthonormalised, continuous over all rotations).
        abc_rois_per_image (int, optional): the abc head trains on at most this many random
            positive RoIs per image (default 32 of the box sampler's up to 128); None trains it
            on all of them, as the mask head. Its loss is an auxiliary one, and on every
            positive RoI the head costs as much as a second mask head.
        representation_size (int): width of the default box and RT heads' FC layers (1024 in
            torchvision and the paper).
        mask_head_layers (sequence of int): channels of the default mask and abc heads' 3x3
            convolutions (four of 256 in torchvision and the paper).
        **kwargs: ``MaskRCNN`` parameters (``min_size``, ``max_size``, RPN and box parameters,
            ``mask_roi_pool``, ...).
    """

    def __init__(
        self,
        backbone: nn.Module,
        num_classes: Optional[int] = None,
        *,
        channels: Union[ChannelConfig, str, None] = None,
        object_points: Any = None,
        symmetric_classes: Any = (),
        num_model_points: int = 500,
        loss_weights: Optional[Mapping] = None,
        return_obj_coords: bool = False,
        pose_source: Optional[str] = None,
        return_pose_candidates: bool = False,
        rt_head: Optional[nn.Module] = None,
        rt_predictor: Optional[nn.Module] = None,
        abc_head: Optional[nn.Module] = None,
        abc_predictor: Optional[nn.Module] = None,
        rt_input_geometry: bool = True,
        abc_input_colour: bool = False,
        rotation_representation: str = "quaternion",
        abc_rois_per_image: Optional[int] = 32,
        representation_size: int = 1024,
        mask_head_layers: Sequence[int] = (256, 256, 256, 256),
        **kwargs: Any,
    ):
        channels = _as_channel_config(channels)
        for key in ("image_mean", "image_std"):
            if key in kwargs:
                raise TypeError(
                    f"Uni6D takes its normalisation from `channels` ({channels.describe()}), not {key}; "
                    "set depth_mean, depth_std, xy_std or reference_size on the ChannelConfig instead"
                )
        first_conv = getattr(getattr(backbone, "body", None), "conv1", None)
        if isinstance(first_conv, nn.Conv2d) and first_conv.in_channels != channels.num_channels:
            raise ValueError(
                f"the backbone's first convolution takes {first_conv.in_channels} channels but the network input has "
                f"{channels.describe()}; build the model with a uni6d_* builder or widen backbone.body.conv1"
            )
        out_channels = backbone.out_channels
        resolution = kwargs["box_roi_pool"].output_size[0] if kwargs.get("box_roi_pool") else 7
        mask_head_layers = tuple(mask_head_layers)
        if representation_size < 1 or not mask_head_layers or min(mask_head_layers) < 1:
            raise ValueError(
                f"representation_size must be >= 1 and mask_head_layers a non-empty sequence of positive widths, "
                f"got {representation_size} and {mask_head_layers}"
            )
        # torchvision's default heads at the requested widths; heads passed in are used as given
        if num_classes is not None and kwargs.get("box_predictor") is None:
            kwargs.setdefault("box_head", TwoMLPHead(out_channels * resolution**2, representation_size))
            kwargs["box_predictor"] = FastRCNNPredictor(representation_size, num_classes)
            kwargs.setdefault("mask_head", MaskRCNNHeads(out_channels, mask_head_layers, 1))
            kwargs.setdefault("mask_predictor", MaskRCNNPredictor(mask_head_layers[-1], 256, num_classes))
            super().__init__(backbone, None, **kwargs)
        else:
            super().__init__(backbone, num_classes, **kwargs)
        base = self.roi_heads
        if num_classes is None:
            num_classes = base.box_predictor.cls_score.out_features
        self.channels = channels
        self.transform = Uni6DTransform(
            self.transform.min_size,
            self.transform.max_size,
            channels,
            self.transform.size_divisible,
            self.transform.fixed_size,
            _skip_resize=self.transform._skip_resize,
        )

        # every network input channel after RGB carries geometry
        geometry_channels = list(range(FRAME_LAYOUT.rgb.stop, channels.num_channels)) if rt_input_geometry else []
        colour_channels = list(range(FRAME_LAYOUT.rgb.start, FRAME_LAYOUT.rgb.stop)) if abc_input_colour else []
        abc_in_channels = out_channels + len(colour_channels)
        if rt_head is None:
            rt_head = TwoMLPHead((out_channels + len(geometry_channels)) * resolution**2, representation_size)
        if rt_predictor is None:
            rt_predictor = RTPredictor(
                representation_size,
                num_classes,
                translation_mean=(0.0, 0.0, channels.depth_mean),
                translation_scale=(channels.xy_std, channels.xy_std, channels.depth_std),
                rotation_representation=rotation_representation,
            )
        points = None if object_points is None else _object_points_tensor(object_points, num_classes, num_model_points)
        self.roi_heads = Uni6DRoIHeads(
            base.box_roi_pool,
            base.box_head,
            base.box_predictor,
            base.proposal_matcher.high_threshold,
            base.proposal_matcher.low_threshold,
            base.fg_bg_sampler.batch_size_per_image,
            base.fg_bg_sampler.positive_fraction,
            base.box_coder.weights,
            base.score_thresh,
            base.nms_thresh,
            base.detections_per_img,
            base.mask_roi_pool,
            base.mask_head,
            base.mask_predictor,
            rt_head=rt_head,
            rt_predictor=rt_predictor,
            abc_head=abc_head if abc_head is not None else MaskRCNNHeads(abc_in_channels, mask_head_layers, 1),
            abc_predictor=abc_predictor if abc_predictor is not None else ABCPredictor(mask_head_layers[-1], num_classes),
            symmetric=_symmetric_mask(symmetric_classes, num_classes),
            object_points=points,
            return_obj_coords=return_obj_coords,
            rt_input_channels=geometry_channels,
            abc_input_channels=colour_channels,
            abc_rois_per_image=abc_rois_per_image,
            pose_source=pose_source,
            return_pose_candidates=return_pose_candidates,
        )
        self._loss_weights = dict.fromkeys(LOSS_WEIGHT_GROUPS, 1.0)
        self.set_loss_weights(**dict(loss_weights or {}))

    # --- losses ------------------------------------------------------------------------------
    @property
    def loss_weights(self) -> Dict[str, float]:
        """The current loss weights (a copy): λ0 ``rt``, λ1 ``abc``, λ2 ``mask``, λ3 ``box``, λ4 ``rpn``."""
        return dict(self._loss_weights)

    def set_loss_weights(self, **weights: float) -> None:
        """Change loss weights, e.g. between epochs: ``model.set_loss_weights(rt=5.0)``.

        Args:
            rt (float): λ0, scales ``loss_rt``.
            abc (float): λ1, scales ``loss_abc``.
            mask (float): λ2, scales ``loss_mask``.
            box (float): λ3, scales ``loss_classifier`` and ``loss_box_reg``.
            rpn (float): λ4, scales ``loss_objectness`` and ``loss_rpn_box_reg``.

        Raises:
            ValueError: an unknown name, or a weight that is negative or not finite.
        """
        unknown = sorted(set(weights) - set(LOSS_WEIGHT_GROUPS))
        if unknown:
            raise ValueError(f"unknown loss weights {unknown}; expected any of {list(LOSS_WEIGHT_GROUPS)}")
        for name, value in weights.items():
            value = float(value)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"loss weight {name}={value} must be finite and non-negative")
            self._loss_weights[name] = value

    # --- model points ------------------------------------------------------------------------
    @property
    def object_points(self) -> Optional[Tensor]:
        """``[num_classes, P, 3]`` model points per class (metres), or None."""
        return self.roi_heads.object_points

    @property
    def return_obj_coords(self) -> bool:
        """Whether inference runs the abc head and returns ``obj_coords``."""
        return self.roi_heads.return_obj_coords

    @return_obj_coords.setter
    def return_obj_coords(self, value: bool) -> None:
        self.roi_heads.return_obj_coords = bool(value)

    @property
    def pose_source(self) -> str:
        """Where inference poses come from, one of ``uni6d_tv.models.POSE_SOURCES`` (see the class docstring)."""
        return self.roi_heads.pose_source

    @pose_source.setter
    def pose_source(self, value: Optional[str]) -> None:
        self.roi_heads.pose_source = value

    @property
    def return_pose_candidates(self) -> bool:
        """Whether inference also returns every pose source's candidate (``pose_output_keys``)."""
        return self.roi_heads.return_pose_candidates

    @return_pose_candidates.setter
    def return_pose_candidates(self, value: bool) -> None:
        self.roi_heads.return_pose_candidates = bool(value)

    # --- forward -----------------------------------------------------------------------------
    def check_inputs(self, images: Any, targets: Any = None) -> None:
        """The entry checks of :meth:`forward`, run before anything reads the data.

        Frames: a non-empty list of finite ``[8, H, W]`` frames of the model's dtype. In
        training, one target per frame with the fields of the class docstring, checked by
        :meth:`Uni6DRoIHeads.check_targets <uni6d_tv.models.Uni6DRoIHeads.check_targets>`
        (finite values, matching counts, rotations, labels ``1..num_classes-1``, metres).

        Raises:
            TypeError, ValueError: naming the image index, the field and what was expected.
        """
        image_sizes = check_images(images, channels=self.channels, dtype=next(self.parameters()).dtype)
        if self.training:
            self.roi_heads.check_targets(targets, image_sizes)

    def forward(
        self, images: List[Tensor], targets: Optional[List[Dict[str, Tensor]]] = None
    ) -> Union[Dict[str, Tensor], List[Dict[str, Tensor]]]:
        """Train (weighted losses) or predict; see the class docstring.

        The steps are ``GeneralizedRCNN.forward``'s, except that the RoI heads also receive the
        batched network input (their RT head reads its geometry channels). It is passed as an
        argument, never kept on a module, so one model serves several threads at once.

        Args:
            images (list[Tensor]): ``[8, H, W]`` ``encode_rgbd`` frames.
            targets (list[dict[str, Tensor]], optional): needed in training.

        Returns:
            dict[str, Tensor] or list[dict[str, Tensor]]: weighted losses in training,
            detections in eval mode.
        """
        self.check_inputs(images, targets)
        original_image_sizes: List[Tuple[int, int]] = [(img.shape[-2], img.shape[-1]) for img in images]
        batch, targets = self.transform(images, targets)
        if targets is not None:
            _check_degenerate_boxes(targets)
        features = self.backbone(batch.tensors)
        proposals, proposal_losses = self.rpn(batch, features, targets)
        # the pose fits read the frames' own metres at their full resolution, not the resized input
        camera_points = None if self.training or not self.roi_heads.fits_poses else _batched_camera_points(images)
        detections, detector_losses = self.roi_heads(
            features, proposals, batch.image_sizes, targets, network_input=batch.tensors,
            camera_points=camera_points, original_image_sizes=original_image_sizes,
        )  # fmt: skip
        if not self.training:
            return self.transform.postprocess(detections, batch.image_sizes, original_image_sizes)
        losses = {**detector_losses, **proposal_losses}
        weight_of = {loss: self._loss_weights[group] for group, losses in LOSS_WEIGHT_GROUPS.items() for loss in losses}
        return {name: value * weight_of.get(name, 1.0) for name, value in losses.items()}

    # --- checkpoints -------------------------------------------------------------------------
    def get_extra_state(self) -> Tensor:
        """The channel config, as the UTF-8 bytes of its JSON in a ``uint8`` tensor.

        A tensor rather than a dict: ``torch.jit.trace`` and ``torch.onnx.export`` require
        every state-dict entry to be a tensor.
        """
        encoded = json.dumps(self.channels.to_dict(), sort_keys=True).encode("utf-8")
        return torch.tensor(list(encoded), dtype=torch.uint8)

    def set_extra_state(self, state: Any) -> None:
        try:
            if isinstance(state, Tensor):
                state = json.loads(bytes(state.tolist()).decode("utf-8"))
            else:  # 0.2.0 checkpoints: {"channels": {...}}
                state = state["channels"]
            saved = ChannelConfig.from_dict(dict(state))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"the checkpoint's Uni6D extra state is not a channel config: {state!r}") from exc
        if saved != self.channels:
            raise ValueError(
                f"this checkpoint was saved by a Uni6D model with input {saved.describe()} "
                f"(ChannelConfig(**{saved.to_dict()})), but this model has {self.channels.describe()} "
                f"(ChannelConfig(**{self.channels.to_dict()})). Build the model with channels=ChannelConfig(**"
                f"{saved.to_dict()}) to load it."
            )


def _check_degenerate_boxes(targets: List[Dict[str, Tensor]]) -> None:
    """torchvision's check, after the transform: every box has a positive width and height."""
    for index, target in enumerate(targets):
        boxes = target["boxes"]
        degenerate = (boxes[:, 2:] <= boxes[:, :2]).any(dim=1)
        if degenerate.any():
            torch._assert(
                False,
                "All bounding boxes should have positive height and width. "
                f"Found invalid box {boxes[degenerate][0].tolist()} for target at index {index}.",
            )


def _batched_camera_points(images: List[Tensor]) -> Tensor:
    """``[B, 3, H, W]`` the frames' camera points ``(x, y, d)``, zero-padded to the largest frame."""
    height = max(img.shape[-2] for img in images)
    width = max(img.shape[-1] for img in images)
    batch = images[0].new_zeros(len(images), 3, height, width)
    for target, img in zip(batch, images):
        target[:, : img.shape[-2], : img.shape[-1]].copy_(frame_points(img))
    return batch


def _as_channel_config(channels: Union[ChannelConfig, str, None]) -> ChannelConfig:
    if channels is None:
        return ChannelConfig()
    if isinstance(channels, str):
        return ChannelConfig.parse(channels)
    if isinstance(channels, ChannelConfig):
        return channels
    raise TypeError(
        f"channels must be a ChannelConfig or a spec string like 'rgbd+uv+pe', got {type(channels).__name__}"
    )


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


def _num_classes_from_points(object_points: Any) -> Optional[int]:
    if object_points is None:
        return None
    if isinstance(object_points, Mapping):
        return max(int(k) for k in object_points) + 1
    return len(object_points)


def _uni6d_resnet_fpn(
    resnet_fn: Callable[..., nn.Module],
    weights_enum: type,
    backbone_weights_enum: type,
    weights: Any,
    num_classes: Optional[int],
    weights_backbone: Any,
    trainable_backbone_layers: Optional[int],
    fpn_channels: int,
    kwargs: Dict[str, Any],
) -> Uni6D:
    weights = weights_enum.verify(weights)
    if weights is not None:
        weights_backbone = None
        num_classes = _ovewrite_value_param("num_classes", num_classes, len(weights.meta["categories"]))
    else:
        weights_backbone = _resolve_backbone_weights(weights_backbone, backbone_weights_enum)
        if num_classes is None and kwargs.get("box_predictor") is None:
            num_classes = _num_classes_from_points(kwargs.get("object_points")) or 22

    is_trained = weights is not None or weights_backbone is not None
    trainable_backbone_layers = _validate_trainable_layers(is_trained, trainable_backbone_layers, 5, 3)
    norm_layer = misc_nn_ops.FrozenBatchNorm2d if is_trained else nn.BatchNorm2d
    resnet = resnet_fn(weights=None, norm_layer=norm_layer)
    if weights_backbone is not None:
        resnet.load_state_dict(_cached_state_dict(weights_backbone))
    channels = _as_channel_config(kwargs.pop("channels", None))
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
            (torchvision's and the paper's 256; the CPU demo's 64 trains its step about twice
            as fast, ``benchmarks/bench_demo_step.py``).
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
    return _uni6d_resnet_fpn(
        resnet50,
        Uni6D_ResNet50_FPN_Weights,
        ResNet50_Weights,
        weights,
        num_classes,
        weights_backbone,
        trainable_backbone_layers,
        fpn_channels,
        kwargs,
    )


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
    return _uni6d_resnet_fpn(
        resnet18,
        Uni6D_ResNet18_FPN_Weights,
        ResNet18_Weights,
        weights,
        num_classes,
        weights_backbone,
        trainable_backbone_layers,
        fpn_channels,
        kwargs,
    )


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
