"""The Uni6D model (Jiang et al., CVPR 2022) as a torchvision ``MaskRCNN``.

Its builders, ``uni6d_resnet50_fpn`` and ``uni6d_resnet18_fpn``, are in
:mod:`uni6d_tv.models.builders`; its own options are checked by
:class:`~uni6d_tv.models.options.Uni6DOptions`.
"""

import json
from collections.abc import Mapping, Sequence
from typing import Any, Dict, List, Optional, Tuple, Union

import torch
from torch import nn, Tensor
from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
from torchvision.models.detection.mask_rcnn import MaskRCNN, MaskRCNNHeads, MaskRCNNPredictor

from ..frame import FRAME_LAYOUT, ChannelConfig, frame_points
from .heads import ABCPredictor, RTPredictor
from .object_points import object_points_table, symmetric_class_mask
from .options import LOSS_WEIGHT_GROUPS, Uni6DOptions, check_loss_weights
from .roi_heads import Uni6DRoIHeads
from .transform import Uni6DTransform
from .validation import check_images

__all__ = ["Uni6D"]


# --- the model -----------------------------------------------------------------------------


class Uni6D(MaskRCNN):
    """Uni6D: Mask R-CNN on RGB-D + UV (+ XY, PE, normals) frames, with an RT and an abc head.

    It is a :class:`~torchvision.models.detection.MaskRCNN`, used the same way; only the images
    and targets carry more.

    The input is a list of ``encode_rgbd`` frames (:class:`~uni6d_tv.RGBDFrame` or plain
    tensors), each ``[8, H, W]`` with the channels of :class:`~uni6d_tv.tv_tensors.FrameLayout`;
    different images can have different sizes, and ``K`` is never passed: it is inside the frame. The model derives its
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
    :mod:`uni6d_tv.models.validation`), once per forward: the transform and the RoI heads
    read what it checked.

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

    ``pose_source`` picks the pose (also settable later, e.g. ``model.pose_source =
    uni6d_tv.models.DEFAULT_POSE_SOURCE``): one of ``uni6d_tv.models.POSE_SOURCES``, described
    in :mod:`uni6d_tv.models.pose_sources`.
    ``"rt"`` is the paper's RT head with no post-processing; the others fit and refine the
    pose on the frame's own depth at full resolution and need ``object_points``.

    The channel config is saved in the state dict; loading a checkpoint saved with another
    config is refused.

    Uni6D's own options (the arguments below but ``backbone``, ``num_classes``, the four heads
    and ``**kwargs``) are checked by :class:`~uni6d_tv.models.options.Uni6DOptions` before any
    head is built.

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
            learns the translation far sooner. False gives the paper's head.
        abc_input_colour (bool): the abc head also reads the network input's RGB channels,
            RoI-aligned on its grid: each cell's own colour, which the pooled FPN features
            carry only once trained. Where the surface colour tells the position on the
            object it learns the coordinates sooner, and the poses fitted to them improve.
            False (default) gives the paper's head.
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
        options = Uni6DOptions(
            channels=channels,
            object_points=object_points,
            symmetric_classes=symmetric_classes,
            num_model_points=num_model_points,
            loss_weights=loss_weights,
            return_obj_coords=return_obj_coords,
            pose_source=pose_source,
            return_pose_candidates=return_pose_candidates,
            rt_input_geometry=rt_input_geometry,
            abc_input_colour=abc_input_colour,
            rotation_representation=rotation_representation,
            abc_rois_per_image=abc_rois_per_image,
            representation_size=representation_size,
            mask_head_layers=mask_head_layers,
        )
        channels = options.channels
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
        # torchvision's default heads at the requested widths (in its order, which sets their
        # initial weights); heads passed in are used as given
        maskrcnn_num_classes = num_classes
        if num_classes is not None and kwargs.get("box_predictor") is None:
            widths, size = options.mask_head_layers, options.representation_size
            if kwargs.get("box_head") is None:
                kwargs["box_head"] = TwoMLPHead(out_channels * resolution**2, size)
            kwargs["box_predictor"] = FastRCNNPredictor(size, num_classes)
            if kwargs.get("mask_head") is None:
                kwargs["mask_head"] = MaskRCNNHeads(out_channels, widths, 1)
            if kwargs.get("mask_predictor") is None:
                kwargs["mask_predictor"] = MaskRCNNPredictor(widths[-1], 256, num_classes)
            maskrcnn_num_classes = None  # MaskRCNN takes num_classes or a box predictor, not both
        super().__init__(
            backbone, maskrcnn_num_classes, image_mean=channels.image_mean, image_std=channels.image_std, **kwargs
        )
        if num_classes is None:
            num_classes = self.roi_heads.box_predictor.cls_score.out_features
        self.channels = channels
        # MaskRCNN built torchvision's transform and RoI heads; Uni6D extends both, as MaskRCNN
        # adds its mask branch to the RoI heads that FasterRCNN builds
        self.transform = Uni6DTransform.extend(self.transform, channels)
        self.roi_heads = Uni6DRoIHeads.extend(
            self.roi_heads,
            **self._pose_heads(options, num_classes, out_channels, resolution, rt_head, rt_predictor, abc_head, abc_predictor),
        )
        self._loss_weights = {**dict.fromkeys(LOSS_WEIGHT_GROUPS, 1.0), **options.loss_weights}

    @staticmethod
    def _pose_heads(
        options: Uni6DOptions,
        num_classes: int,
        out_channels: int,
        resolution: int,
        rt_head: Optional[nn.Module],
        rt_predictor: Optional[nn.Module],
        abc_head: Optional[nn.Module],
        abc_predictor: Optional[nn.Module],
    ) -> Dict[str, Any]:
        """The keyword arguments of :meth:`Uni6DRoIHeads.extend`: the RT and abc heads (the
        defaults built for those not given, in this order) and the pose settings."""
        channels = options.channels
        # every network input channel after RGB carries geometry
        geometry = list(range(FRAME_LAYOUT.rgb.stop, channels.num_channels)) if options.rt_input_geometry else []
        colour = list(range(FRAME_LAYOUT.rgb.start, FRAME_LAYOUT.rgb.stop)) if options.abc_input_colour else []
        widths, size = options.mask_head_layers, options.representation_size
        if rt_head is None:
            rt_head = TwoMLPHead((out_channels + len(geometry)) * resolution**2, size)
        if rt_predictor is None:
            rt_predictor = RTPredictor(
                size,
                num_classes,
                translation_mean=(0.0, 0.0, channels.depth_mean),
                translation_scale=(channels.xy_std, channels.xy_std, channels.depth_std),
                rotation_representation=options.rotation_representation,
            )
        points = options.object_points
        return dict(
            rt_head=rt_head,
            rt_predictor=rt_predictor,
            abc_head=abc_head if abc_head is not None else MaskRCNNHeads(out_channels + len(colour), widths, 1),
            abc_predictor=abc_predictor if abc_predictor is not None else ABCPredictor(widths[-1], num_classes),
            symmetric=symmetric_class_mask(options.symmetric_classes, num_classes),
            object_points=None if points is None else object_points_table(points, num_classes, options.num_model_points),
            return_obj_coords=options.return_obj_coords,
            rt_input_channels=geometry,
            abc_input_channels=colour,
            abc_rois_per_image=options.abc_rois_per_image,
            pose_source=options.pose_source,
            return_pose_candidates=options.return_pose_candidates,
        )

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
        self._loss_weights.update(check_loss_weights(weights))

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
            else:  # checkpoints from before the state was a tensor: {"channels": {...}}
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
