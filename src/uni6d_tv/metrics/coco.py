"""COCO box and mask mAP of torchvision-style detections, through pycocotools.

:class:`CocoEvaluator` converts each image's targets and predictions to COCO annotations as
it goes (boxes ``xyxy`` to ``xywh``, masks to run-length encoding), and at
:meth:`~CocoEvaluator.compute` builds the two ``COCO`` objects in memory and runs
``COCOeval``, as torchvision's detection references do, without writing JSON.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
from pathlib import Path
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from pycocotools import mask as mask_utils
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval
from torch import Tensor

from ._distributed import gather_from_all_processes
from ._inputs import check_instances, image_id_of
from .._temporary_files import write_text_atomically

__all__ = ["COCO_STAT_NAMES", "CocoEvaluator", "bop_coco_results_from_prediction", "write_bop_coco_results"]

#: The twelve numbers of ``COCOeval.summarize``, in its order.
COCO_STAT_NAMES = (
    "AP", "AP50", "AP75", "AP_small", "AP_medium", "AP_large",
    "AR1", "AR10", "AR100", "AR_small", "AR_medium", "AR_large",
)  # fmt: skip

_IOU_TYPES = ("bbox", "segm")


def _xywh(boxes: Tensor) -> np.ndarray:
    boxes = boxes.detach().cpu().to(torch.float64)
    return torch.cat((boxes[:, :2], boxes[:, 2:] - boxes[:, :2]), dim=1).numpy()


def _rle(masks: Tensor) -> List[Dict[str, Any]]:
    """Run-length encodings of ``[N, H, W]`` bool masks."""
    array = np.asfortranarray(masks.detach().cpu().numpy().astype(np.uint8).transpose(1, 2, 0))
    return mask_utils.encode(array) if len(masks) else []


class CocoEvaluator:
    """Accumulates detections against targets and computes COCO mAP with pycocotools.

    Args:
        iou_types (Sequence[str]): ``"bbox"`` and/or ``"segm"``.
        mask_threshold (float): predicted mask probabilities at or above this are foreground.
    """

    def __init__(self, *, iou_types: Sequence[str] = _IOU_TYPES, mask_threshold: float = 0.5) -> None:
        iou_types = tuple(iou_types)
        if not iou_types or any(t not in _IOU_TYPES for t in iou_types) or len(set(iou_types)) != len(iou_types):
            raise ValueError(f"iou_types must be distinct entries of {_IOU_TYPES}, got {iou_types!r}")
        if not 0.0 <= mask_threshold <= 1.0:
            raise ValueError(f"mask_threshold must lie in [0, 1], got {mask_threshold!r}")
        self.iou_types = iou_types
        self.mask_threshold = float(mask_threshold)
        self.reset()

    def reset(self) -> None:
        """Forget everything accumulated."""
        self._images: List[Dict[str, Any]] = []
        self._ground_truth: List[Dict[str, Any]] = []
        self._detections: Dict[str, List[Dict[str, Any]]] = {t: [] for t in self.iou_types}

    def update(self, predictions: Sequence[Mapping[str, Tensor]], targets: Sequence[Mapping[str, Tensor]]) -> None:
        """Add one batch of images.

        Args:
            predictions (Sequence[dict]): per image, ``boxes [N, 4]`` (``xyxy`` pixels),
                ``labels [N]``, ``scores [N]``, and for ``"segm"`` ``masks [N, 1, H, W]``
                probabilities (or ``[N, H, W]``).
            targets (Sequence[dict]): per image, ``boxes [M, 4]``, ``labels [M]``, for
                ``"segm"`` ``masks [M, H, W]``; optionally ``image_id``, ``area`` and
                ``iscrowd`` (as torchvision's COCO datasets give them).

        Raises:
            ValueError: on missing keys, mismatched lengths or a repeated ``image_id``; the
                batch is checked whole before anything is recorded.
        """
        if len(predictions) != len(targets):
            raise ValueError(f"got {len(predictions)} prediction dicts for {len(targets)} targets; one each per image")
        with_masks = "segm" in self.iou_types
        mask_keys = ("masks",) if with_masks else ()
        seen = {image["id"] for image in self._images}
        image_ids = []
        for index, (prediction, target) in enumerate(zip(predictions, targets)):
            check_instances(prediction, ("boxes", "labels", "scores", *mask_keys), f"predictions[{index}]")
            check_instances(target, ("boxes", "labels", *mask_keys), f"targets[{index}]")
            image_id = image_id_of(target, len(self._images) + index)
            if image_id in seen:
                raise ValueError(f"image_id {image_id} was already evaluated; each image must be added once")
            seen.add(image_id)
            image_ids.append(image_id)
            if with_masks and prediction["masks"].shape[-2:] != target["masks"].shape[-2:]:
                raise ValueError(
                    f"predictions[{index}]['masks'] are {tuple(prediction['masks'].shape[-2:])} pixels but "
                    f"targets[{index}]['masks'] are {tuple(target['masks'].shape[-2:])}"
                )
        for image_id, prediction, target in zip(image_ids, predictions, targets):
            self._add_image(image_id, prediction, target)

    def _add_image(self, image_id: int, prediction: Mapping[str, Tensor], target: Mapping[str, Tensor]) -> None:
        image: Dict[str, Any] = {"id": image_id}
        gt_masks = None
        if "segm" in self.iou_types:
            height, width = target["masks"].shape[-2:]
            image.update(height=int(height), width=int(width))
            gt_masks = _rle(target["masks"].bool())
        self._images.append(image)

        boxes = _xywh(target["boxes"])
        if "area" in target:
            areas = target["area"].detach().cpu().tolist()
        elif gt_masks is not None:
            areas = mask_utils.area(gt_masks).tolist() if gt_masks else []
        else:
            areas = (boxes[:, 2] * boxes[:, 3]).tolist()
        crowd = target["iscrowd"].tolist() if "iscrowd" in target else [0] * len(boxes)
        for i, (box, label) in enumerate(zip(boxes.tolist(), target["labels"].tolist())):
            annotation = {"image_id": image_id, "category_id": int(label), "bbox": box, "area": float(areas[i])}
            annotation.update(iscrowd=int(crowd[i]), id=len(self._ground_truth) + 1)
            if gt_masks is not None:
                annotation["segmentation"] = gt_masks[i]
            self._ground_truth.append(annotation)

        boxes = _xywh(prediction["boxes"]).tolist()
        labels, scores = prediction["labels"].tolist(), prediction["scores"].detach().cpu().tolist()
        detections = [
            {"image_id": image_id, "category_id": int(label), "bbox": box, "score": float(score)}
            for box, label, score in zip(boxes, labels, scores)
        ]
        if "bbox" in self.iou_types:
            self._detections["bbox"] += [dict(d, area=d["bbox"][2] * d["bbox"][3]) for d in detections]
        if "segm" in self.iou_types:
            masks = prediction["masks"]
            masks = masks[:, 0] if masks.ndim == 4 else masks
            rles = _rle(masks >= self.mask_threshold)
            self._detections["segm"] += [
                dict(d, segmentation=rle, area=float(mask_utils.area(rle))) for d, rle in zip(detections, rles)
            ]

    def synchronize_between_processes(self) -> None:
        """Gather every ``torch.distributed`` process's images into each; a no-op when not distributed.

        Ground-truth annotation ids are renumbered so they stay unique.
        """
        self._images = gather_from_all_processes(self._images)
        self._ground_truth = [dict(a, id=i + 1) for i, a in enumerate(gather_from_all_processes(self._ground_truth))]
        self._detections = {t: gather_from_all_processes(self._detections[t]) for t in self.iou_types}

    def _coco_objects(self, iou_type: str) -> Tuple[COCO, COCO]:
        labels = {a["category_id"] for a in self._ground_truth} | {d["category_id"] for d in self._detections[iou_type]}
        categories = [{"id": label} for label in sorted(labels)]
        ground_truth, detections = COCO(), COCO()
        ground_truth.dataset = {"images": self._images, "categories": categories, "annotations": self._ground_truth}
        annotations = [dict(d, id=i + 1, iscrowd=0) for i, d in enumerate(self._detections[iou_type])]
        detections.dataset = {"images": self._images, "categories": categories, "annotations": annotations}
        with contextlib.redirect_stdout(io.StringIO()):
            ground_truth.createIndex()
            detections.createIndex()
        return ground_truth, detections

    def compute(self, *, verbose: bool = False) -> Dict[str, Dict[str, float]]:
        """Run ``COCOeval`` for each IoU type.

        Args:
            verbose (bool): print pycocotools' own summary tables.

        Returns:
            dict[str, dict[str, float]]: per IoU type, the twelve :data:`COCO_STAT_NAMES`
            (fractions; ``-1`` where COCO leaves a number undefined, e.g. no ground truth).

        Raises:
            ValueError: if no image has been added.
        """
        if not self._images:
            raise ValueError("no images to evaluate: call update() first")
        results = {}
        for iou_type in self.iou_types:
            ground_truth, detections = self._coco_objects(iou_type)
            evaluation = COCOeval(ground_truth, detections, iouType=iou_type)
            output = contextlib.nullcontext() if verbose else contextlib.redirect_stdout(io.StringIO())
            with output:
                evaluation.evaluate()
                evaluation.accumulate()
                evaluation.summarize()
            results[iou_type] = dict(zip(COCO_STAT_NAMES, (float(s) for s in evaluation.stats)))
        return results


def bop_coco_results_from_prediction(
    prediction: Mapping[str, Tensor],
    *,
    scene_id: int,
    im_id: int,
    time: float = -1.0,
    obj_ids: Optional[Mapping[int, int]] = None,
    mask_threshold: float = 0.5,
) -> List[Dict[str, Any]]:
    """One image's detections as BOP 2022 COCO-style results (2D detection and segmentation).

    Each entry has ``scene_id``, ``image_id`` (BOP's ``im_id``), ``category_id`` (the BOP
    object id), ``score``, ``bbox`` (``[x, y, width, height]`` pixels), ``segmentation`` (the
    mask at or above ``mask_threshold``, COCO run-length encoded, ``counts`` as a string) and
    ``time`` (the image's run time in seconds, ``-1`` if unknown), as the BOP toolkit's
    ``eval_bop22_coco.py`` reads them. Without ``masks`` the entries have no segmentation.

    Args:
        prediction (dict): ``boxes [N, 4]`` (``xyxy``), ``labels [N]``, ``scores [N]``, and
            optionally ``masks [N, 1, H, W]`` probabilities (or ``[N, H, W]``).
        scene_id (int), im_id (int): the BOP image.
        time (float): seconds, ``-1`` if unknown.
        obj_ids (Mapping[int, int], optional): BOP object id of each label (identity by default).
        mask_threshold (float): mask probabilities at or above this are foreground.
    """
    mask_keys = ("masks",) if "masks" in prediction else ()
    n = check_instances(prediction, ("boxes", "labels", "scores", *mask_keys), "prediction")
    labels = prediction["labels"].tolist()
    if obj_ids is not None:
        unknown = sorted(set(labels) - set(obj_ids))
        if unknown:
            raise ValueError(f"labels {unknown} have no BOP object id in obj_ids {dict(obj_ids)}")
    boxes = _xywh(prediction["boxes"]).tolist()
    scores = prediction["scores"].detach().cpu().tolist()
    rles: List[Any] = [None] * n
    if "masks" in prediction:
        masks = prediction["masks"]
        masks = masks[:, 0] if masks.ndim == 4 else masks
        rles = _rle(masks >= mask_threshold)
    results = []
    for label, box, score, rle in zip(labels, boxes, scores, rles):
        entry = {
            "scene_id": int(scene_id),
            "image_id": int(im_id),
            "category_id": int(obj_ids[label] if obj_ids is not None else label),
            "score": float(score),
            "bbox": [float(v) for v in box],
            "time": float(time),
        }
        if rle is not None:
            entry["segmentation"] = {"size": [int(v) for v in rle["size"]], "counts": rle["counts"].decode("ascii")}
        results.append(entry)
    return results


def write_bop_coco_results(path: Union[str, os.PathLike], results: Iterable[Mapping[str, Any]]) -> Path:
    """Write :func:`bop_coco_results_from_prediction` entries as a BOP COCO results JSON, atomically.

    The BOP toolkit wants the file named ``METHOD_DATASET-SPLIT.json``; the name is left to
    the caller.
    """
    return write_text_atomically(path, json.dumps(list(results)) + "\n", what="BOP COCO results JSON")
