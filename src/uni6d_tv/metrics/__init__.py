"""Evaluation of 6D pose estimates: pose errors, the YCB-Video and LineMOD scores, COCO mAP, BOP export.

* :mod:`~uni6d_tv.metrics.pose_errors` - ADD, ADD-S (exact nearest neighbours, chunked torch),
  ADD(S), translation and rotation errors; batched and device-agnostic.
* :mod:`~uni6d_tv.metrics.auc` - the YCB-Video toolbox's AUC (``VOCap``) and accuracies below a
  threshold (ADD-S < 2 cm, ADD(-S) < 0.1 d).
* :class:`PoseEvaluator` - accumulates model outputs against targets and computes the
  per-object table (:class:`PoseReport`), pooled and averaged over classes.
* :class:`CocoEvaluator` - COCO box and mask mAP through pycocotools.
* :mod:`~uni6d_tv.metrics.bop_results` - the BOP challenge results CSV, written and read.
* :mod:`~uni6d_tv.metrics.bop` - the BOP 2019-2020 score: MSSD, MSPD, VSD, symmetry
  transformations and the Average Recall (:class:`BopScorer`).

Convention: metres; ``x_cam = R x_obj + t`` (see :mod:`uni6d_tv.geometry`).
"""

from .auc import accuracy_below, vocap_auc
from .bop import (
    BOP_ERROR_TYPES,
    BopImage,
    BopObjectScores,
    BopScorer,
    BopScores,
    load_bop_images,
    mspd_error,
    mssd_error,
    open_bop_split,
    read_bop_target_counts,
    write_bop_target_counts,
    symmetry_transforms,
    vsd_error,
)
from .bop_results import (
    BOP_RESULTS_HEADER,
    BopResult,
    bop_results_filename,
    bop_results_from_prediction,
    read_bop_results,
    write_bop_results,
)
from .coco import COCO_STAT_NAMES, CocoEvaluator, bop_coco_results_from_prediction, write_bop_coco_results
from .evaluator import PoseEvaluator, match_instances
from .pose_errors import (
    DEFAULT_CHUNK_SIZE,
    add_error,
    add_or_add_s_error,
    add_s_error,
    rotation_error,
    translation_error,
)
from .report import METRIC_SETS, PoseMetrics, PoseReport

__all__ = [
    "add_error",
    "add_s_error",
    "add_or_add_s_error",
    "translation_error",
    "rotation_error",
    "DEFAULT_CHUNK_SIZE",
    "vocap_auc",
    "accuracy_below",
    "match_instances",
    "PoseEvaluator",
    "PoseMetrics",
    "PoseReport",
    "METRIC_SETS",
    "CocoEvaluator",
    "COCO_STAT_NAMES",
    "bop_coco_results_from_prediction",
    "write_bop_coco_results",
    "BopResult",
    "BOP_RESULTS_HEADER",
    "bop_results_filename",
    "bop_results_from_prediction",
    "write_bop_results",
    "read_bop_results",
    "BOP_ERROR_TYPES",
    "symmetry_transforms",
    "mssd_error",
    "mspd_error",
    "vsd_error",
    "BopImage",
    "read_bop_target_counts",
    "write_bop_target_counts",
    "load_bop_images",
    "open_bop_split",
    "BopScorer",
    "BopScores",
    "BopObjectScores",
]
