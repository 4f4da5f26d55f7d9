"""Uni6D's RoI heads: Mask R-CNN's box and mask branches plus the RT and abc heads.

The free functions compute the pose losses and their targets; :class:`Uni6DRoIHeads` wires
them into torchvision's :class:`~torchvision.models.detection.roi_heads.RoIHeads` flow, split
into ``_forward_box``, ``_forward_mask``, ``_forward_pose`` and ``_forward_abc``.

Convention: poses map object to camera, ``x_cam = R x_obj + t``, with ``t`` in metres in the
OpenCV camera frame; quaternions are ``(w, x, y, z)``; object coordinates and model points are
``x_obj`` in metres in the object's model frame.
"""

from typing import Dict, List, NamedTuple, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import nn, Tensor
from torchvision.models.detection.roi_heads import fastrcnn_loss, maskrcnn_inference, maskrcnn_loss, RoIHeads
from torchvision.ops import roi_align

from ..geometry import quaternion_to_rotation_matrix, transform_points
from .validation import check_object_points, check_targets

__all__ = ["loss_rt", "loss_abc", "project_obj_coords_on_boxes", "Uni6DRoIHeads"]


def _zero_loss(*predictions: Tensor) -> Tensor:
    """A zero that is still connected to the graph, so backward reaches every head."""
    return sum(p.sum() for p in predictions) * 0.0


def loss_rt(
    rotations: Tensor,
    translations: Tensor,
    gt_rotations: Tensor,
    gt_translations: Tensor,
    model_points: Tensor,
    symmetric: Optional[Tensor] = None,
) -> Tensor:
    """The RT head's loss: ADD, or ADD-S for symmetric objects, averaged over RoIs.

    ADD is the mean distance between the model points under the predicted and the true pose,
    ``mean_p ||(R p + t) - (R_gt p + t_gt)||``. ADD-S, for objects whose symmetries make
    several poses equally right, is the mean distance from each truly placed point to the
    nearest predicted one, ``mean_p min_q ||(R_gt p + t_gt) - (R q + t)||``.

    Args:
        rotations (Tensor): ``[K, 3, 3]`` predicted rotations.
        translations (Tensor): ``[K, 3]`` predicted translations (metres).
        gt_rotations (Tensor): ``[K, 3, 3]`` true rotations.
        gt_translations (Tensor): ``[K, 3]`` true translations (metres).
        model_points (Tensor): ``[K, P, 3]`` each RoI's object model points (metres, model frame).
        symmetric (Tensor, optional): ``[K]`` bool, True where ADD-S is used; default all False.

    Returns:
        Tensor: scalar loss in metres; 0 (connected to the graph) when ``K == 0``.
    """
    num_rois = rotations.shape[0]
    if rotations.shape != (num_rois, 3, 3) or translations.shape != (num_rois, 3):
        raise ValueError(
            f"expected rotations [K, 3, 3] and translations [K, 3], got {tuple(rotations.shape)} and "
            f"{tuple(translations.shape)}"
        )
    if model_points.ndim != 3 or model_points.shape[0] != num_rois or model_points.shape[-1] != 3:
        raise ValueError(f"model_points must be [K={num_rois}, P, 3], got {tuple(model_points.shape)}")
    if num_rois == 0:
        return _zero_loss(rotations, translations)
    if symmetric is None:
        symmetric = torch.zeros(num_rois, dtype=torch.bool, device=rotations.device)
    predicted = transform_points(rotations, translations, model_points)
    true = transform_points(gt_rotations.to(rotations), gt_translations.to(translations), model_points)
    distances = (predicted - true).norm(dim=-1).mean(dim=-1)
    if symmetric.any():
        index = torch.where(symmetric)[0]
        # the exact (non-matmul) cdist keeps zero distances and their gradients exact
        pairwise = torch.cdist(true[index], predicted[index], compute_mode="donot_use_mm_for_euclid_dist")
        distances = distances.index_put((index,), pairwise.min(dim=-1).values.mean(dim=-1))
    return distances.mean()


def project_obj_coords_on_boxes(
    obj_coords: Tensor, gt_masks: Tensor, boxes: Tensor, matched_idxs: Tensor, M: int
) -> Tuple[Tensor, Tensor]:
    """Crop and resize one image's object-coordinate map to RoI grids, one instance per RoI.

    Like torchvision's ``project_masks_on_boxes``, this samples the image inside each box with
    ``roi_align``. Coordinates are pooled only over the matched instance's own mask (pooling
    ``coords * mask`` and ``mask`` and dividing), so a cell on the object's boundary never
    blends in the coordinates of the background or of a neighbouring object.

    Args:
        obj_coords (Tensor): ``[3, H, W]`` object coordinates of the object seen at each pixel.
        gt_masks (Tensor): ``[N, H, W]`` instance masks.
        boxes (Tensor): ``[K, 4]`` RoIs ``(x1, y1, x2, y2)`` in image pixels.
        matched_idxs (Tensor): ``[K]`` index of each RoI's instance in ``gt_masks``.
        M (int): side of the RoI grid.

    Returns:
        tuple[Tensor, Tensor]: coordinates ``[K, 3, M, M]`` and a ``[K, M, M]`` bool mask of the
        grid cells that lie on the instance (at least half covered by its mask).
    """
    masks = gt_masks[:, None].to(boxes)
    weighted = torch.cat((obj_coords.to(boxes)[None] * masks, masks), dim=1)
    rois = torch.cat((matched_idxs.to(boxes)[:, None], boxes), dim=1)
    pooled = roi_align(weighted, rois, (M, M), 1.0)
    coverage = pooled[:, 3]
    coords = pooled[:, :3] / coverage[:, None].clamp_min(1e-6)
    return coords, coverage >= 0.5


