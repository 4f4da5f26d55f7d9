"""Uni6D's RoI heads: Mask R-CNN's box and mask branches plus the RT and abc heads.

:class:`Uni6DRoIHeads` wires the pose heads and their losses (:mod:`uni6d_tv.models.losses`)
into torchvision's :class:`~torchvision.models.detection.roi_heads.RoIHeads` flow, split into
``_forward_box``, ``_forward_mask``, ``_forward_pose`` and ``_forward_abc``; the pose sources
(:mod:`uni6d_tv.models.pose_sources`) turn the heads' outputs into the inference poses.

Convention: poses map object to camera, ``x_cam = R x_obj + t``, with ``t`` in metres in the
OpenCV camera frame; quaternions are ``(w, x, y, z)``; object coordinates and model points are
``x_obj`` in metres in the object's model frame.
"""

import contextlib
from typing import Any, Dict, List, NamedTuple, Optional, Sequence, Tuple

import torch
from torch import nn, Tensor
from torchvision.models.detection.roi_heads import fastrcnn_loss, maskrcnn_inference, maskrcnn_loss, RoIHeads
from torchvision.models.detection.transform import resize_boxes
from torchvision.ops import roi_align

from ..geometry import quaternion_to_rotation_matrix, rotation_6d_to_matrix, rotation_matrix_to_quaternion
from ..pose import Correspondences, pasted_mask_values, roi_grid_pixels, sample_box_points, sample_roi_grid
from .losses import loss_abc, loss_rt
from .module_subclass import module_as_subclass
from .options import check_abc_rois_per_image, check_pose_source
from .pose_sources import (
    DEFAULT_POSE_SOURCE,
    MASK_THRESHOLD,
    POSE_SOURCES,
    PoseEstimate,
    PoseInputs,
    estimate_poses,
    pose_output_keys,
    required_sources,
)
from .validation import check_object_points, check_targets

__all__ = ["Uni6DRoIHeads"]


def _gather_matched(targets: List[Dict[str, Tensor]], matched_idxs: List[Tensor], key: str) -> Tensor:
    """One per-instance target field for every RoI: ``targets[i][key][matched_idxs[i]]``, batched."""
    return torch.cat([t[key][idxs] for t, idxs in zip(targets, matched_idxs)])


def _channels(images: Tensor, channels: List[int]) -> Tensor:
    """``images[:, channels]``; a run of consecutive channels as a slice, so that it is not copied."""
    first = channels[0]
    if channels == list(range(first, first + len(channels))):
        return images[:, first : first + len(channels)]
    return images[:, channels]


def _pool_input(network_input: Optional[Tensor], channels: List[int], boxes: List[Tensor], size: int, reader: str) -> Tensor:
    """``[K, len(channels), size, size]``: network input channels RoI-aligned on a head's grid.

    The RoI poolers' grid (sampling ratio 2) on the unscaled input, so each cell holds the
    input's values there, and the geometry channels their original coordinates.
    """
    if network_input is None:
        raise ValueError(
            f"{reader} reads network input channels {channels}: pass network_input, the [B, C, H, W] batched "
            "network input, to the RoI heads (Uni6D.forward does)"
        )
    return roi_align(_channels(network_input, channels), boxes, (size, size), 1.0, 2)


def _select_class(per_class: Tensor, labels: Tensor) -> Tensor:
    """The prediction of each RoI's own class: ``[K, num_classes, ...]`` -> ``[K, ...]``."""
    return per_class[torch.arange(labels.shape[0], device=labels.device), labels]


def _scatter_per_image(outputs: Dict[str, Tensor], rois: "_RoIs", result: List[Dict[str, Tensor]]) -> None:
    """Split per-RoI outputs ``[K, ...]`` into each image's result dict (floats as float32)."""
    per_image = [b.shape[0] for b in rois.boxes]
    for key, value in outputs.items():
        value = value.float() if value.is_floating_point() else value
        for r, v in zip(result, value.split(per_image)):
            r[key] = v