def loss_abc(
    coord_preds: Tensor,
    proposals: Sequence[Tensor],
    gt_obj_coords: Sequence[Tensor],
    gt_masks: Sequence[Tensor],
    matched_idxs: Sequence[Tensor],
) -> Tensor:
    """The abc head's loss: L1 between predicted and true object coordinates.

    Only the grid cells on each RoI's own instance count (see
    :func:`project_obj_coords_on_boxes`); background and other objects' pixels do not.

    Args:
        coord_preds (Tensor): ``[K, 3, M, M]`` predicted coordinates of each positive RoI's class.
        proposals (list[Tensor]): per image, ``[K_i, 4]`` positive RoIs (``sum K_i = K``).
        gt_obj_coords (list[Tensor]): per image, ``[3, H, W]`` object-coordinate map.
        gt_masks (list[Tensor]): per image, ``[N_i, H, W]`` instance masks.
        matched_idxs (list[Tensor]): per image, ``[K_i]`` instance index of each RoI.

    Returns:
        Tensor: scalar mean absolute error in metres over the foreground cells; 0 (connected
        to the graph) when there are none.
    """
    M = coord_preds.shape[-1]
    projected = [
        project_obj_coords_on_boxes(c, m, p, i, M)
        for c, m, p, i in zip(gt_obj_coords, gt_masks, proposals, matched_idxs)
    ]
    if not projected:
        return _zero_loss(coord_preds)
    targets = torch.cat([coords for coords, _ in projected])
    foreground = torch.cat([fg for _, fg in projected])
    if not foreground.any():
        return _zero_loss(coord_preds)
    predicted = coord_preds.permute(0, 2, 3, 1)[foreground]
    return F.l1_loss(predicted, targets.permute(0, 2, 3, 1)[foreground].to(predicted))


def _gather_matched(targets: List[Dict[str, Tensor]], matched_idxs: List[Tensor], key: str) -> Tensor:
    """One per-instance target field for every RoI: ``targets[i][key][matched_idxs[i]]``, batched."""
    return torch.cat([t[key][idxs] for t, idxs in zip(targets, matched_idxs)])


def _channels(images: Tensor, channels: List[int]) -> Tensor:
    """``images[:, channels]``; a run of consecutive channels as a slice, so that it is not copied."""
    first = channels[0]
    if channels == list(range(first, first + len(channels))):
        return images[:, first : first + len(channels)]
    return images[:, channels]