class _RoIs(NamedTuple):
    """The RoIs the mask and pose heads run on, per image: the positive training samples, or
    the detections at inference (where ``matched_idxs`` is None)."""

    boxes: List[Tensor]
    labels: List[Tensor]
    matched_idxs: Optional[List[Tensor]]


def _sample_rois(rois: _RoIs, per_image: int) -> Tuple[Tensor, _RoIs]:
    """At most ``per_image`` random RoIs of each image, and their rows in the concatenated RoIs."""
    rows, kept, start = [], [], 0
    for boxes in rois.boxes:
        keep = torch.randperm(len(boxes), device=boxes.device)[:per_image]
        rows.append(keep + start)
        kept.append(keep)
        start += len(boxes)
    subset = _RoIs(
        boxes=[b[k] for b, k in zip(rois.boxes, kept)],
        labels=[lab[k] for lab, k in zip(rois.labels, kept)],
        matched_idxs=[m[k] for m, k in zip(rois.matched_idxs, kept)],
    )
    return torch.cat(rows), subset


class Uni6DRoIHeads(RoIHeads):
    """Mask R-CNN's RoI heads with Uni6D's RT head and abc head.

    Training adds ``loss_rt`` (:func:`loss_rt` on the class's model points) and ``loss_abc``
    (:func:`loss_abc`) to torchvision's ``loss_classifier``, ``loss_box_reg`` and
    ``loss_mask``. Both pose heads run on the positive RoIs, whose ground truth (rotation,
    translation, instance) comes from the proposal matching. At inference each detection gains
    ``rotations`` ``[N, 3, 3]``, ``translations`` ``[N, 3]`` (metres) and ``quaternions``
    ``[N, 4]`` ``(w, x, y, z)`` with ``w >= 0``, all float32; with ``return_obj_coords`` also
    ``obj_coords`` ``[N, 3, M, M]``, the predicted object coordinates on each box's RoI grid
    (the abc head is otherwise skipped at inference).

    ``pose_source`` says where ``rotations`` / ``translations`` / ``quaternions`` come from:
    one of :data:`~uni6d_tv.models.pose_sources.POSE_SOURCES`, described in
    :mod:`uni6d_tv.models.pose_sources`. Every source but ``"rt"`` reads the frames' camera
    points at full resolution, which :class:`~uni6d_tv.models.Uni6D` passes as
    ``camera_points``. Every detection also gets the RT head's own pose, ``rotations_rt``
    ``[N, 3, 3]`` and ``translations_rt`` ``[N, 3]``, and ``pose_fallback`` ``[N]`` bool: True
    where the source could not fit and kept the pose it started from. With
    ``return_pose_candidates`` every source's pose is returned as well, under
    :func:`~uni6d_tv.models.pose_sources.pose_output_keys`.

    The first arguments are :class:`~torchvision.models.detection.roi_heads.RoIHeads`'s; the
    pose heads' follow as keywords (:meth:`extend` adds them to an existing ``RoIHeads``).

    Args:
        rt_head (nn.Module): shared layers on the box RoI-pooled features.
        rt_predictor (nn.Module): maps ``rt_head``'s output to per-class quaternions
            ``[K, C, 4]`` (or 6D rotations ``[K, C, 6]``) and translations ``[K, C, 3]`` (see
            :class:`~uni6d_tv.models.heads.RTPredictor`).
        abc_head (nn.Module): convolutions on the mask RoI-pooled features.
        abc_predictor (nn.Module): maps ``abc_head``'s output to per-class coordinates
            ``[K, C, 3, M, M]`` (see :class:`~uni6d_tv.models.heads.ABCPredictor`).
        symmetric (Tensor): ``[C]`` bool, the classes whose ``loss_rt`` is ADD-S.
        object_points (Tensor, optional): ``[C, P, 3]`` model points per class (metres, model
            frame; row 0, the background, unused). Needed for training; a checkpoint's are
            adopted on load.
        return_obj_coords (bool): run the abc head at inference and return ``obj_coords``.
        rt_input_channels (sequence of int): network input channels that the RT head reads
            RoI-aligned next to the pooled features; :meth:`forward` then needs the batched
            network input (:class:`~uni6d_tv.models.Uni6D` passes it).
        abc_input_channels (sequence of int): network input channels that the abc head reads
            RoI-aligned on its grid next to the mask RoI-pooled features (its first
            convolution then takes them too); :meth:`forward` then needs the network input.
        abc_rois_per_image (int, optional): in training, the abc head runs on at most this many
            of each image's positive RoIs, drawn at random; None runs it on all of them.
        pose_source (str, optional): one of :data:`POSE_SOURCES`, see above; None (default)
            is :data:`DEFAULT_POSE_SOURCE` where the model has ``object_points``, else ``"rt"``.
        return_pose_candidates (bool): also return every pose source's candidate.
    """

    def __init__(
        self,
        box_roi_pool: nn.Module,
        box_head: nn.Module,
        box_predictor: nn.Module,
        fg_iou_thresh: float,
        bg_iou_thresh: float,
        batch_size_per_image: int,
        positive_fraction: float,
        bbox_reg_weights: Optional[Tuple[float, float, float, float]],
        score_thresh: float,
        nms_thresh: float,
        detections_per_img: int,
        mask_roi_pool: nn.Module,
        mask_head: nn.Module,
        mask_predictor: nn.Module,
        **pose_heads: Any,
    ):
        super().__init__(
            box_roi_pool,
            box_head,
            box_predictor,
            fg_iou_thresh,
            bg_iou_thresh,
            batch_size_per_image,
            positive_fraction,
            bbox_reg_weights,
            score_thresh,
            nms_thresh,
            detections_per_img,
            mask_roi_pool=mask_roi_pool,
            mask_head=mask_head,
            mask_predictor=mask_predictor,
        )
        self._add_pose_heads(**pose_heads)

    @classmethod
    def extend(cls, roi_heads: RoIHeads, **pose_heads) -> "Uni6DRoIHeads":
        """torchvision's Mask R-CNN ``roi_heads`` with the pose heads added, as ``MaskRCNN``
        adds its mask head to the RoI heads that ``FasterRCNN`` builds.

        The result holds ``roi_heads``' own modules and settings (its box and mask branches,
        matcher, sampler, thresholds), not copies; ``roi_heads`` is not to be used after.

        Args:
            roi_heads (RoIHeads): Mask R-CNN RoI heads (with ``mask_roi_pool``, ``mask_head``
                and ``mask_predictor``).
            **pose_heads: the keyword arguments of the constructor (``rt_head``, ...).
        """
        heads = module_as_subclass(roi_heads, cls)
        heads._add_pose_heads(**pose_heads)
        return heads

    def _add_pose_heads(
        self,
        *,
        rt_head: nn.Module,
        rt_predictor: nn.Module,
        abc_head: nn.Module,
        abc_predictor: nn.Module,
        symmetric: Tensor,
        object_points: Optional[Tensor] = None,
        return_obj_coords: bool = False,
        rt_input_channels: Sequence[int] = (),
        abc_input_channels: Sequence[int] = (),
        abc_rois_per_image: Optional[int] = None,
        pose_source: Optional[str] = None,
        return_pose_candidates: bool = False,
    ) -> None:
        if not self.has_mask():
            raise ValueError(
                "Uni6DRoIHeads needs mask_roi_pool, mask_head and mask_predictor (the abc head shares the mask RoIs)"
            )
        self.rt_head = rt_head
        self.rt_predictor = rt_predictor
        self.abc_head = abc_head
        self.abc_predictor = abc_predictor
        self.return_obj_coords = return_obj_coords
        self.abc_rois_per_image = check_abc_rois_per_image(abc_rois_per_image)
        self.rt_input_channels = list(rt_input_channels)
        self.abc_input_channels = list(abc_input_channels)
        self.register_buffer("symmetric", symmetric.to(torch.bool))
        self.register_buffer("object_points", object_points)
        self.return_pose_candidates = return_pose_candidates
        self.pose_source = pose_source

    @property
    def pose_source(self) -> str:
        """Where the inference poses come from: one of :data:`POSE_SOURCES`.

        Unset, it is :data:`DEFAULT_POSE_SOURCE` where the model has model points, else ``"rt"``.
        """
        if self.requested_pose_source is not None:
            return self.requested_pose_source
        return DEFAULT_POSE_SOURCE if self.object_points is not None else "rt"

    @pose_source.setter
    def pose_source(self, value: Optional[str]) -> None:
        check_pose_source(value)
        #: the pose source set by the user, or None for the default (:attr:`pose_source`)
        self.requested_pose_source = value

    @property
    def fits_poses(self) -> bool:
        """Whether inference runs a pose source beyond the RT head (and so needs ``camera_points``)."""
        return self.return_pose_candidates or self.pose_source != "rt"

    # --- targets -----------------------------------------------------------------------------
    def check_targets(
        self, targets: Optional[List[Dict[str, Tensor]]], image_sizes: Optional[List[Tuple[int, int]]] = None
    ) -> None:
        """Check training targets and model points (see :func:`uni6d_tv.models.validation.check_targets`).

        Args:
            targets (list[dict[str, Tensor]]): one target per image.
            image_sizes (list[tuple[int, int]], optional): the images' ``(H, W)``, to check that
                there is one target per image and that the masks have the image's size.

        Raises:
            TypeError, ValueError: naming the image index and the field.
        """
        check_targets(targets, num_classes=self.symmetric.numel(), image_sizes=image_sizes)
        if self.object_points is not None:
            check_object_points(self.object_points, where="roi_heads.object_points")

    # --- forward -----------------------------------------------------------------------------
    def forward(
        self,
        features: Dict[str, Tensor],
        proposals: List[Tensor],
        image_shapes: List[Tuple[int, int]],
        targets: Optional[List[Dict[str, Tensor]]] = None,
        network_input: Optional[Tensor] = None,
        camera_points: Optional[Tensor] = None,
        original_image_sizes: Optional[List[Tuple[int, int]]] = None,
    ) -> Tuple[List[Dict[str, Tensor]], Dict[str, Tensor]]:
        """Detect, segment and estimate poses (see the class docstring for the outputs).

        Args:
            features (dict[str, Tensor]): backbone feature maps.
            proposals (list[Tensor]): per image, ``[R_i, 4]`` RPN proposals.
            image_shapes (list[tuple[int, int]]): per image, the resized ``(H, W)``.
            targets (list[dict[str, Tensor]], optional): training targets, with the keys of
                :class:`~uni6d_tv.models.Uni6D`.
            network_input (Tensor, optional): ``[B, C, H, W]`` the batched, normalised network
                input the features were computed from; needed when ``rt_input_channels`` is set.
            camera_points (Tensor, optional): ``[B, 3, H, W]`` the frames' camera points
                ``(x, y, d)`` in metres at their original resolution (zero-padded to one size,
                0 where depth is missing); needed at inference when :attr:`fits_poses`.
            original_image_sizes (list[tuple[int, int]], optional): per image, the frame's
                ``(H, W)`` before resizing, to map the boxes onto ``camera_points``; default
                ``image_shapes``.

        Returns:
            tuple[list[dict[str, Tensor]], dict[str, Tensor]]: detections (empty in training)
            and losses (empty at inference).
        """
        # the targets' types and values are checked by check_targets, which torchvision's
        # select_training_samples calls; at inference targets are not read
        if self.training:
            if self.object_points is None:
                raise ValueError(
                    "training Uni6D needs object_points, the model points per class that loss_rt (ADD) measures: "
                    "pass object_points=... to the model or its builder"
                )
            proposals, matched_idxs, labels, regression_targets = self.select_training_samples(proposals, targets)
            box_pooled = self.box_roi_pool(features, proposals, image_shapes)
            result, losses = self._forward_box(box_pooled, proposals, image_shapes, labels, regression_targets)
            positive = [torch.where(image_labels > 0)[0] for image_labels in labels]
            rois = _RoIs(
                boxes=[p[pos] for p, pos in zip(proposals, positive)],
                labels=[lab[pos] for lab, pos in zip(labels, positive)],
                matched_idxs=[m[pos] for m, pos in zip(matched_idxs, positive)],
            )
            # the RT head pools the positives on the box pooler's grid, which the box head has
            # just done: RoI-Align pools each RoI on its own, so these rows are the same values
            # without a second RoI-Align (and its backward) over the positives
            pose_pooled = box_pooled[torch.where(torch.cat(labels) > 0)[0]]
        else:
            box_pooled = self.box_roi_pool(features, proposals, image_shapes)
            result, losses = self._forward_box(box_pooled, proposals, image_shapes)
            rois = _RoIs(boxes=[r["boxes"] for r in result], labels=[r["labels"] for r in result], matched_idxs=None)
            pose_pooled = self.box_roi_pool(features, rois.boxes, image_shapes)

        mask_features = self.mask_roi_pool(features, rois.boxes, image_shapes)
        losses.update(self._forward_mask(mask_features, rois, targets, result))
        if self.training:
            losses.update(self._forward_pose(pose_pooled, rois, targets, network_input))
            losses.update(self._forward_abc(mask_features, rois, targets, network_input))
            return result, losses
        rt = self._forward_pose(pose_pooled, rois, targets, network_input)
        sources = (POSE_SOURCES if self.return_pose_candidates else (self.pose_source,)) if self.fits_poses else ()
        needed = required_sources(sources)
        if self.object_points is None and any(s.needs_model_points for s in needed):
            raise ValueError(
                f"pose sources {[s.name for s in needed if s.needs_model_points]} refine the pose against the model "
                "points: pass object_points=... to the model or its builder"
            )
        needs_abc = self.return_obj_coords or any(s.needs_abc for s in needed)
        coords = self._forward_abc(mask_features, rois, targets, network_input) if needs_abc else None
        estimates: Dict[str, PoseEstimate] = {}
        if sources:
            # geometry in full precision, whatever autocast the network runs under
            with torch.autocast(rt[0].device.type, enabled=False):
                refines = any(s.needs_model_points for s in needed)
                inputs = self._pose_inputs(rt, coords, rois, result, camera_points, image_shapes, original_image_sizes, refines)
                estimates = estimate_poses(sources, inputs)
        outputs = self._pose_outputs(rt, estimates)
        if self.return_obj_coords:
            outputs["obj_coords"] = coords
        _scatter_per_image(outputs, rois, result)
        return result, losses

    def _forward_box(
        self,
        box_pooled: Tensor,
        proposals: List[Tensor],
        image_shapes: List[Tuple[int, int]],
        labels: Optional[List[Tensor]] = None,
        regression_targets: Optional[List[Tensor]] = None,
    ) -> Tuple[List[Dict[str, Tensor]], Dict[str, Tensor]]:
        box_features = self.box_head(box_pooled)
        class_logits, box_regression = self.box_predictor(box_features)
        if self.training:
            loss_classifier, loss_box_reg = fastrcnn_loss(class_logits, box_regression, labels, regression_targets)
            return [], {"loss_classifier": loss_classifier, "loss_box_reg": loss_box_reg}
        boxes, scores, labels = self.postprocess_detections(class_logits, box_regression, proposals, image_shapes)
        return [{"boxes": b, "labels": lab, "scores": s} for b, lab, s in zip(boxes, labels, scores)], {}

    def _forward_mask(
        self,
        mask_features: Tensor,
        rois: _RoIs,
        targets: Optional[List[Dict[str, Tensor]]],
        result: List[Dict[str, Tensor]],
    ) -> Dict[str, Tensor]:
        mask_logits = self.mask_predictor(self.mask_head(mask_features))
        if self.training:
            gt_masks = [t["masks"] for t in targets]
            gt_labels = [t["labels"] for t in targets]
            return {"loss_mask": maskrcnn_loss(mask_logits, rois.boxes, gt_masks, gt_labels, rois.matched_idxs)}
        for mask_prob, r in zip(maskrcnn_inference(mask_logits, rois.labels), result):
            r["masks"] = mask_prob
        return {}

    def _forward_pose(
        self,
        pooled: Tensor,
        rois: _RoIs,
        targets: Optional[List[Dict[str, Tensor]]],
        network_input: Optional[Tensor],
    ):
        """The RT head on ``pooled``, ``[K, C, S, S]`` the box pooler's features of ``rois``: its
        loss in training, its ``(rotations, translations, quaternions)`` at inference."""
        labels = torch.cat(rois.labels)
        if self.rt_input_channels:
            geometry = _pool_input(network_input, self.rt_input_channels, rois.boxes, pooled.shape[-1], "the RT head")
            pooled = torch.cat([pooled.flatten(1), geometry.flatten(1)], dim=1)
        pose_features = self.rt_head(pooled)
        rotation_params, translations = self.rt_predictor(pose_features)
        rotation_params, translations = _select_class(rotation_params, labels), _select_class(translations, labels)
        if not self.training:
            # the poses leave in float32 and the fits start from them: a bfloat16 rotation under
            # autocast is a rotation only to a few parts in a thousand
            rotation_params, translations = rotation_params.float(), translations.float()
        # in training the loss runs under the caller's autocast; at inference in float32
        precision = contextlib.nullcontext() if self.training else torch.autocast(rotation_params.device.type, enabled=False)
        with precision:
            if rotation_params.shape[-1] == 6:
                rotations = rotation_6d_to_matrix(rotation_params)
                quaternions = rotation_matrix_to_quaternion(rotations)
            else:
                quaternions = rotation_params
                rotations = quaternion_to_rotation_matrix(quaternions)
        if self.training:
            loss = loss_rt(
                rotations,
                translations,
                _gather_matched(targets, rois.matched_idxs, "rotations"),
                _gather_matched(targets, rois.matched_idxs, "translations"),
                self.object_points[labels],
                self.symmetric[labels],
            )
            return {"loss_rt": loss}
        return rotations, translations, torch.where(quaternions[:, :1] < 0, -quaternions, quaternions)

    def _pose_inputs(
        self,
        rt: Tuple[Tensor, Tensor, Tensor],
        coords: Optional[Tensor],
        rois: _RoIs,
        result: List[Dict[str, Tensor]],
        camera_points: Optional[Tensor],
        image_shapes: List[Tuple[int, int]],
        original_image_sizes: Optional[List[Tuple[int, int]]],
        sample_depth: bool,
    ) -> PoseInputs:
        """What the pose sources read: the boxes and the abc head's grid mapped onto the frames'
        full-resolution camera points, the box-local mask probabilities and, with
        ``sample_depth``, the depth points inside each box that every refinement reads."""
        if camera_points is None:
            raise ValueError(
                f"pose_source {self.pose_source!r} fits the pose to the frames' depth: pass camera_points, the "
                "[B, 3, H, W] camera points (x, y, d) of the frames in metres, to the RoI heads (Uni6D.forward does)"
            )
        camera_points = camera_points.float()
        sizes = original_image_sizes if original_image_sizes is not None else image_shapes
        boxes = torch.cat([resize_boxes(b, shape, size) for b, shape, size in zip(rois.boxes, image_shapes, sizes)])
        image_index = torch.cat(
            [torch.full((b.shape[0],), i, dtype=torch.int64, device=b.device) for i, b in enumerate(rois.boxes)]
        )
        mask_probs = torch.cat([r["masks"] for r in result])[:, 0].float()
        labels = torch.cat(rois.labels)
        correspondences, grid_pixels = None, None
        if coords is not None:
            coords = coords.float()
            # the abc head's grid: the camera points at its cells' nearest pixels, and the mask
            # probabilities there as the pasted masks have them (what an exported graph reads)
            grid_size = coords.shape[-1]
            width = camera_points.shape[-1]
            grid = sample_roi_grid(camera_points, image_index, boxes, grid_size).flatten(2).transpose(1, 2)
            grid_pixels = roi_grid_pixels(boxes, grid_size, camera_points.shape[-2:])
            grid_prob = pasted_mask_values(mask_probs, boxes, grid_pixels // width, grid_pixels % width)
            weights = grid_prob * (grid_prob >= MASK_THRESHOLD) * (grid[..., 2] > 0)
            correspondences = Correspondences(coords.flatten(2).transpose(1, 2), grid, weights)
        observed = None
        if sample_depth:
            observed = sample_box_points(camera_points, mask_probs, boxes, image_index, mask_threshold=MASK_THRESHOLD)
        return PoseInputs(
            rt_rotations=rt[0],
            rt_translations=rt[1],
            camera_points=camera_points,
            boxes=boxes,
            image_index=image_index,
            mask_probs=mask_probs,
            model_points=None if self.object_points is None else self.object_points[labels],
            correspondences=correspondences,
            grid_pixels=grid_pixels,
            observed=observed,
        )

    def _pose_outputs(self, rt: Tuple[Tensor, Tensor, Tensor], estimates: Dict[str, PoseEstimate]) -> Dict[str, Tensor]:
        """Every pose output, per RoI: ``pose_source``'s pose, the RT head's, and with
        ``return_pose_candidates`` each source's (``estimates`` is empty where no source but the
        RT head ran)."""
        rotations, translations, quaternions = rt
        outputs = {"rotations_rt": rotations, "translations_rt": translations}
        if self.return_pose_candidates:
            for source in POSE_SOURCES:
                outputs.update(zip(pose_output_keys(source), estimates[source]))
        if self.pose_source == "rt":
            # the RT head's own quaternion, so that "rt" is the head's output bit for bit
            fallback = torch.zeros(rotations.shape[0], dtype=torch.bool, device=rotations.device)
            outputs.update(rotations=rotations, translations=translations, quaternions=quaternions, pose_fallback=fallback)
            return outputs
        chosen = estimates[self.pose_source]
        outputs.update(
            rotations=chosen.rotations,
            translations=chosen.translations,
            quaternions=rotation_matrix_to_quaternion(chosen.rotations),
            pose_fallback=chosen.fallback,
        )
        return outputs

    def _forward_abc(
        self,
        mask_features: Tensor,
        rois: _RoIs,
        targets: Optional[List[Dict[str, Tensor]]],
        network_input: Optional[Tensor],
    ):
        """The abc head: its loss in training, the ``[K, 3, M, M]`` coordinates of each RoI's
        class at inference."""
        if self.training and self.abc_rois_per_image is not None:
            # an auxiliary loss: a random subset of the RoIs estimates it without bias, and the
            # head otherwise costs as much as a second mask head
            rows, rois = _sample_rois(rois, self.abc_rois_per_image)
            mask_features = mask_features[rows]
        if self.abc_input_channels:
            pixels = _pool_input(network_input, self.abc_input_channels, rois.boxes, mask_features.shape[-1], "the abc head")
            mask_features = torch.cat([mask_features, pixels.to(mask_features)], dim=1)
        coords = _select_class(self.abc_predictor(self.abc_head(mask_features)), torch.cat(rois.labels))
        if self.training:
            gt_coords = [t["obj_coords"] for t in targets]
            gt_masks = [t["masks"] for t in targets]
            return {"loss_abc": loss_abc(coords, rois.boxes, gt_coords, gt_masks, rois.matched_idxs)}
        return coords

    # --- checkpoints -------------------------------------------------------------------------
    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # model points are data, not architecture: a model built without them (or with another
        # number of points) takes the checkpoint's, as long as there is one set per class
        incoming = state_dict.get(prefix + "object_points")
        if (
            incoming is not None
            and (self.object_points is None or self.object_points.shape != incoming.shape)
            and incoming.ndim == 3
            and incoming.shape[0] == self.symmetric.numel()
        ):
            self.object_points = torch.empty(incoming.shape, dtype=incoming.dtype, device=self.symmetric.device)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