def _select_class(per_class: Tensor, labels: Tensor) -> Tensor:
    """The prediction of each RoI's own class: ``[K, num_classes, ...]`` -> ``[K, ...]``."""
    return per_class[torch.arange(labels.shape[0], device=labels.device), labels]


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

    The first arguments are :class:`~torchvision.models.detection.roi_heads.RoIHeads`'s.

    Args:
        rt_head (nn.Module): shared layers on the box RoI-pooled features.
        rt_predictor (nn.Module): maps ``rt_head``'s output to per-class quaternions
            ``[K, C, 4]`` and translations ``[K, C, 3]`` (see :class:`~uni6d_tv.models.heads.RTPredictor`).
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
        abc_rois_per_image (int, optional): in training, the abc head runs on at most this many
            of each image's positive RoIs, drawn at random; None runs it on all of them.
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
        *,
        rt_head: nn.Module,
        rt_predictor: nn.Module,
        abc_head: nn.Module,
        abc_predictor: nn.Module,
        symmetric: Tensor,
        object_points: Optional[Tensor] = None,
        return_obj_coords: bool = False,
        rt_input_channels: Sequence[int] = (),
        abc_rois_per_image: Optional[int] = None,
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
        if not self.has_mask():
            raise ValueError(
                "Uni6DRoIHeads needs mask_roi_pool, mask_head and mask_predictor (the abc head shares the mask RoIs)"
            )
        self.rt_head = rt_head
        self.rt_predictor = rt_predictor
        self.abc_head = abc_head
        self.abc_predictor = abc_predictor
        self.return_obj_coords = return_obj_coords
        if abc_rois_per_image is not None and abc_rois_per_image < 1:
            raise ValueError(f"abc_rois_per_image must be None (all positive RoIs) or >= 1, got {abc_rois_per_image}")
        self.abc_rois_per_image = abc_rois_per_image
        self.rt_input_channels = list(rt_input_channels)
        self.register_buffer("symmetric", symmetric.to(torch.bool))
        self.register_buffer("object_points", object_points)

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

        Returns:
            tuple[list[dict[str, Tensor]], dict[str, Tensor]]: detections (empty in training)
            and losses (empty at inference).
        """
        if targets is not None:
            for t in targets:
                if t["boxes"].dtype not in (torch.float, torch.double, torch.half):
                    raise TypeError(f"target boxes must of float type, instead got {t['boxes'].dtype}")
                if t["labels"].dtype != torch.int64:
                    raise TypeError(f"target labels must of int64 type, instead got {t['labels'].dtype}")

        if self.training:
            if self.object_points is None:
                raise ValueError(
                    "training Uni6D needs object_points, the model points per class that loss_rt (ADD) measures: "
                    "pass object_points=... to the model or its builder"
                )
            proposals, matched_idxs, labels, regression_targets = self.select_training_samples(proposals, targets)
            result, losses = self._forward_box(features, proposals, image_shapes, labels, regression_targets)
            positive = [torch.where(image_labels > 0)[0] for image_labels in labels]
            rois = _RoIs(
                boxes=[p[pos] for p, pos in zip(proposals, positive)],
                labels=[lab[pos] for lab, pos in zip(labels, positive)],
                matched_idxs=[m[pos] for m, pos in zip(matched_idxs, positive)],
            )
        else:
            result, losses = self._forward_box(features, proposals, image_shapes)
            rois = _RoIs(boxes=[r["boxes"] for r in result], labels=[r["labels"] for r in result], matched_idxs=None)

        mask_features = self.mask_roi_pool(features, rois.boxes, image_shapes)
        losses.update(self._forward_mask(mask_features, rois, targets, result))
        losses.update(self._forward_pose(features, rois, image_shapes, targets, result, network_input))
        if self.training or self.return_obj_coords:
            losses.update(self._forward_abc(mask_features, rois, targets, result))
        return result, losses

    def _forward_box(
        self,
        features: Dict[str, Tensor],
        proposals: List[Tensor],
        image_shapes: List[Tuple[int, int]],
        labels: Optional[List[Tensor]] = None,
        regression_targets: Optional[List[Tensor]] = None,
    ) -> Tuple[List[Dict[str, Tensor]], Dict[str, Tensor]]:
        box_features = self.box_head(self.box_roi_pool(features, proposals, image_shapes))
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
        features: Dict[str, Tensor],
        rois: _RoIs,
        image_shapes: List[Tuple[int, int]],
        targets: Optional[List[Dict[str, Tensor]]],
        result: List[Dict[str, Tensor]],
        network_input: Optional[Tensor],
    ) -> Dict[str, Tensor]:
        labels = torch.cat(rois.labels)
        pooled = self.box_roi_pool(features, rois.boxes, image_shapes)
        if self.rt_input_channels:
            if network_input is None:
                raise ValueError(
                    f"the RT head reads network input channels {self.rt_input_channels}: pass network_input, the "
                    "[B, C, H, W] batched network input, to the RoI heads (Uni6D.forward does)"
                )
            # the box pooler's grid (sampling_ratio 2), on the unscaled input
            geometry = roi_align(_channels(network_input, self.rt_input_channels), rois.boxes, pooled.shape[-2:], 1.0, 2)
            pooled = torch.cat([pooled.flatten(1), geometry.flatten(1)], dim=1)
        pose_features = self.rt_head(pooled)
        quaternions, translations = self.rt_predictor(pose_features)
        quaternions, translations = _select_class(quaternions, labels), _select_class(translations, labels)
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
        quaternions = torch.where(quaternions[:, :1] < 0, -quaternions, quaternions)
        per_image = [b.shape[0] for b in rois.boxes]
        outputs = {"rotations": rotations, "translations": translations, "quaternions": quaternions}
        for key, value in outputs.items():
            for r, v in zip(result, value.float().split(per_image)):
                r[key] = v
        return {}

    def _forward_abc(
        self,
        mask_features: Tensor,
        rois: _RoIs,
        targets: Optional[List[Dict[str, Tensor]]],
        result: List[Dict[str, Tensor]],
    ) -> Dict[str, Tensor]:
        if self.training and self.abc_rois_per_image is not None:
            # an auxiliary loss: a random subset of the RoIs estimates it without bias, and the
            # head otherwise costs as much as a second mask head
            rows, rois = _sample_rois(rois, self.abc_rois_per_image)
            mask_features = mask_features[rows]
        coords = _select_class(self.abc_predictor(self.abc_head(mask_features)), torch.cat(rois.labels))
        if self.training:
            gt_coords = [t["obj_coords"] for t in targets]
            gt_masks = [t["masks"] for t in targets]
            return {"loss_abc": loss_abc(coords, rois.boxes, gt_coords, gt_masks, rois.matched_idxs)}
        for r, c in zip(result, coords.float().split([b.shape[0] for b in rois.boxes])):
            r["obj_coords"] = c
        return {}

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
